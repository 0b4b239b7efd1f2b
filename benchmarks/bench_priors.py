"""Benchmark: action priors on held-out subjects (issue 4, item 5).

For each latent dimension q it prints, on executions of subjects not used for training:

- reconstruction error of the 20 finger angles in degrees (RMS and mean absolute):
  ``aligned``: the execution aligned at its key postures (12 frames), latent = PPCA
  posterior mean (eq. 3.6), reconstruction W <x> + mean; ``frames``: the raw frames,
  phases and latent estimated by ``MotionModel.project`` (DTW + posterior mean, no key
  frames used); q = 0 is the mean motion alone;
- classification accuracy from complete executions: ``keys``: aligned at the key
  postures and scored by each action's PPCA density; ``dtw``: phases estimated per model
  (no key frames).

Data sets:

(a) synthetic (``recorder.synth``): train subjects 0-5 of seed 0 (the bundled training
    set's generator settings, 2 executions per action), test subjects 200-209 (held out);
(b) DexYCB cross-subject (``--dexycb PATH``): train subjects 01-07, test 08-10, actions =
    objects, finger angles from the joints importer (``tracking.ik`` fits); all 20 objects
    and a set of 5 chosen a priori for distinct grasps (``FIVE_OBJECTS``). Nothing is tuned
    on subjects 08-10: the settings are fixed below.

    PYTHONPATH=. python benchmarks/bench_priors.py [--dexycb ../shared/data/dexycb-grasps]
        [--dexycb-recordings DIR] [--max-q 10] [--plots DIR]

``--dexycb-recordings DIR`` reads recordings made by ``recorder import joints`` instead of
importing the archive in memory. ``--plots DIR`` writes explained_variance_*.png and
mean_motion_*.png (matplotlib, Agg backend).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from handreplay.formats.recording import Recording  # noqa: E402
from handreplay.replay.training import executions_of
from handreplay.tracking.alignment import align_executions, warp  # noqa: E402
from handreplay.tracking.motion_model import MotionModel  # noqa: E402
from handreplay.tracking.ppca import PPCA, max_components, sample_eigenvalues  # noqa: E402

N_FRAMES = 12
FIVE_OBJECTS = ("003_cracker_box", "011_banana", "024_bowl", "037_scissors", "040_large_marker")
"""Chosen before any result, by object shape: large box (wide flat grasp), banana (power
wrap of a curved elongated object), bowl (wide rim / spherical), scissors (thin flat
handle, pinch), large marker (thin cylinder, precision / tripod)."""
TRAIN_SUBJECTS = tuple(f"subject-{i:02d}" for i in range(1, 8))
TEST_SUBJECTS = tuple(f"subject-{i:02d}" for i in range(8, 11))
ANGLE_NAMES = [f"{f} {j}" for f in ("thumb", "index", "middle", "ring", "little")
               for j in ("abd", "flex1", "flex2", "flex3")]


@dataclass(frozen=True)
class Ex:
    action: str
    angles: np.ndarray
    keys: tuple[int, int, int] | None
    subject: str


def executions(recordings: Iterable[Recording]) -> list[Ex]:
    out = []
    for rec in recordings:
        for action, angles, keys in executions_of(rec):
            out.append(Ex(action, angles, keys, rec.info.subject))
    return out


def fit_models(train: Sequence[Ex], q: int, seed: int = 0) -> tuple[dict[str, MotionModel], dict[str, np.ndarray]]:
    models, aligned = {}, {}
    for index, name in enumerate(sorted({e.action for e in train})):
        items = [e for e in train if e.action == name]
        X = align_executions([e.angles for e in items], [e.keys for e in items], n_frames=N_FRAMES).aligned
        aligned[name] = X.reshape(len(items), -1)
        if q == 0:
            continue
        fit = PPCA(q, random_state=np.random.default_rng([seed, index])).fit(aligned[name])
        models[name] = MotionModel.from_ppca(fit.mean_, fit.W_, fit.sigma2_, N_FRAMES, name)
    return models, aligned


def evaluate(train: Sequence[Ex], test: Sequence[Ex], qs: Sequence[int], *, dtw: bool = True) -> list[dict]:
    rows = []
    qs = sorted(set(qs) | {0})
    sse0 = 1.0
    actions = sorted({e.action for e in train})
    test = [e for e in test if e.action in actions]
    test_aligned = np.stack([warp(e.angles, e.keys, N_FRAMES) for e in test]) if test else np.zeros((0, N_FRAMES, 20))
    for q in qs:
        t0 = time.perf_counter()
        models, aligned = fit_models(train, q)
        err_aligned, err_frames = [], []
        correct_keys = correct_dtw = 0
        for e, x in zip(test, test_aligned):
            if q == 0:
                recon = aligned[e.action].mean(axis=0).reshape(N_FRAMES, 20)
                err_aligned.append(recon - x)
                continue
            m = models[e.action]
            a, _ = m.posterior_latent(x, m.phases)
            err_aligned.append(m.pose(m.phases, np.tile(a, (N_FRAMES, 1))) - x)
            scores = {n: float(mm.aligned_log_likelihood(x)[0]) for n, mm in models.items()}
            correct_keys += max(scores, key=scores.get) == e.action
            if dtw:
                err_frames.append(m.project(e.angles).poses - e.angles)
                s2 = {n: mm.log_likelihood(e.angles) for n, mm in models.items()}
                correct_dtw += max(s2, key=s2.get) == e.action
        ea = np.degrees(np.concatenate([r.ravel() for r in err_aligned]))
        if q == 0:
            sse0 = float(np.sum(ea**2))
        row = {
            "q": q,
            "aligned_rms": float(np.sqrt(np.mean(ea**2))),
            "aligned_mae": float(np.mean(np.abs(ea))),
            "heldout_ev": 1.0 - float(np.sum(ea**2)) / sse0,
            "n_test": len(test),
            "seconds": time.perf_counter() - t0,
        }
        if q > 0:
            row["acc_keys"] = correct_keys / len(test)
            if dtw:
                ef = np.degrees(np.concatenate([r.ravel() for r in err_frames]))
                row["frames_rms"] = float(np.sqrt(np.mean(ef**2)))
                row["frames_mae"] = float(np.mean(np.abs(ef)))
                row["acc_dtw"] = correct_dtw / len(test)
        rows.append(row)
    return rows


def print_table(title: str, rows: list[dict], n_actions: int) -> None:
    print(f"\n{title}  (chance {100.0 / n_actions:.0f} %)")
    print(f"{'q':>3} {'aligned RMS':>11} {'MAE':>6} {'held-out EV':>11} {'frames RMS':>10} {'MAE':>6} "
          f"{'acc keys':>8} {'acc dtw':>8} {'s':>6}")

    def cell(r: dict, key: str, width: int, scale: float = 1.0, digits: int = 2) -> str:
        return f"{scale * r[key]:{width}.{digits}f}" if key in r else f"{'-':>{width}}"

    for r in rows:
        print(f"{r['q']:>3} {cell(r, 'aligned_rms', 11)} {cell(r, 'aligned_mae', 6)} "
              f"{cell(r, 'heldout_ev', 11, 1, 3)} {cell(r, 'frames_rms', 10)}"
              f" {cell(r, 'frames_mae', 6)} {cell(r, 'acc_keys', 8, 100, 1)} {cell(r, 'acc_dtw', 8, 100, 1)}"
              f" {r['seconds']:6.1f}")
    print(f"(test executions: {rows[0]['n_test']}; errors in degrees over the 20 finger angles; held-out EV ="
          " 1 - SSE(q) / SSE(0), the share of the test executions' deviation from the training mean motion"
          " that the posterior-mean reconstruction explains; accuracies in %)")


def synthetic(n_train_subjects: int | None = None, n_test_subjects: int = 10) -> tuple[list[Ex], list[Ex]]:
    from handreplay.recorder.synth.generator import generate_sequence, make_subjects
    from handreplay.recorder.synth.presets import PRESETS

    preset = PRESETS["train"]
    train = [generate_sequence(s, preset.actions, executions_per_action=preset.executions_per_action)
             for s in make_subjects(0, n_train_subjects or preset.subjects, preset.settings, preset.first_subject)]
    test = [generate_sequence(s, preset.actions, executions_per_action=2)
            for s in make_subjects(0, n_test_subjects, preset.settings, first=200)]
    return executions(train), executions(test)


def dexycb(archive_path: Path | None, recordings_dir: Path | None) -> list[Ex]:
    if recordings_dir is not None:
        from handreplay.formats.recording_io import read_recording

        paths = sorted(recordings_dir.glob("*.mcap"))
        return executions(read_recording(p) for p in paths)
    from handreplay.recorder.importers.joints import JointsImportOptions, load_archive, select, sequence_recording

    archive = load_archive(archive_path)
    options = JointsImportOptions()
    seqs = select(archive)
    workers = max(1, (os.cpu_count() or 1))
    if workers > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(workers, initializer=_init_worker, initargs=(archive, options)) as pool:
            recs = pool.map(_import_one, seqs, chunksize=8)
    else:
        recs = [sequence_recording(archive, s, options) for s in seqs]
    return executions(recs)


_STATE: dict = {}


def _init_worker(archive, options) -> None:
    _STATE["archive"], _STATE["options"] = archive, options


def _import_one(seq: int) -> Recording:
    from handreplay.recorder.importers.joints import sequence_recording

    return sequence_recording(_STATE["archive"], seq, _STATE["options"])


def plot(out_dir: Path, tag: str, train: Sequence[Ex], q: int = 2) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    actions = sorted({e.action for e in train})
    _, aligned = fit_models(train, 0)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in actions:
        ev = sample_eigenvalues(aligned[name])
        qmax = max_components(*aligned[name].shape)
        cum = np.cumsum(ev) / ev.sum()
        ax.plot(np.arange(1, qmax + 1), cum[:qmax], marker="o", ms=3, label=name)
    ax.set_xlabel("latent dimensions q")
    ax.set_ylabel("explained variance (training executions)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{tag}: explained variance per action")
    paths = [out_dir / f"explained_variance_{tag}.png"]
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    models, _ = fit_models(train, q)
    name = actions[0]
    m = models[name]
    mu = np.linspace(0, 1, 200)
    angles = (1, 5, 6, 9)  # thumb CMC flexion; index base, middle flexion; middle base flexion
    fig, axes = plt.subplots(1, len(angles), figsize=(13, 3.6), sharex=True)
    for ax, k in zip(axes, angles):
        base = m.pose(mu, np.zeros((len(mu), m.n_components)))
        ax.plot(mu, np.degrees(base[:, k]), "k", lw=2, label="mean")
        for i, color in zip(range(min(2, m.n_components)), ("tab:red", "tab:blue")):
            for sign, style in ((2.0, "-"), (-2.0, "--")):
                a = np.zeros((len(mu), m.n_components))
                a[:, i] = sign
                ax.plot(mu, np.degrees(m.pose(mu, a)[:, k]), color=color, ls=style, lw=1,
                        label=f"a{i + 1} = {sign:+.0f}" if k == angles[0] else None)
        ax.set_title(ANGLE_NAMES[k])
        ax.set_xlabel("phase mu")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("degrees")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{tag}: {name}: mean motion and first eigen-motions (a_i = +-2 prior std)")
    fig.tight_layout()
    path = out_dir / f"mean_motion_{tag}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [*paths, path]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-q", type=int, default=10)
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--synthetic-train-subjects", type=int, default=6,
                    help="synthetic training subjects 0..N-1 (default 6, as the bundled training set)")
    ap.add_argument("--dexycb", type=Path, help="DexYCB-grasps archive folder (imports in memory, needs tracking.ik)")
    ap.add_argument("--dexycb-recordings", type=Path, help="folder of recordings from `recorder import joints`")
    ap.add_argument("--dexycb-dtw", action="store_true", help="also the DTW (no key frames) columns on DexYCB (slow)")
    ap.add_argument("--plots", type=Path, help="write PNG plots into this folder")
    args = ap.parse_args(argv)

    if not args.no_synthetic:
        t0 = time.perf_counter()
        train, test = synthetic(args.synthetic_train_subjects)
        n_train = min(sum(e.action == a for e in train) for a in {e.action for e in train})
        qs = list(range(0, min(args.max_q, max_components(n_train, N_FRAMES * 20)) + 1))
        print(f"(a) synthetic: {len(train)} training executions (subjects 0-{args.synthetic_train_subjects - 1}),"
              f" {len(test)} test executions"
              f" (subjects 200-209); generated in {time.perf_counter() - t0:.1f} s")
        rows = evaluate(train, test, qs)
        print_table("(a) synthetic held-out subjects, 5 actions", rows, 5)
        if args.plots:
            for p in plot(args.plots, "synthetic", train):
                print(f"wrote {p}")

    if args.dexycb or args.dexycb_recordings:
        t0 = time.perf_counter()
        allex = dexycb(args.dexycb, args.dexycb_recordings)
        train = [e for e in allex if e.subject in TRAIN_SUBJECTS]
        test = [e for e in allex if e.subject in TEST_SUBJECTS]
        print(f"\n(b) DexYCB: {len(train)} training executions (subjects 01-07), {len(test)} test executions"
              f" (subjects 08-10); loaded in {time.perf_counter() - t0:.1f} s")
        n_train = min(sum(e.action == a for e in train) for a in {e.action for e in train})
        qs = [q for q in (0, 1, 2, 4, 6, 8, 12, 16, 24, 32) if q <= min(args.max_q * 4, max_components(n_train, 240))]
        rows = evaluate(train, test, qs, dtw=args.dexycb_dtw)
        print_table("(b) DexYCB cross-subject, all 20 objects", rows, 20)
        five_train = [e for e in train if e.action in FIVE_OBJECTS]
        five_test = [e for e in test if e.action in FIVE_OBJECTS]
        rows5 = evaluate(five_train, five_test, qs, dtw=args.dexycb_dtw)
        print_table(f"(b) DexYCB cross-subject, 5 objects {', '.join(FIVE_OBJECTS)}", rows5, 5)
        if args.plots:
            for p in plot(args.plots, "dexycb", train):
                print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
