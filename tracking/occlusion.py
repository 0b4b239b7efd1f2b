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


@dataclass(frozen=True)
class OcclusionSpec:
    """A parsed occlusion spec (see the module docstring)."""

    drop: float = 0.0
    burst: int = 1
    fingers: tuple[float, int] | None = None
    finger_ranges: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)
    blackouts: tuple[float, int] | None = None
    blackout_ranges: tuple[tuple[int, int], ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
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
        return not (self.drop or self.fingers or self.finger_ranges or self.blackouts or self.blackout_ranges)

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
        }


def parse_occlusion(text: str) -> OcclusionSpec:
    """Parse a spec (module docstring); ``ValueError`` naming the bad item."""
    text = text.strip()
    if text in ("", "none"):
        return OcclusionSpec()
    values: dict[str, object] = {"finger_ranges": [], "blackout_ranges": []}
    for item in (part.strip() for part in text.split(",")):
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
    """(n_frames, 21) bool, True where a keypoint is hidden from the tracker."""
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
