"""Write the tiny inputs the README's import commands name, from the bundled demo recording.

    python recordings/samples/make_samples.py [OUT]   # rewrites recordings/samples/ (or writes OUT/)

- ``openpose_json/``: frames 0-59 of the demo's observed keypoints as OpenPose ``--write_json``
  files (``hand_right_keypoints_2d``), for ``recorder import openpose``.
- ``clip.mp4``: the same 60 frames rendered as a flat skin-coloured hand with a forearm on a plain
  background (mp4v, 640 x 480, 30 fps), for ``recorder video``. It is a drawing, not a photograph:
  MediaPipe finds the hand in part of the frames only, which is what the importer must cope with.
- ``broken.mcap``: the demo written in 64 KiB chunks and cut off a quarter into its data (as by a
  crash), for ``replay recover`` and ``recorder info --recover``.

The JSON files are byte-identical on every run; ``broken.mcap`` follows the MCAP writer's bytes and
``clip.mp4`` OpenCV's encoder, so ``tests/test_samples.py`` checks what matters of them: the demo's
first frames survive the cut, and the clip has 60 frames of 640 x 480.

Nothing here is real data: everything derives from the synthetic demo (``recordings/README.md``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.schemas import SKELETON_EDGES

HERE = Path(__file__).resolve().parent
DEMO = HERE.parent / "demo.mcap"
FRAMES = 60
_SKIN, _BACKGROUND = (120, 160, 215), (40, 60, 80)  # BGR


def openpose_files(keypoints: np.ndarray, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.json"):
        old.unlink()
    for i, kp in enumerate(keypoints):
        hand = [round(float(v), 3) for v in np.where(kp[:, 2:] > 0, kp, 0.0).reshape(-1)]
        person = {"person_id": [-1], "pose_keypoints_2d": [], "face_keypoints_2d": [],
                  "hand_left_keypoints_2d": [], "hand_right_keypoints_2d": hand}
        text = json.dumps({"version": 1.3, "people": [person]}, separators=(",", ":"))
        (out / f"clip_{i:012d}_keypoints.json").write_text(text + "\n")


def render(uv: np.ndarray, depth: float) -> np.ndarray:
    """A flat hand: palm polygon, fingers and a forearm as round-capped thick lines."""
    img = np.full((480, 640, 3), _BACKGROUND, np.uint8)
    half = 615 * 0.009 / depth  # a finger's half-width, ~9 mm, in pixels
    wrist, middle = uv[0], uv[9]
    arm = wrist + 3.0 * (wrist - middle)
    cv2.line(img, tuple(wrist.astype(int)), tuple(arm.astype(int)), _SKIN, int(5 * half), cv2.LINE_AA)
    palm = uv[[0, 1, 2, 5, 9, 13, 17]].astype(np.int32)
    cv2.fillConvexPoly(img, cv2.convexHull(palm), _SKIN, lineType=cv2.LINE_AA)
    for a, b in SKELETON_EDGES:
        cv2.line(img, tuple(uv[a].astype(int)), tuple(uv[b].astype(int)), _SKIN, int(max(2, 2.4 * half)), cv2.LINE_AA)
    for p in uv:
        cv2.circle(img, tuple(p.astype(int)), int(max(2, 1.2 * half)), _SKIN, -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (5, 5), 0)


def video(uv: np.ndarray, depth: np.ndarray, path: Path) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 30.0, (640, 480))
    try:
        for frame_uv, z in zip(uv, depth, strict=True):
            writer.write(render(frame_uv, float(z)))
    finally:
        writer.release()


def main(out: Path = HERE) -> None:
    rec = read_recording(DEMO)
    out.mkdir(parents=True, exist_ok=True)
    openpose_files(rec.keypoints[:FRAMES], out / "openpose_json")
    assert rec.joints is not None
    uv = rec.camera.project(rec.joints[:FRAMES])
    video(uv, rec.joints[:FRAMES, :, 2].mean(axis=1), out / "clip.mp4")
    # The demo in small chunks, cut a quarter in: the complete chunks before the cut are salvageable.
    whole = out / ".whole.mcap"
    write_recording(whole, rec, overwrite=True, chunk_size=64 << 10)
    data = whole.read_bytes()
    whole.unlink()
    (out / "broken.mcap").write_bytes(data[: len(data) // 4])
    print(f"wrote {out / 'openpose_json'} ({FRAMES} files), {out / 'clip.mp4'}, {out / 'broken.mcap'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
