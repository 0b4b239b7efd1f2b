"""docs/RESULTS.md's section on several cameras (issue 24): one camera against two and four.

The ``[views]`` grid runs its trackers on N-camera copies of an experiment's recordings
(``experiment_data.prepare_views``), with each hand shape, without occlusion and with an occlusion
confined to one camera (with one camera: in its only view, the main grid's run). A copy keeps the
name of the recording whose camera 0 it repeats, so an N-camera run pairs with its one-camera twin
by (seed, recording) as any two runs of one recording do: every ratio here is
``replay.evaluate.change_with_spread`` plus one, with its paired bootstrap interval over sequences
(over frame blocks where an experiment has one recording), except the absolute error against the
wrist-aligned one, which pools per-run sums (``metric_ratio``: an interval over sequences only).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from experiment_grid import Experiment, view_group, view_occlusion, view_settings
from results_detectors import format_ratio

from handreplay.replay.evaluate import BLOCK_FRAMES, BOOTSTRAP_SAMPLES, RunMetrics, change_with_spread, pooled
from handreplay.tracking.occlusion import parse_occlusion

METRIC = "wa_mpjpe_mm"
TRUE, ESTIMATED = "recording", "estimate"


def metric_ratio(rows: Sequence[RunMetrics], num: str, den: str, *, seed: int = 0,
                 samples: int = BOOTSTRAP_SAMPLES) -> dict[str, float]:
    """Metric ``num`` against metric ``den`` of the same runs (each pooled by count), as ``change_with_spread``
    gives a ratio: ``change`` (ratio - 1), ``seed_std`` over the per-seed ratios, and ``low``, ``high``, the 95 %
    bootstrap interval over recordings (every seed's run of a resampled recording together; NaN for one)."""
    nan = {"change": math.nan, "seed_std": math.nan, "low": math.nan, "high": math.nan}
    keep = [r for r in rows if r.counts.get(num, 0) and r.counts.get(den, 0)
            and math.isfinite(r.values[num]) and math.isfinite(r.values[den])]
    if not keep:
        return nan
    units = sorted({str(r.info["recording"]) for r in keep})
    seeds = sorted({r.info["seed"] for r in keep})
    sums = np.zeros((len(units), len(seeds), 4))
    for r in keep:
        u, s = units.index(str(r.info["recording"])), seeds.index(r.info["seed"])
        sums[u, s] += (r.values[num] * r.counts[num], r.counts[num], r.values[den] * r.counts[den], r.counts[den])

    def ratio(total: np.ndarray) -> float:
        return float((total[0] / total[1]) / (total[2] / total[3])) if total[1] > 0 and total[2] > 0 else math.nan

    per_seed = [ratio(sums[:, s].sum(axis=0)) for s in range(len(seeds))]
    rng = np.random.default_rng(seed)
    draws = [ratio(sums[rng.integers(0, len(units), len(units))].sum(axis=(0, 1)))
             for _ in range(samples if len(units) > 1 else 0)]
    draws = [d for d in draws if math.isfinite(d)]
    low, high = np.percentile(draws, [2.5, 97.5]) if draws else (math.nan, math.nan)
    return {"change": ratio(sums.sum(axis=(0, 1))) - 1.0, "seed_std": float(np.nanstd(per_seed)),
            "low": float(low) - 1.0, "high": float(high) - 1.0}


class ViewsSection:
    """The section's lines, from the report's rows (``RunMetrics`` with ``info['group']``)."""

    def __init__(self, config: Mapping[str, Any], prepared: Sequence[Experiment], rows: Sequence[RunMetrics]) -> None:
        self.config = config
        self.views: Mapping[str, Any] = config.get("views") or {}
        self.settings = view_settings(config)
        self.trackers: list[str] = self.settings["trackers"]
        self.prepared = [e for e in prepared if e.skipped is None and e.views and e.name in self.views]
        self.rows = rows

    def _rows(self, exp: Experiment, cameras: int, tracker: str, shape: str, occlusion: str = "none"
              ) -> list[RunMetrics]:
        group = view_group(exp.name, cameras)
        spec = str(parse_occlusion(view_occlusion(occlusion, cameras, self.settings["hidden_camera"])))
        return [r for r in self.rows if r.info["group"] == group and r.info["tracker"] == tracker
                and r.info["occlusion"] == spec and r.info.get("shape", TRUE) == shape]

    def _units(self, exp: Experiment) -> str:
        return "recordings" if len(exp.views.get(1, exp.recordings)) > 1 else "blocks"

    def _change(self, exp: Experiment, rows: Sequence[RunMetrics], base: Sequence[RunMetrics]) -> dict[str, float]:
        keep = {r.info["recording"] for r in rows}
        return change_with_spread(rows, [r for r in base if r.info["recording"] in keep], METRIC,
                                  units=self._units(exp))

    def shape_ratio(self, exp: Experiment, cameras: int, tracker: str, occlusion: str = "none") -> dict[str, float]:
        """The estimated shape's WA error against the true shape's, same camera count, occlusion and seeds."""
        return self._change(exp, self._rows(exp, cameras, tracker, ESTIMATED, occlusion),
                            self._rows(exp, cameras, tracker, TRUE, occlusion))

    def hidden_ratio(self, exp: Experiment, cameras: int, tracker: str, shape: str, occlusion: str
                     ) -> dict[str, float]:
        """WA error under ``occlusion`` (in one camera) against the same camera count without occlusion."""
        return self._change(exp, self._rows(exp, cameras, tracker, shape, occlusion),
                            self._rows(exp, cameras, tracker, shape))

    def camera_ratio(self, exp: Experiment, cameras: int, tracker: str, shape: str) -> dict[str, float]:
        """WA error with ``cameras`` cameras against one camera, unoccluded, same shape source."""
        return self._change(exp, self._rows(exp, cameras, tracker, shape), self._rows(exp, 1, tracker, shape))

    def absolute_ratio(self, exp: Experiment, cameras: int, tracker: str, shape: str) -> dict[str, float]:
        """The absolute MPJPE against the wrist-aligned error of the same unoccluded runs (depth errors show)."""
        return metric_ratio(self._rows(exp, cameras, tracker, shape), "mpjpe_mm", METRIC)

    def lines(self) -> list[str]:
        if not self.prepared or not any(self._present(e) for e in self.prepared):
            return []
        s = self.settings
        hidden = [o for o in s["occlusions"] if o != "none"]
        out = ["## One camera against two and four", "",
               ("Each tracker on the same recordings seen by 1, 2 or 4 cameras (`replay run --cameras N`, fusing every "
                "view; docs/DATASETS.md \"Several cameras\" says how each copy was made), with the hand shapes "
                + ", ".join(f"`{x}`" for x in s["shapes"])
                + (", without occlusion and with " + ", ".join(f"`{o}`" for o in hidden)
                   + f" confined to camera {s['hidden_camera']} (`cam{s['hidden_camera']}:...`; with one camera, "
                   "in its only view: the main grid's runs)" if hidden else ", without occlusion")
                + ". Camera 0 of every copy is the one-camera recording (its keypoints, checked), so the runs pair "
                "by sequence and seed. Ratios: x ratio [95 % bootstrap interval over sequences, or over "
                f"{BLOCK_FRAMES}-frame blocks where an experiment has one recording] ± spread over seeds."), ""]
        out += self._targets(hidden)
        for exp in self.prepared:
            if self._present(exp):
                out += self._tables(exp, hidden)
        return out

    def _present(self, exp: Experiment) -> bool:
        groups = {view_group(exp.name, n) for n in exp.views}
        return any(r.info["group"] in groups for r in self.rows)

    def _target_row(self, exp: Experiment, text: str, required: str, cells: Mapping[str, dict[str, float]],
                    limit: float) -> str:
        ok = [math.isfinite(c["change"]) and 1 + c["change"] <= limit for c in cells.values()]
        return (f"| {exp.name} | {text} | {required} | " + " | ".join(format_ratio(cells[t]) for t in self.trackers)
                + f" | {'yes' if ok and all(ok) else 'no'} |")

    def _targets(self, hidden: Sequence[str]) -> list[str]:
        n = self.settings["target_cameras"]
        lines = ["### Several cameras against the targets", "",
                 "| experiment | target | required | " + " | ".join(self.trackers) + " | reached |",
                 "|---|---|---|" + "---|" * len(self.trackers) + "---|"]
        for exp in self.prepared:
            targets = self.views[exp.name].get("targets", {})
            if n not in exp.views or not self._present(exp):
                continue
            if "shape" in targets:
                cells = {t: self.shape_ratio(exp, n, t) for t in self.trackers}
                lines.append(self._target_row(exp, f"{n} cameras, `{ESTIMATED}`: WA error against the `{TRUE}` "
                                              "shape's", f"≤ x{targets['shape']:g}", cells, float(targets["shape"])))
            for shape in self.settings["shapes"] if "absolute" in targets else ():
                cells = {t: self.absolute_ratio(exp, n, t, shape) for t in self.trackers}
                lines.append(self._target_row(exp, f"{n} cameras, `{shape}`: absolute MPJPE against WA",
                                              f"≤ x{targets['absolute']:g}", cells, float(targets["absolute"])))
            for occlusion in hidden if "hidden" in targets else ():
                for shape in self.settings["shapes"]:
                    cells = {t: self.hidden_ratio(exp, n, t, shape, occlusion) for t in self.trackers}
                    spec = view_occlusion(occlusion, n, self.settings["hidden_camera"])
                    lines.append(self._target_row(exp, f"{n} cameras, `{shape}`, `{spec}`: WA error against "
                                                  f"the unoccluded {n} cameras'", f"≤ x{targets['hidden']:g}",
                                                  cells, float(targets["hidden"])))
            if "lost" in targets:
                lost = {t: self._lost(self._rows(exp, n, t, ESTIMATED)) for t in self.trackers}
                ok = all(runs and count <= int(targets["lost"]) for count, runs in lost.values())
                most = int(targets["lost"])
                lines.append(f"| {exp.name} | {n} cameras, `{ESTIMATED}`: runs with a lost track (no occlusion) | "
                             + (f"≤ {most}" if most else "none") + " | "
                             + " | ".join(f"{c}/{r}" for c, r in lost.values())
                             + f" | {'yes' if ok else 'no'} |")
        return lines + ["", ("The absolute-against-WA rows pool each run's mean errors by their counts; their interval "
                             "resamples sequences (none where an experiment has one recording). A lost track: WA "
                             "above 30 mm for 10 frames or more (docs/METRICS.md)."), ""]

    @staticmethod
    def _lost(rows: Sequence[RunMetrics]) -> tuple[int, int]:
        lost = [r.values["lost_tracks"] for r in rows if math.isfinite(r.values["lost_tracks"])]
        return int(sum(v > 0 for v in lost)), len(lost)

    def _check_text(self, exp: Experiment) -> str:
        parts = []
        for n, (same, total, worst) in sorted(exp.view_checks.items()):
            parts.append(f"{n} cameras: {same}/{total} with the same keypoints, ground-truth joints within "
                         f"{worst:.1g} m" if math.isfinite(worst) else f"{n} cameras: {same}/{total} with the same "
                         "keypoints, ground truth missing from one side")
        return "; ".join(parts)

    def _tables(self, exp: Experiment, hidden: Sequence[str]) -> list[str]:
        counts = sorted(exp.views)
        recordings = exp.views[counts[0]]
        lines = [f"### Cameras: {exp.name}", "",
                 (f"{len(recordings)} recording(s)" + (f", frames {exp.frames}" if exp.frames else ", each whole")
                  + " from the first whole-hand frame. Camera 0 of the copies against the one-camera recordings: "
                  + (self._check_text(exp) or "-") + "."), "",
                 "| tracker | hand shape | cameras | WA mm | MPJPE mm | PA mm | "
                 + "".join(f"`{o}` in one view: WA mm | " for o in hidden)
                 + "lost tracks | recoveries / 100 frames | ms / frame |",
                 "|---|---|---:|---:|---:|---:|" + "---:|" * len(hidden) + "---:|---:|---:|"]
        for tracker in self.trackers:
            for shape in self.settings["shapes"]:
                for n in counts:
                    rows = self._rows(exp, n, tracker, shape)
                    if not rows:
                        continue
                    cells = [f"{pooled(rows, m)[0]:.1f}" for m in (METRIC, "mpjpe_mm", "pa_mpjpe_mm")]
                    everything = list(rows)
                    for occlusion in hidden:
                        occluded = self._rows(exp, n, tracker, shape, occlusion)
                        everything += occluded
                        cells.append(f"{pooled(occluded, METRIC)[0]:.1f}" if occluded else "-")
                    lost, runs = self._lost(everything)
                    frames = sum(r.info["frames"] for r in rows)
                    recoveries = sum(r.values["recoveries"] for r in rows if math.isfinite(r.values["recoveries"]))
                    ms = pooled(rows, "ms_per_frame")[0]
                    cells += [f"{lost}/{runs}", f"{100 * recoveries / max(frames, 1):.1f}",
                              f"{ms:.1f}" if math.isfinite(ms) else "-"]
                    lines.append(f"| {tracker} | `{shape}` | {n} | " + " | ".join(cells) + " |")
        lines += ["", ("Errors pooled over recordings and seeds (count-weighted); lost tracks over every run of the "
                       "row (unoccluded and occluded); recoveries in the unoccluded runs. ms / frame: each run's own "
                       "tracking time, from whichever sweep ran it and under its load (the one-camera runs are the "
                       "main grid's): not a cost ratio (benchmarks/bench_views.py measures that back to back)."), ""]
        lines += [f"Ratios by camera count ({exp.name}):", "",
                  "| tracker | ratio | " + " | ".join(f"{n} camera{'s' if n > 1 else ''}" for n in counts) + " |",
                  "|---|---|" + "---|" * len(counts)]
        for tracker in self.trackers:
            for text, kind, shape, occlusion in self._ratio_kinds(hidden):
                cells = [format_ratio(self._ratio(exp, kind, n, tracker, shape, occlusion)) for n in counts]
                lines.append(f"| {tracker} | {text} | " + " | ".join(cells) + " |")
        return lines + ["", "With one camera, \"in one view\" is its only view: the finger is hidden for good.", ""]

    def _ratio_kinds(self, hidden: Sequence[str]) -> list[tuple[str, str, str, str]]:
        """(text, kind, hand shape, occlusion) of each row of the ratios table."""
        kinds = [(f"`{ESTIMATED}` WA / `{TRUE}` WA", "shape", ESTIMATED, "none")]
        for shape in self.settings["shapes"]:
            kinds += [(f"WA / one camera's WA, `{shape}`", "cameras", shape, "none"),
                      (f"absolute MPJPE / WA, `{shape}`", "absolute", shape, "none")]
            kinds += [(f"`{o}` in one view: WA / unoccluded WA, `{shape}`", "hidden", shape, o) for o in hidden]
        return kinds

    def _ratio(self, exp: Experiment, kind: str, cameras: int, tracker: str, shape: str, occlusion: str
               ) -> dict[str, float]:
        if kind == "shape":
            return self.shape_ratio(exp, cameras, tracker, occlusion)
        if kind == "cameras":
            return self.camera_ratio(exp, cameras, tracker, shape)
        if kind == "absolute":
            return self.absolute_ratio(exp, cameras, tracker, shape)
        return self.hidden_ratio(exp, cameras, tracker, shape, occlusion)
