"""docs/RESULTS.md's section on detector-like errors (issue 21): the ``[detectors]`` grid's tables.

Every figure is a ratio: a tracker's wrist-aligned (WA) error under a detector error model against
the same tracker's error on the clean keypoints, on the same sequences, seeds and hand shape
(``replay.evaluate.change_with_spread`` plus one, with its paired bootstrap interval over sequences,
or over frame blocks where an experiment has one recording). The ablation's rows use the same
denominator, the default tracker's clean error, so that a row shows what the user would get
without that defence.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from experiment_grid import NO_GATE, Experiment, detector_group, detector_shapes

from handreplay.replay.evaluate import BLOCK_FRAMES, RunMetrics, change_with_spread, pooled
from handreplay.tracking.corruption import parse_corruption

METRIC = "wa_mpjpe_mm"
ABLATION_TEXT = {
    NO_GATE: "without the outlier gate (`--no-outlier-gate`)",
    "no-aside": "its prior never steps aside (`step_aside` off)",
}


def format_ratio(c: Mapping[str, float]) -> str:
    """'x1.07 [1.03, 1.12] ±0.02': the ratio, its bootstrap interval and its spread over seeds."""
    if not math.isfinite(c.get("change", math.nan)):
        return "-"
    text = f"x{1 + c['change']:.2f}"
    if math.isfinite(c.get("low", math.nan)):
        text += f" [{1 + c['low']:.2f}, {1 + c['high']:.2f}]"
    if math.isfinite(c.get("seed_std", math.nan)) and c["seed_std"] > 0.005:
        text += f" ±{c['seed_std']:.2f}"
    return text


class DetectorSection:
    """The section's lines, from the report's rows (``RunMetrics`` with ``info['group']``)."""

    def __init__(self, config: Mapping[str, Any], prepared: Sequence[Experiment], rows: Sequence[RunMetrics]) -> None:
        self.config = config
        self.detectors: Mapping[str, Any] = config.get("detectors", {})
        self.prepared = [e for e in prepared if e.skipped is None]
        self.rows = rows

    def _rows(self, exp: Experiment, tracker: str, corruption: str, shape: str) -> list[RunMetrics]:
        group, canonical = detector_group(exp.name), str(parse_corruption(corruption))  # as runs name it
        return [r for r in self.rows if r.info["group"] == group and r.info["tracker"] == tracker
                and r.info["corruption"] == canonical and r.info.get("shape", "recording") == shape]

    def _units(self, exp: Experiment) -> str:
        return "recordings" if len(exp.recordings) > 1 else "blocks"

    def ratio(self, exp: Experiment, tracker: str, corruption: str, shape: str, *, base: str | None = None,
              base_corruption: str = "none", recordings: set[str] | None = None) -> dict[str, float]:
        """``tracker`` under ``corruption`` against ``base`` (default: the same tracker, its ``/no-gate`` or
        ``-no-aside`` suffix taken off) under ``base_corruption``, paired over the sequences both ran (of
        ``recordings`` where given)."""
        base = base or _default_of(tracker)
        rows = [r for r in self._rows(exp, tracker, corruption, shape)
                if recordings is None or r.info["recording"] in recordings]
        base_rows = self._rows(exp, base, base_corruption, shape)
        keep = {r.info["recording"] for r in rows}
        return change_with_spread(rows, [r for r in base_rows if r.info["recording"] in keep], METRIC,
                                  units=self._units(exp))

    def _clean_mm(self, exp: Experiment, tracker: str, shape: str) -> float:
        return pooled(self._rows(exp, tracker, "none", shape), METRIC)[0]

    def lines(self) -> list[str]:
        if not self.detectors or not any(self._present(e) for e in self.prepared):
            return []
        corruptions = list(self.detectors["corruptions"])
        trackers = list(self.detectors.get("trackers", self.config["trackers"]))
        out = ["## Detector-like errors", "",
               ("Each tracker without occlusion on the keypoints as recorded (`none`) and under each detector "
                "error model alone (`--corrupt`, docs/DETECTORS.md), over every recording's whole length from its "
                "first whole-hand frame, with the hand shapes the grid names; every run gated by the outlier process "
                "(tracking/outliers.py). Cells: the wrist-aligned error against the same tracker's on clean "
                "keypoints (same sequences, seeds and hand shape), x ratio [95 % bootstrap interval over "
                f"sequences, or over {BLOCK_FRAMES}-frame blocks where an experiment has one recording] ± spread "
                "over seeds. The error models were fixed before any figure was measured."), ""]
        out += self._targets(trackers)
        for exp in self.prepared:
            if not self._present(exp):
                continue
            out += self._tables(exp, trackers, corruptions)
            out += self._ablation(exp)
        return out

    def _present(self, exp: Experiment) -> bool:
        group = detector_group(exp.name)
        return any(r.info["group"] == group for r in self.rows)

    def _targets(self, trackers: Sequence[str]) -> list[str]:
        lines = ["### Detector errors against the targets", "",
                 "| experiment | hand shape | error model | required | " + " | ".join(trackers) + " | reached |",
                 "|---|---|---|---|" + "---|" * len(trackers) + "---|"]
        for exp in self.prepared:
            if not self._present(exp):
                continue
            for shape in detector_shapes(exp, self.config):
                for target in self.detectors.get("targets", ()):
                    if target["corruption"] not in self.detectors["corruptions"]:
                        continue
                    corruption, limit = target["corruption"], float(target["ratio"])
                    ratios = {t: self.ratio(exp, t, corruption, shape) for t in trackers}
                    ok = [math.isfinite(c["change"]) and 1 + c["change"] <= limit for c in ratios.values()]
                    required = f"≤ x{limit:g}"
                    other, against = target.get("no_worse_than"), []
                    if other:
                        required += f"; lm, pf ≤ {other}"
                        for t in ("lm", "pf"):
                            c = self.ratio(exp, t, corruption, shape, base=other, base_corruption=corruption)
                            ok.append(math.isfinite(c["change"]) and c["change"] <= 0.0)
                            against.append(f"{t} x{1 + c['change']:.2f}")
                    lines.append(f"| {exp.name} | `{shape}` | `{corruption}` | {required} | "
                                 + " | ".join(format_ratio(ratios[t]) for t in trackers)
                                 + f" | {'yes' if all(ok) else 'no'}"
                                 + (f" (vs {other}: {', '.join(against)})" if against else "") + " |")
                lines += self._smooth_target(exp, shape, trackers)
        return lines + ["", ("The swap target's second part compares lm and pf with lm-free under the same swaps "
                             "(a ratio ≤ x1.00). The smoothed rows: the fixed-interval smoothed estimate (`+rts`) "
                             "under the error model against the smoothed estimate on clean keypoints."), ""]

    def _smooth_target(self, exp: Experiment, shape: str, trackers: Sequence[str]) -> list[str]:
        smooth = self.detectors.get("smooth")
        if not smooth or shape != detector_shapes(exp, self.config)[0]:
            return []
        lines = []
        limit = float(smooth.get("ratio", math.inf))
        for corruption in smooth["corruptions"]:
            cells, ok = [], []
            for t in trackers:
                if t not in smooth.get("trackers", ["lm"]):
                    cells.append("-")
                    continue
                c = self.ratio(exp, f"{t}+rts", corruption, shape)
                cells.append(format_ratio(c))
                ok.append(math.isfinite(c["change"]) and 1 + c["change"] <= limit)
            lines.append(f"| {exp.name} | `{shape}` | `{corruption}`, smoothed (`--smooth`) | ≤ x{limit:g} | "
                         + " | ".join(cells) + f" | {'yes' if ok and all(ok) else 'no'} |")
        return lines

    def _tables(self, exp: Experiment, trackers: Sequence[str], corruptions: Sequence[str]) -> list[str]:
        lines = [f"### Detector errors: {exp.name}", ""]
        for shape in detector_shapes(exp, self.config):
            lines += [f"Hand shape `{shape}`:", "",
                      "| error model | " + " | ".join(trackers) + " | lost tracks |",
                      "|---|" + "---:|" * len(trackers) + "---:|"]
            clean = [f"{self._clean_mm(exp, t, shape):.1f} mm" for t in trackers]
            lines.append("| `none` (WA error) | " + " | ".join(clean) + f" | {self._lost(exp, trackers, 'none', shape)} |")
            for corruption in corruptions:
                if not any(self._rows(exp, t, corruption, shape) for t in trackers):
                    continue  # a secondary shape's grid leaves some error models out
                cells = [format_ratio(self.ratio(exp, t, corruption, shape)) for t in trackers]
                lines.append(f"| `{corruption}` | " + " | ".join(cells)
                             + f" | {self._lost(exp, trackers, corruption, shape)} |")
            lines.append("")
        return lines

    def _lost(self, exp: Experiment, trackers: Sequence[str], corruption: str, shape: str) -> str:
        rows = [r for t in trackers for r in self._rows(exp, t, corruption, shape)]
        lost = [r.values["lost_tracks"] for r in rows if math.isfinite(r.values["lost_tracks"])]
        return f"{int(sum(lost))}/{len(lost)}" if lost else "-"

    def _ablation(self, exp: Experiment) -> list[str]:
        ablation = self.detectors.get("ablation")
        if not ablation:
            return []
        shape = detector_shapes(exp, self.config)[0]
        corruptions = ["none", *(c for c in ablation.get("corruptions", self.detectors["corruptions"])
                                 if c in self.detectors["corruptions"])]
        group = detector_group(exp.name)
        present = {r.info["tracker"] for r in self.rows if r.info["group"] == group}
        ablated = [t for t in present if t.endswith(f"/{NO_GATE}") or t.endswith("-no-aside")]
        if not ablated:
            return []
        order = [*self.config["trackers"], *ablation.get("variants", ())]
        ablated.sort(key=lambda t: (order.index(_default_of(t)) if _default_of(t) in order else len(order), t))
        lines = [f"#### What each defence buys: {exp.name}", "",
                 (f"Hand shape `{shape}`, on the sequences the ablation ran (`[detectors.ablation]`). Each cell: "
                  "the WA error against the default tracker's on clean keypoints, the same sequences and seeds; "
                  "the default tracker's own row first."), "",
                 "| tracker | what it is | " + " | ".join(f"`{c}`" for c in corruptions) + " |",
                 "|---|---|" + "---|" * len(corruptions)]
        for base in dict.fromkeys(_default_of(t) for t in ablated):
            mine = [t for t in ablated if _default_of(t) == base]
            keep = {r.info["recording"] for t in mine for r in self._rows(exp, t, "none", shape)}
            default_cells = [format_ratio(self.ratio(exp, base, c, shape, recordings=keep)) for c in corruptions]
            lines.append(f"| {base} | the default | " + " | ".join(default_cells) + " |")
            for t in mine:
                what = ABLATION_TEXT[NO_GATE if t.endswith(f"/{NO_GATE}") else "no-aside"]
                lines.append(f"| {t} | {what} | " + " | ".join(format_ratio(self.ratio(exp, t, c, shape))
                                                            for c in corruptions) + " |")
        return lines + [""]


def _default_of(tracker: str) -> str:
    """The tracker an ablation row takes a defence from: ``lm/no-gate`` -> ``lm``, ``pf-no-aside`` -> ``pf``."""
    if tracker.endswith(f"/{NO_GATE}"):
        return tracker[: -len(NO_GATE) - 1]
    if tracker.endswith("-no-aside"):
        return tracker[: -len("-no-aside")]
    return tracker
