"""Screenshots of a Rerun recording at chosen frames, from a headless viewer (how docs/figures was made).

    apt-get install mesa-vulkan-drivers          # software Vulkan (llvmpipe): no GPU, no display needed
    python docs/figures/screenshot.py RUN.rrd OUT.png --frame 150 --frame 420

writes OUT_150.png, OUT_420.png (one ``--frame``: OUT.png itself). The viewer runs headless
(``rerun.experimental.ViewerClient.spawn(headless=True)``), loads the file with its default blueprint,
waits until loading is done and the start-up notices have faded, then moves the ``frame`` timeline to
each frame, paused, and saves the whole window.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

SETTLE_S = 4.0
"""After moving the timeline: time for the software renderer to draw every view."""
SCREENSHOT_TRIES = 4
"""Tries of each screenshot: on a loaded machine (load 8 on 2 cores) the software renderer misses the
viewer's deadline for a frame now and then."""
NOTICES_S = 10.0
"""After loading: the viewer's start-up notices (software rasterizer, backend) fade within this."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("out", type=Path, help="PNG to write (OUT_FRAME.png for several frames)")
    parser.add_argument("--frame", type=int, action="append", required=True, help="frame to show (repeatable)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the file to load")
    args = parser.parse_args(argv)
    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
    import rerun.experimental as rx

    client = rx.ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True)
    try:
        client.open(str(args.rrd.resolve()))
        deadline = time.monotonic() + args.timeout
        while True:
            state = client.get_state()
            if state.recordings and not state.loading:
                break
            if time.monotonic() > deadline:
                print(f"{args.rrd}: still loading after {args.timeout:g} s", file=sys.stderr)
                return 1
            time.sleep(0.5)
        time.sleep(NOTICES_S)
        for frame in args.frame:
            client.set_time("frame", sequence=frame, play_state="paused")
            time.sleep(SETTLE_S)
            out = args.out if len(args.frame) == 1 else args.out.with_name(f"{args.out.stem}_{frame}{args.out.suffix}")
            for attempt in range(SCREENSHOT_TRIES):
                try:
                    client.save_screenshot(str(out.resolve()))
                    break
                except TimeoutError:  # the software renderer on a busy machine: the frame took too long
                    if attempt == SCREENSHOT_TRIES - 1:
                        raise
                    time.sleep(SETTLE_S)
            print(f"wrote {out}")
    finally:
        client.quit()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
