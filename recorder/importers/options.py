"""The camera options the importers' commands share (``recorder import``, ``recorder video``), in a module of
the standard library alone, so that the commands' ``--help`` answers at once (issue 26); ``common.camera_from_args``
reads them back."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_camera_arguments(parser: argparse.ArgumentParser, *, calibration: bool = False) -> None:
    """``--fx --fy --cx --cy --width --height`` (defaults: docs/DESIGN.md's camera) and maybe ``--calibration``."""
    group = parser.add_argument_group("camera (default fx=fy=615, cx=320, cy=240, 640 x 480)")
    if calibration:
        group.add_argument(
            "--calibration",
            type=Path,
            metavar="JSON",
            help='intrinsics file: {"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..} '
            "(pixels; width and height integers); the flags below override single values",
        )
    for name, default in (("fx", 615.0), ("fy", 615.0), ("cx", 320.0), ("cy", 240.0)):
        group.add_argument(f"--{name}", type=float, default=None, help=f"pixels (default {default:g})")
    group.add_argument("--width", type=int, default=None, help="image width in pixels (default 640)")
    group.add_argument("--height", type=int, default=None, help="image height in pixels (default 480)")
