"""A live source whose detector keeps up: a video whose frames carry their index, and a detector that
answers with a recording's keypoints for that index.

MediaPipe takes 30-100 ms a frame on this project's 2-core machine, more than a 30 fps source allows,
so its drops hide what the live path itself costs. ``coded_video`` writes a recording's frames as a
video (frame i: its index as 16 black or white squares across the top, ``CODE_BITS``), and
``RecordedDetector`` reads the index back from the image and gives the recording's keypoints of that
frame, in well under a millisecond: the live path (capture, queue, recording, tracker, view) with a
detector that keeps up, as ``benchmarks/bench_live.py`` and ``tests/test_replay_live.py`` need.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handreplay.common.errors import InputError
from handreplay.recorder.importers.video import Detection

CODE_BITS = 16
"""Squares across the top of a coded frame: its index in binary, most significant first (65,536 frames)."""
CODE_ROWS = 40
"""Height of the squares, in pixels: big enough that MJPEG's 8 x 8 blocks keep each one black or white."""
SCORE = 0.9
"""The detection score given to every visible keypoint (MediaPipe gives one score a hand)."""


def code_image(index: int, width: int, height: int) -> np.ndarray:
    """A BGR frame of mid grey with ``index`` as squares across its top."""
    if not 0 <= index < 1 << CODE_BITS:
        raise InputError(f"a coded video holds at most {1 << CODE_BITS} frames, not {index + 1}")
    image = np.full((height, width, 3), 128, dtype=np.uint8)
    side = width // CODE_BITS
    for bit in range(CODE_BITS):
        image[:CODE_ROWS, bit * side:(bit + 1) * side] = 255 if index >> (CODE_BITS - 1 - bit) & 1 else 0
    return image


def read_code(image: np.ndarray) -> int:
    """The index ``code_image`` wrote into ``image`` (BGR or RGB)."""
    side = image.shape[1] // CODE_BITS
    squares = image[4:CODE_ROWS - 4, : side * CODE_BITS].reshape(CODE_ROWS - 8, CODE_BITS, side, -1)
    bits = squares.mean(axis=(0, 2, 3)) > 128
    return int(np.dot(bits, 1 << np.arange(CODE_BITS - 1, -1, -1)))


def coded_video(path: Path, n_frames: int, width: int, height: int, fps: float) -> Path:
    """An MJPEG .avi of ``n_frames`` coded frames at ``fps``."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (width, height))
    for i in range(n_frames):
        writer.write(code_image(i, width, height))
    writer.release()
    return path


class RecordedDetector:
    """A ``Detector`` that answers frame i of a coded video with ``keypoints[i]`` ((n, 21, 3) pixels and
    confidence, of a ``width`` x ``height`` camera): the visible ones (confidence > 0) as one right hand of
    score ``SCORE``, the hidden ones outside the image (so ``recorder live`` stores them hidden)."""

    def __init__(self, keypoints: np.ndarray, width: int, height: int) -> None:
        self.keypoints = np.asarray(keypoints, dtype=np.float64)
        self.size = np.array([width, height], dtype=np.float64)

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        index = read_code(rgb)
        if index >= len(self.keypoints):
            return []
        kp = self.keypoints[index]
        landmarks = np.where(kp[:, 2:] > 0, kp[:, :2] / self.size, -1.0)
        return [Detection("Right", SCORE, landmarks)]
