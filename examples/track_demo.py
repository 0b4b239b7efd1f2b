"""Track the bundled demo with and without action priors, under occlusion, and plot the error over time.

    python examples/track_demo.py [OUT_DIR] [FRAMES]     e.g. python examples/track_demo.py demo-out 0:200
"""

import sys
from pathlib import Path

import matplotlib.pyplot as plt

import handreplay as hr

out = Path(sys.argv[1] if len(sys.argv) > 1 else "demo-out")
frames = sys.argv[2] if len(sys.argv) > 2 else None
out.mkdir(parents=True, exist_ok=True)
fig, ax = plt.subplots(figsize=(9, 3.5))
for tracker in ("lm-free", "lm"):
    spec = hr.RunSpec(tracker=tracker, occlusion="fingers=0.5:20", frames=frames, out=out / f"demo-{tracker}.run.mcap",
                      rerun="none", timings=False, force=True)  # no recording given: the bundled demo
    summary = hr.run(spec)
    metrics = hr.evaluate_file(spec.out)
    mean = metrics.values["occ_wa_mpjpe_mm"]
    ax.plot(metrics.series.frames, metrics.series.occ_wa_mm, lw=1, label=f"{tracker} (mean {mean:.1f} mm)")
    print(f"{tracker}: {summary.frames} frames, wrist-aligned error of the occluded keypoints {mean:.1f} mm")
ax.set(xlabel="frame", ylabel="occluded keypoints' error (mm)",  # wrist-aligned (docs/METRICS.md)
       title="demo: one finger hidden in half of the 20-frame windows (fingers=0.5:20)")
ax.legend()
fig.savefig(out / "error_over_time.png", dpi=120, bbox_inches="tight")
print(f"wrote {out / 'error_over_time.png'}")
