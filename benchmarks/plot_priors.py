"""Plot a priors file: explained variance per action, and each action's mean motion with its
first eigen-motions (a_i = +-2, two prior standard deviations).

    PYTHONPATH=. python benchmarks/plot_priors.py PRIORS --out DIR [--angles 1,5,6,9] [--action NAME]

Writes DIR/explained_variance.png and DIR/mean_motion_<action>.png (matplotlib, Agg backend).
The explained-variance curve stops at the file's latent dimension q; ``bench_priors.py
--plots`` draws it up to the largest q the training set allows.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from handreplay.common.errors import InputError  # noqa: E402
from handreplay.formats.priors_file import Priors, load_priors

ANGLE_NAMES = [f"{f} {j}" for f in ("thumb", "index", "middle", "ring", "little")
               for j in ("abd", "flex1", "flex2", "flex3")]


def plot_explained_variance(priors: Priors, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, a in priors.actions.items():
        cum = np.cumsum(a.explained_variance_ratio)
        ax.plot(np.arange(1, len(cum) + 1), cum, marker="o", ms=3, label=f"{name} ({a.n_executions} ex.)")
    ax.set_xlabel("latent dimensions q")
    ax.set_ylabel("explained variance (training executions)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("explained variance per action")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_mean_motion(priors: Priors, action: str, angles: Sequence[int], path: Path, n_modes: int = 2) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = priors.actions[action].model
    mu = np.linspace(0, 1, 200)
    zero = np.zeros((len(mu), m.n_components))
    fig, axes = plt.subplots(1, len(angles), figsize=(3.3 * len(angles), 3.6), sharex=True, squeeze=False)
    colors = ("tab:red", "tab:blue", "tab:green")
    for col, k in enumerate(angles):
        ax = axes[0, col]
        ax.plot(mu, np.degrees(m.pose(mu, zero)[:, k]), "k", lw=2, label="mean")
        for i in range(min(n_modes, m.n_components)):
            for sign, style in ((2.0, "-"), (-2.0, "--")):
                a = zero.copy()
                a[:, i] = sign
                ax.plot(mu, np.degrees(m.pose(mu, a)[:, k]), color=colors[i % 3], ls=style, lw=1,
                        label=f"a{i + 1} = {sign:+.0f}" if col == 0 else None)
        ax.plot(m.phases, np.degrees(m.mean[:, k]), "k.", ms=5)
        ax.set_title(ANGLE_NAMES[k])
        ax.set_xlabel("phase mu")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("degrees")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{action}: mean motion and first eigen-motions (a_i = +-2 prior std)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("priors", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    ap.add_argument("--angles", default="1,5,6,9", help="finger-angle indices 0-19 to plot (default 1,5,6,9)")
    ap.add_argument("--action", action="append", help="action(s) to plot (default: all)")
    args = ap.parse_args(argv)
    try:
        priors = load_priors(args.priors)
        angles = [int(x) for x in args.angles.split(",")]
        if any(not 0 <= k < 20 for k in angles):
            raise InputError(f"--angles must be in 0..19, got {args.angles}")
        actions = args.action or list(priors.actions)
        for a in actions:
            if a not in priors.actions:
                raise InputError(f"no action {a!r} in the priors (has: {', '.join(priors.actions)})", args.priors)
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "explained_variance.png"
        plot_explained_variance(priors, path)
        print(f"wrote {path}")
        for a in actions:
            path = args.out / f"mean_motion_{re.sub(r'[^A-Za-z0-9._-]', '_', a)}.png"
            plot_mean_motion(priors, a, angles, path)
            print(f"wrote {path}")
    except (InputError, ValueError) as error:
        print(f"plot_priors: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
