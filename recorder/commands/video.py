"""``recorder video FILE|DIR --detector mediapipe``: a recording from frames through a 2D hand detector."""

from __future__ import annotations

import argparse
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.recorder.importers.options import add_camera_arguments


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "video",
        help="detect 2D hand keypoints in a video or image folder (MediaPipe, extra 'detect') into one MCAP",
        description=(
            "Run MediaPipe Hands offline on every frame of a video file (tracking mode) or a folder of images "
            "(sorted by name, static mode) and write the frames (JPEG) and 21 keypoints per frame. MediaPipe gives "
            "no per-landmark confidence: every landmark of the chosen hand gets its handedness score, landmarks "
            "outside the image and frames without the hand get 0. Needs pip install 'handreplay[detect]'."
        ),
    )
    p.add_argument("input", type=Path, help="video file (anything OpenCV reads) or folder of images")
    p.add_argument("--out", type=Path, required=True, help="output .mcap file")
    p.add_argument("--detector", choices=("mediapipe",), default="mediapipe", help="2D detector (default mediapipe)")
    p.add_argument("--hand", choices=("any", "right", "left"), default="any",
                   help="which hand: the person's right or left, or any (highest handedness score; default)")
    p.add_argument("--selfie", action="store_true",
                   help="the images are mirrored (selfie camera): take MediaPipe's handedness label as it is")
    p.add_argument("--static", action="store_true", help="detect every video frame independently (static mode)")
    p.add_argument("--min-detection-confidence", type=float, default=0.5, help="MediaPipe's threshold (default 0.5)")
    p.add_argument("--model-complexity", type=int, choices=(0, 1), default=1, help="MediaPipe model (default 1)")
    p.add_argument("--fps", type=float, help="frame rate (default: the video's; 30 for folders)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of the stored frames (default 90)")
    p.add_argument("--no-images", action="store_true", help="do not store the frames")
    p.add_argument("--subject", default="unknown", help="subject name stored")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    add_camera_arguments(p, calibration=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.input.exists():  # a missing input: one line at once, before the imports below
        raise InputError("no such file or folder", args.input)
    # The importers load numpy, cv2 and mediapipe: imported here, so that --help and argument errors answer at once.
    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.importers import shared, video

    if args.fps is not None:
        shared.check_fps(args.fps)
    check_output(args.out, overwrite=args.force, what=".mcap file")
    camera = None
    if any(getattr(args, k) is not None for k in ("calibration", "fx", "fy", "cx", "cy", "width", "height")):
        camera = shared.camera_from_args(args)
    static = args.static or args.input.is_dir()
    settings = {"static_image_mode": static, "min_detection_confidence": args.min_detection_confidence,
                "model_complexity": args.model_complexity, "max_num_hands": 2}
    detect, close = video.mediapipe_detector(static, min_detection_confidence=args.min_detection_confidence,
                                             model_complexity=args.model_complexity)
    try:
        options = video.VideoImportOptions(hand=args.hand, selfie=args.selfie, fps=args.fps, camera=camera,
                                           jpeg_quality=args.jpeg_quality, images=not args.no_images,
                                           subject=args.subject, detector_settings=settings)
        recording = video.video_recording(args.input, detect, options)
    finally:
        close()
    write_recording(args.out, recording, overwrite=args.force)
    found = recording.info.extra["frames_with_hand"]
    print(f"wrote {args.out}: {recording.n_frames} frames, hand found in {found}")
    return 0
