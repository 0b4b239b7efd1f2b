"""Simulated occlusion at replay time: which keypoints the tracker may not see, frame by frame.

A spec is a comma-separated list of items (order does not matter; ``none`` is the empty spec):

- ``drop=R``: every keypoint is hidden independently with probability R in each frame.
- ``burst=L`` (with ``drop``): a dropped keypoint stays hidden for L frames. Hidden runs
  start with probability ``p = R / (L (1 - R) + R)`` a frame, so the hidden fraction stays
  about R (a renewal process of runs of L frames and geometric gaps of mean 1/p - 1).
- ``fingers=F:L``: frames are cut into windows of L frames; each window hides one whole
  finger (chosen at random, its four keypoints) with probability F.
- ``finger=NAME@A-B``: finger NAME (thumb, index, middle, ring, little) hidden in frames
  A..B-1 (may repeat).
- ``blackout=A-B``: every keypoint hidden in frames A..B-1 (may repeat);
  ``blackouts=F:L``: windows of L frames, each wholly hidden with probability F.

Several cameras: the items above hide keypoints in every camera alike (the hand is hidden, not a
view). An item prefixed ``camC:`` applies to camera C only (``cam1:finger=index@40-60`` hides the
index finger from camera 1 and leaves camera 0 seeing it; ``cam2:drop=0.2``): the prefix repeats on
every item of that camera, and a camera's random items draw from a stream of their own.
``occlusion_masks`` gives every camera's mask; ``occlusion_mask`` camera 0's, which is what a
one-camera tracker sees (exactly the mask of the spec without its ``camC:`` items for C >= 1).

Frames are indices into the whole recording, so a replay of a frame range sees the same
occlusion on those frames as a replay of everything. The mask is drawn from the
``numpy.random.Generator`` handed in, in a fixed order, so a spec and a seed always give
the same mask.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from handreplay.tracking.hand_model import N_KEYPOINTS

FINGERS = ("thumb", "index", "middle", "ring", "little")
FINGER_KEYPOINTS = {name: tuple(range(1 + 4 * i, 5 + 4 * i)) for i, name in enumerate(FINGERS)}
"""Keypoints of each finger (OpenPose / MediaPipe order); the wrist belongs to none."""
_RANGE = re.compile(r"^(\d+)-(\d+)$")
_CAMERA = re.compile(r"^cam(\d+):(.*)$")
MAX_CAMERA_INDEX = 63


@dataclass(frozen=True)
class OcclusionSpec:
    """A parsed occlusion spec (see the module docstring)."""

    drop: float = 0.0
    burst: int = 1
    fingers: tuple[float, int] | None = None
    finger_ranges: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)
    blackouts: tuple[float, int] | None = None
    blackout_ranges: tuple[tuple[int, int], ...] = field(default_factory=tuple)
    views: tuple[tuple[int, OcclusionSpec], ...] = field(default_factory=tuple)
    """Per-camera items (``camC:``): (camera, its spec), cameras ascending, each spec without views."""

    def __post_init__(self) -> None:
        cameras = [c for c, _ in self.views]
        if cameras != sorted(set(cameras)) or any(not 0 <= c <= MAX_CAMERA_INDEX for c in cameras):
            raise ValueError(f"per-camera occlusion needs distinct cameras 0 .. {MAX_CAMERA_INDEX} in order, got {cameras}")
        if any(sub.views for _, sub in self.views):
            raise ValueError("a camera's occlusion items cannot name cameras themselves")
        if not 0.0 <= self.drop < 1.0:
            raise ValueError(f"drop must be in [0, 1), got {self.drop}")
        if self.burst < 1:
            raise ValueError(f"burst must be at least 1 frame, got {self.burst}")
        for name, (rate, length) in (("fingers", self.fingers or (0.0, 1)), ("blackouts", self.blackouts or (0.0, 1))):
            if not 0.0 <= rate <= 1.0 or length < 1:
                raise ValueError(f"{name} needs a rate in [0, 1] and a window of at least 1 frame, got {rate}:{length}")
        for finger, a, b in self.finger_ranges:
            if finger not in FINGER_KEYPOINTS:
                raise ValueError(f"unknown finger {finger!r} (one of {', '.join(FINGERS)})")
            if not 0 <= a < b:
                raise ValueError(f"finger range {a}-{b} is empty")
        for a, b in self.blackout_ranges:
            if not 0 <= a < b:
                raise ValueError(f"blackout range {a}-{b} is empty")

    @property
    def empty(self) -> bool:
        return not (self.drop or self.fingers or self.finger_ranges or self.blackouts or self.blackout_ranges
                    or any(not sub.empty for _, sub in self.views))

    def __str__(self) -> str:
        """The canonical spec text (parses back to an equal spec)."""
        items = []
        if self.drop:
            items.append(f"drop={self.drop!r}")
            if self.burst > 1:
                items.append(f"burst={self.burst}")
        if self.fingers:
            items.append(f"fingers={self.fingers[0]!r}:{self.fingers[1]}")
        items += [f"finger={f}@{a}-{b}" for f, a, b in self.finger_ranges]
        if self.blackouts:
            items.append(f"blackouts={self.blackouts[0]!r}:{self.blackouts[1]}")
        items += [f"blackout={a}-{b}" for a, b in self.blackout_ranges]
        items += [f"cam{c}:{item}" for c, sub in self.views for item in str(sub).split(",") if item != "none"]
        return ",".join(items) or "none"

    def to_dict(self) -> dict[str, object]:
        return {
            "spec": str(self),
            "drop": self.drop,
            "burst": self.burst,
            "fingers": list(self.fingers) if self.fingers else None,
            "finger_ranges": [list(r) for r in self.finger_ranges],
            "blackouts": list(self.blackouts) if self.blackouts else None,
            "blackout_ranges": [list(r) for r in self.blackout_ranges],
            # Only where there are per-camera items: a one-camera spec's record is what it always was.
            **({"views": {str(c): sub.to_dict() for c, sub in self.views}} if self.views else {}),
        }


def parse_occlusion(text: str) -> OcclusionSpec:
    """Parse a spec (module docstring); ``ValueError`` naming the bad item."""
    text = text.strip()
    if text in ("", "none"):
        return OcclusionSpec()
    values: dict[str, object] = {"finger_ranges": [], "blackout_ranges": []}
    per_camera: dict[int, list[str]] = {}
    shared_items = []
    for item in (part.strip() for part in text.split(",")):
        camera = _CAMERA.match(item)
        if camera is None:
            shared_items.append(item)
        elif int(camera.group(1)) > MAX_CAMERA_INDEX:
            raise ValueError(f"occlusion item {item!r}: camera {camera.group(1)} beyond {MAX_CAMERA_INDEX}")
        elif _CAMERA.match(camera.group(2).strip()):
            raise ValueError(f"occlusion item {item!r} names two cameras")
        else:
            per_camera.setdefault(int(camera.group(1)), []).append(camera.group(2).strip())
    if per_camera:
        views = []
        for c in sorted(per_camera):
            try:
                sub = parse_occlusion(",".join(per_camera[c]))
                if not sub.empty:
                    views.append((c, sub))
            except ValueError as error:
                raise ValueError(f"camera {c}: {error}") from None
        if views:
            values["views"] = tuple(views)
    for item in shared_items:
        key, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"occlusion item {item!r} is not KEY=VALUE")
        if key in values and key not in ("finger", "blackout"):  # finger@A-B and blackout=A-B are lists
            raise ValueError(f"occlusion item {key!r} is given twice ({text!r}): give each of drop, burst, fingers "
                             "and blackouts once")
        try:
            if key == "drop":
                values["drop"] = float(value)
            elif key == "burst":
                values["burst"] = int(value)
            elif key in ("fingers", "blackouts"):
                rate, colon, length = value.partition(":")
                if not colon or not length.strip():
                    raise ValueError(f"occlusion item {item!r}: expected {key}=RATE:LENGTH, e.g. {key}=0.3:15 (windows of "
                                     f"LENGTH frames, each hiding {'one whole finger' if key == 'fingers' else 'everything'} "
                                     f"with probability RATE)")
                values[key] = (float(rate), int(length))
            elif key == "finger":
                name, _, frames = value.partition("@")
                a, b = _frame_range(frames)
                values["finger_ranges"].append((name, a, b))  # type: ignore[attr-defined]
            elif key == "blackout":
                values["blackout_ranges"].append(_frame_range(value))  # type: ignore[attr-defined]
            else:
                raise ValueError(f"unknown occlusion item {key!r} (drop, burst, fingers, finger, blackouts, blackout)")
        except ValueError as error:
            if "occlusion" in str(error) or "unknown" in str(error):
                raise
            raise ValueError(f"occlusion item {item!r}: {error}") from None
    if "burst" in values and "drop" not in values:
        raise ValueError("occlusion item 'burst' needs 'drop'")
    values["finger_ranges"] = tuple(values["finger_ranges"])  # type: ignore[arg-type]
    values["blackout_ranges"] = tuple(values["blackout_ranges"])  # type: ignore[arg-type]
    return OcclusionSpec(**values)  # type: ignore[arg-type]


def _frame_range(text: str) -> tuple[int, int]:
    match = _RANGE.match(text.strip())
    if not match:
        raise ValueError(f"expected a frame range A-B, got {text!r}")
    return int(match.group(1)), int(match.group(2))


def occlusion_mask(spec: OcclusionSpec, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(n_frames, 21) bool, True where a keypoint is hidden from the tracker in camera 0 (module docstring)."""
    return occlusion_masks(spec, n_frames, 1, rng)[0]


def occlusion_masks(spec: OcclusionSpec, n_frames: int, n_cameras: int, rng: np.random.Generator) -> np.ndarray:
    """(n_cameras, n_frames, 21) bool: each camera's hidden keypoints, the shared items' mask in every camera
    and each ``camC:`` item's in camera C only (``ValueError`` for an item of a camera beyond ``n_cameras``).

    The shared items draw first, as a spec without cameras does; then one child stream per camera
    with items, in camera order, so camera 0's mask does not depend on ``n_cameras``."""
    beyond = [c for c, _ in spec.views if c >= n_cameras]
    if beyond and n_cameras > 1:
        raise ValueError(f"the occlusion names camera {beyond[0]}, the recording has {n_cameras} camera(s)")
    shared = _shared_mask(spec, n_frames, rng)
    masks = np.repeat(shared[None], n_cameras, axis=0)
    if spec.views:
        for (c, sub), child in zip(spec.views, rng.spawn(len(spec.views))):
            if c < n_cameras:
                masks[c] |= _shared_mask(sub, n_frames, child)
    return masks


def _shared_mask(spec: OcclusionSpec, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """The mask of ``spec``'s items without their ``camC:`` ones."""
    hidden = np.zeros((n_frames, N_KEYPOINTS), dtype=bool)
    # Each kind of occlusion draws from its own child stream, so adding or changing one kind
    # never changes the random pattern of another.
    drop_rng, finger_rng, blackout_rng = rng.spawn(3)
    n_windows = {name: -(-n_frames // length) for name, length in
                 (("fingers", (spec.fingers or (0, 1))[1]), ("blackouts", (spec.blackouts or (0, 1))[1]))}
    u_drop = drop_rng.random((n_frames, N_KEYPOINTS))
    u_fingers = finger_rng.random(n_windows["fingers"])
    which = finger_rng.integers(0, len(FINGERS), n_windows["fingers"])
    u_blackouts = blackout_rng.random(n_windows["blackouts"])
    if spec.drop:
        if spec.burst == 1:
            hidden |= u_drop < spec.drop
        else:
            L = spec.burst
            p = spec.drop / (L * (1.0 - spec.drop) + spec.drop)
            starts = u_drop < p
            remaining = np.zeros(N_KEYPOINTS, dtype=int)
            for t in range(n_frames):
                remaining = np.where((remaining == 0) & starts[t], L, remaining)
                hidden[t] |= remaining > 0
                remaining = np.maximum(remaining - 1, 0)
    if spec.fingers:
        rate, L = spec.fingers
        for w in np.flatnonzero(u_fingers < rate):
            hidden[w * L:(w + 1) * L, list(FINGER_KEYPOINTS[FINGERS[which[w]]])] = True
    for finger, a, b in spec.finger_ranges:
        hidden[a:b, list(FINGER_KEYPOINTS[finger])] = True
    if spec.blackouts:
        rate, L = spec.blackouts
        for w in np.flatnonzero(u_blackouts < rate):
            hidden[w * L:(w + 1) * L] = True
    for a, b in spec.blackout_ranges:
        hidden[a:b] = True
    return hidden
