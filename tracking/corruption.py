"""A detector error model: the mistakes of a real 2D keypoint detector, applied to clean keypoints.

Every accuracy figure measured on ground-truth keypoints plus small Gaussian noise flatters a
tracker: a user's keypoints come from a detector (MediaPipe, OpenPose, ViTPose), whose errors
are few but gross, correlated and confidently reported. A spec names those errors; applying it
to a recording's keypoints gives what such a detector might have said. A spec is a
comma-separated list of terms, each at most once (order does not matter; ``none`` is the empty
spec); ranges are ``A-B`` with ``A <= B``:

- ``flip=R``: in a fraction R of frames, the 21 keypoints are mirrored about the hand's centre
  line (the line through the wrist and the middle finger's MCP): thumb and little finger trade
  sides. *Left/right confusion*: the detector took the hand for the other hand.
- ``swap=R[:PARTS[:PAIR]]``: in a fraction R of frames, two fingers' keypoints exchange labels
  (positions and confidences). PARTS: ``tips`` (the fingertips alone, the default) or
  ``fingers`` (all four keypoints of each finger); PAIR: ``neighbours`` (one of the four
  neighbouring pairs, drawn per frame, the default) or two fingers, e.g. ``index-middle``.
  *Finger swaps*: adjacent, similar-looking fingers the detector tells apart wrongly.
- ``jitter=S[:TAU]``: every frame, the whole hand is shifted by one 2D offset of RMS length S px,
  white or (TAU > 0 frames) an AR(1) process of correlation time TAU frames.
  *Whole-hand jitter*: the detection box a top-down detector crops moves from frame to frame.
- ``confidence=shuffle`` or ``confidence=redraw:A-B``: the confidences of each frame's visible
  keypoints are permuted among them, or redrawn uniformly in A..B. *Uncalibrated confidence*:
  a score that does not track the keypoint's error.
- ``outliers=R:A-B[:C-D]``: each visible keypoint, in each frame, with probability R is moved
  A..B px (uniform length, uniform direction) and given a confidence in C..D (default 0.9-1).
  *Confident outliers*: the detector locks onto another hand, the object or a background edge
  and says it is sure.
- ``misses=R[:L]``: a fraction R of frames lose every keypoint (confidence 0), in runs of L frames
  (default 1; runs start with probability ``p = R / (L (1 - R) + R)`` a frame, so the missed
  fraction stays about R). *Missed detections*: the hand detector found no hand.

The terms apply in the order listed, which is the canonical text's order (so an
outlier's confidence is its own range, whatever ``confidence`` says, and a missed frame is
missed whatever else happened to it). They act on visible keypoints only (confidence > 0): a
keypoint the input already lacks stays missing, except that a swap hands its absence to the
other label of the pair. Each term draws from its own child stream of the generator, the same
number of values whatever the spec's values, so a spec and a seed always give the same
corruption and adding or changing one term never changes another's draws. Frames are indices
into the arrays handed in: corrupt a whole recording, then replay any range of it.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from handreplay.tracking.hand_model import FINGER_KEYPOINTS, FINGER_NAMES, N_KEYPOINTS

WRIST, MIDDLE_MCP = 0, int(FINGER_KEYPOINTS[2, 0])
"""The keypoints whose line is the hand's centre line (``flip``)."""
NEIGHBOURS: tuple[tuple[str, str], ...] = tuple(zip(FINGER_NAMES[:-1], FINGER_NAMES[1:]))
"""The neighbouring finger pairs ``swap`` draws from."""
SWAP_PARTS = ("tips", "fingers")
CONFIDENCE_MODES = ("shuffle", "redraw")
TERMS: dict[str, tuple[str, str]] = {
    "flip": ("R", "left/right confusion (the hand taken for the other hand)"),
    "swap": ("R[:tips|fingers[:neighbours|F1-F2]]", "finger swaps (neighbouring, similar-looking fingers)"),
    "jitter": ("S[:TAU]", "whole-hand jitter (a top-down detector's moving detection box)"),
    "confidence": ("shuffle|redraw:A-B", "confidence that does not track the error"),
    "outliers": ("R:A-B[:C-D]", "confident outliers (another hand, the object, background edges)"),
    "misses": ("R[:L]", "missed detections (no hand found), alone or in runs"),
}
"""Each term's syntax and the detector failure it stands for (docs/DETECTORS.md has the full table)."""
_NUMBER = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^({_NUMBER})-({_NUMBER})$")


def _text(x: float) -> str:
    """A number as the shortest text that parses back to it (``30`` rather than ``30.0``)."""
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(float(x))


def _span(span: tuple[float, float]) -> str:
    return f"{_text(span[0])}-{_text(span[1])}"


MAX_SHIFT_PX = 1e4
"""Largest outlier displacement and jitter RMS (pixels): ten times the widest image of the field's cameras. Beyond,
float32 keypoints overflow to infinity (1e308 px) or leave every range a recording may hold (1e6 px)."""


def _check_rate(name: str, rate: float) -> None:
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"{name} must be a fraction in [0, 1], got {_text(rate) if np.isfinite(rate) else rate}")


def _check_span(name: str, span: tuple[float, float], low: float, high: float, *, open_low: bool = False) -> None:
    a, b = span
    if not (low < a if open_low else low <= a) or not a <= b <= high or not np.isfinite(b):
        bounds = f"{_text(low)} {'<' if open_low else '<='} A <= B " + (f"<= {_text(high)}" if high < np.inf else "< inf")
        raise ValueError(f"{name} must be a range A-B with {bounds}, got {_span(span)}")


@dataclass(frozen=True)
class Outliers:
    """Confident outliers: a fraction of visible keypoints moved far and reported as sure."""

    rate: float
    displacement_px: tuple[float, float]
    confidence: tuple[float, float] = (0.9, 1.0)

    def __post_init__(self) -> None:
        _check_rate("outliers' rate", self.rate)
        _check_span("outliers' displacement (px)", self.displacement_px, 0.0, MAX_SHIFT_PX)
        _check_span("outliers' confidence", self.confidence, 0.0, 1.0, open_low=True)

    @property
    def active(self) -> bool:
        return self.rate > 0 and self.displacement_px[1] > 0

    def __str__(self) -> str:
        return f"{_text(self.rate)}:{_span(self.displacement_px)}:{_span(self.confidence)}"


@dataclass(frozen=True)
class Swap:
    """Finger swaps: in a fraction of frames, two fingers' (tips' or whole fingers') labels exchanged."""

    rate: float
    parts: str = "tips"
    pair: tuple[str, str] | None = None
    """The two fingers; None: one neighbouring pair (``NEIGHBOURS``) drawn per swapped frame."""

    def __post_init__(self) -> None:
        _check_rate("swap's rate", self.rate)
        if self.parts not in SWAP_PARTS:
            raise ValueError(f"swap's parts must be one of {', '.join(SWAP_PARTS)}, got {self.parts!r}")
        if self.pair is not None:
            unknown = [f for f in self.pair if f not in FINGER_NAMES]
            if unknown or len(self.pair) != 2 or self.pair[0] == self.pair[1]:
                raise ValueError(f"swap's pair must be two different fingers of {', '.join(FINGER_NAMES)} "
                                 f"(or neighbours), got {'-'.join(self.pair)!r}")

    @property
    def active(self) -> bool:
        return self.rate > 0

    def keypoint_pairs(self, fingers: tuple[str, str]) -> list[tuple[int, int]]:
        """The (label, label) pairs of keypoints a swap of ``fingers`` exchanges."""
        a, b = (FINGER_KEYPOINTS[FINGER_NAMES.index(f)] for f in fingers)
        if self.parts == "tips":
            return [(int(a[-1]), int(b[-1]))]
        return [(int(i), int(j)) for i, j in zip(a, b)]

    def __str__(self) -> str:
        return f"{_text(self.rate)}:{self.parts}" + (f":{'-'.join(self.pair)}" if self.pair else "")


@dataclass(frozen=True)
class Flip:
    """Left/right confusion: in a fraction of frames, the keypoints mirrored about the hand's centre line."""

    rate: float

    def __post_init__(self) -> None:
        _check_rate("flip's rate", self.rate)

    @property
    def active(self) -> bool:
        return self.rate > 0

    def __str__(self) -> str:
        return _text(self.rate)


@dataclass(frozen=True)
class Jitter:
    """Whole-hand jitter: one 2D offset a frame for every keypoint, white or temporally correlated."""

    rms_px: float
    """RMS length of the 2D offset (each axis: ``rms_px / sqrt(2)``)."""
    tau_frames: float = 0.0
    """Correlation time of the AR(1) offset, frames (coefficient ``exp(-1 / tau)``); 0: independent frames."""

    def __post_init__(self) -> None:
        for name, value in (("jitter's RMS (px)", self.rms_px), ("jitter's correlation time (frames)", self.tau_frames)):
            if not 0.0 <= value < np.inf:
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.rms_px > MAX_SHIFT_PX:
            raise ValueError(f"jitter's RMS (px) must be at most {_text(MAX_SHIFT_PX)} px, got {_text(self.rms_px)}")

    @property
    def active(self) -> bool:
        return self.rms_px > 0

    def __str__(self) -> str:
        return _text(self.rms_px) + (f":{_text(self.tau_frames)}" if self.tau_frames else "")


@dataclass(frozen=True)
class Misses:
    """Missed detections: a fraction of frames with no keypoint at all, alone or in runs."""

    rate: float
    burst: int = 1
    """Frames each miss lasts."""

    def __post_init__(self) -> None:
        _check_rate("misses' rate", self.rate)
        if self.burst < 1:
            raise ValueError(f"misses' run length must be at least 1 frame, got {self.burst}")

    @property
    def active(self) -> bool:
        return self.rate > 0

    def __str__(self) -> str:
        return _text(self.rate) + (f":{self.burst}" if self.burst > 1 else "")


@dataclass(frozen=True)
class ConfidenceNoise:
    """Uncalibrated confidence: each frame's confidences shuffled among its keypoints, or redrawn."""

    mode: str
    span: tuple[float, float] = (0.0, 1.0)
    """The range ``redraw`` draws from (unused by ``shuffle``)."""

    def __post_init__(self) -> None:
        if self.mode not in CONFIDENCE_MODES:
            raise ValueError(f"confidence must be shuffle or redraw:A-B, got {self.mode!r}")
        if self.mode == "redraw":
            _check_span("confidence's redraw range", self.span, 0.0, 1.0, open_low=True)

    @property
    def active(self) -> bool:
        return True

    def __str__(self) -> str:
        return self.mode + (f":{_span(self.span)}" if self.mode == "redraw" else "")


Term = Outliers | Swap | Flip | Jitter | Misses | ConfidenceNoise


@dataclass(frozen=True)
class CorruptionSpec:
    """A parsed detector error model (see the module docstring); a term without effect (rate 0) is dropped."""

    # In the order the terms apply (and the canonical text lists them).
    flip: Flip | None = None
    swap: Swap | None = None
    jitter: Jitter | None = None
    confidence: ConfidenceNoise | None = None
    outliers: Outliers | None = None
    misses: Misses | None = None

    def __post_init__(self) -> None:
        # Dropping terms that do nothing gives one canonical form for specs that corrupt alike.
        for f in fields(self):
            term = getattr(self, f.name)
            if term is not None and not term.active:
                object.__setattr__(self, f.name, None)

    @property
    def empty(self) -> bool:
        return all(getattr(self, f.name) is None for f in fields(self))

    def terms(self) -> dict[str, Term]:
        """The terms present, by name, in the canonical order."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def __str__(self) -> str:
        """The canonical spec text (parses back to an equal spec)."""
        return ",".join(f"{name}={term}" for name, term in self.terms().items()) or "none"

    def to_dict(self) -> dict[str, object]:
        """The spec as JSON values, for a run's lineage: its text and every term's settings (None: absent)."""
        out: dict[str, object] = {"spec": str(self)}
        for f in fields(self):
            term = getattr(self, f.name)
            out[f.name] = None if term is None else {k: list(v) if isinstance(v, tuple) else v
                                                     for k, v in asdict(term).items()}
        return out


def parse_corruption(text: str) -> CorruptionSpec:
    """Parse a spec (module docstring); ``ValueError`` of one line naming the bad item."""
    text = text.strip()
    if text in ("", "none"):
        return CorruptionSpec()
    terms: dict[str, Term] = {}
    for item in (part.strip() for part in text.split(",")):
        key, sep, value = item.partition("=")
        key = key.strip()
        if key not in TERMS:
            raise ValueError(f"unknown corruption term {key!r} (one of {', '.join(TERMS)}), in {item!r}")
        if not sep or not value.strip():
            raise ValueError(f"corruption term {item!r}: expected {key}={TERMS[key][0]}")
        if key in terms:
            raise ValueError(f"corruption term {key!r} given twice")
        try:
            terms[key] = _PARSERS[key](value.strip().split(":"))
        except ValueError as error:
            raise ValueError(f"corruption term {item!r}: {error} (syntax {key}={TERMS[key][0]})") from None
    return CorruptionSpec(**terms)  # type: ignore[arg-type]


def _number(text: str) -> float:
    if not re.fullmatch(_NUMBER, text.strip()):
        raise ValueError(f"expected a number >= 0, got {text!r}")
    return float(text)


def _range(text: str) -> tuple[float, float]:
    match = _RANGE.match(text.strip())
    if not match:
        raise ValueError(f"expected a range A-B, got {text!r}")
    return float(match.group(1)), float(match.group(2))


def _arity(parts: list[str], low: int, high: int) -> list[str]:
    if not low <= len(parts) <= high:
        raise ValueError(f"expected {low}{f' to {high}' if high > low else ''} ':'-separated values, got {len(parts)}")
    return parts


def _parse_outliers(parts: list[str]) -> Outliers:
    parts = _arity(parts, 2, 3)
    extra = {"confidence": _range(parts[2])} if len(parts) == 3 else {}
    return Outliers(_number(parts[0]), _range(parts[1]), **extra)


def _parse_swap(parts: list[str]) -> Swap:
    parts = _arity(parts, 1, 3)
    pair = None
    if len(parts) == 3 and parts[2] != "neighbours":
        a, _, b = parts[2].partition("-")
        pair = (a, b)
    return Swap(_number(parts[0]), parts[1] if len(parts) > 1 else "tips", pair)


def _parse_jitter(parts: list[str]) -> Jitter:
    parts = _arity(parts, 1, 2)
    return Jitter(_number(parts[0]), _number(parts[1]) if len(parts) == 2 else 0.0)


def _parse_misses(parts: list[str]) -> Misses:
    parts = _arity(parts, 1, 2)
    if len(parts) == 2 and not parts[1].isdigit():
        raise ValueError(f"expected a run length in whole frames, got {parts[1]!r}")
    return Misses(_number(parts[0]), int(parts[1]) if len(parts) == 2 else 1)


def _parse_confidence(parts: list[str]) -> ConfidenceNoise:
    if parts == ["shuffle"]:
        return ConfidenceNoise("shuffle")
    if len(parts) == 2 and parts[0] == "redraw":
        return ConfidenceNoise("redraw", _range(parts[1]))
    raise ValueError("expected shuffle or redraw:A-B")


_PARSERS: dict[str, Callable[[list[str]], Term]] = {
    "outliers": _parse_outliers,
    "swap": _parse_swap,
    "flip": lambda parts: Flip(_number(_arity(parts, 1, 1)[0])),
    "jitter": _parse_jitter,
    "misses": _parse_misses,
    "confidence": _parse_confidence,
}


@dataclass(frozen=True)
class CorruptionRecord:
    """What the corruption did, frame by frame: the truth an evaluation of robustness needs."""

    outlier: np.ndarray
    """(T, 21) bool: keypoints moved by ``outliers``."""
    swapped: np.ndarray
    """(T, 21) bool: labels that hold another keypoint's detection after ``swap``."""
    flipped: np.ndarray
    """(T,) bool: frames mirrored by ``flip``."""
    jitter_px: np.ndarray
    """(T, 2) float: the whole-hand offset of each frame (0 without ``jitter``)."""
    reweighted: np.ndarray
    """(T, 21) bool: keypoints whose confidence ``confidence`` shuffled or redrew."""
    missed: np.ndarray
    """(T,) bool: frames whose keypoints ``misses`` removed."""

    @property
    def gross(self) -> np.ndarray:
        """(T, 21) bool: keypoints with a gross error (outlier, swapped, or in a flipped frame) that are still
        reported (not in a missed frame): what a robust likelihood should reject."""
        return (self.outlier | self.swapped | self.flipped[:, None]) & ~self.missed[:, None]


@dataclass(frozen=True)
class Corrupted:
    """A corruption's result: the keypoints and confidences a detector might have reported, and the record."""

    keypoints: np.ndarray
    """(T, 21, 2) float pixels."""
    confidence: np.ndarray
    """(T, 21) float in [0, 1]; 0: not detected."""
    record: CorruptionRecord = field(repr=False)


def corrupt(spec: CorruptionSpec, keypoints: np.ndarray, confidence: np.ndarray,
            rng: np.random.Generator) -> Corrupted:
    """Apply ``spec`` to clean detections (the module docstring says how each term works).

    Parameters
    ----------
    spec : CorruptionSpec
        The error model (``parse_corruption``).
    keypoints : (T, 21, 2) array
        Pixel positions; not modified.
    confidence : (T, 21) array
        Confidences in [0, 1], 0 where a keypoint is missing; not modified.
    rng : numpy.random.Generator
        The draws' source: one spec, one seed, one result.

    Returns
    -------
    Corrupted
        The corrupted copies (float64) and the record of what was done.
    """
    z = np.array(keypoints, dtype=float)
    c = np.array(confidence, dtype=float)
    if z.ndim != 3 or z.shape[1:] != (N_KEYPOINTS, 2) or c.shape != z.shape[:2]:
        raise ValueError(f"corrupt needs keypoints (T, 21, 2) and confidences (T, 21), got {z.shape} and {c.shape}")
    T = len(z)
    # One child stream a term, drawn in full whatever the spec says: terms never shift each other's draws.
    flip_rng, swap_rng, jitter_rng, confidence_rng, outlier_rng, miss_rng = rng.spawn(6)
    flipped = _flip(spec.flip, z, c, flip_rng.random(T))
    swapped = _swap(spec.swap, z, c, swap_rng.random(T), swap_rng.integers(0, len(NEIGHBOURS), T))
    jitter = _jitter(spec.jitter, jitter_rng.standard_normal((T, 2)))
    z += jitter[:, None, :]
    reweighted = _reconfide(spec.confidence, c, confidence_rng.random((T, N_KEYPOINTS)),
                            confidence_rng.random((T, N_KEYPOINTS)))
    outlier = _outliers(spec.outliers, z, c, outlier_rng.random((4, T, N_KEYPOINTS)))
    missed = _misses(spec.misses, miss_rng.random(T))
    c[missed] = 0.0
    return Corrupted(z, c, CorruptionRecord(outlier, swapped, flipped, jitter, reweighted, missed))


def _flip(term: Flip | None, z: np.ndarray, c: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Mirror the chosen frames in place about the wrist -> middle MCP line; the frames flipped."""
    axis = z[:, MIDDLE_MCP] - z[:, WRIST]
    length = np.linalg.norm(axis, axis=1)
    # The centre line needs both of its keypoints, apart: a frame without it cannot be mirrored.
    can = (c[:, WRIST] > 0) & (c[:, MIDDLE_MCP] > 0) & (length > 1e-9)
    flipped = (u < term.rate) & can if term else np.zeros(len(z), dtype=bool)
    d = axis[flipped] / length[flipped, None]
    rel = z[flipped] - z[flipped, WRIST][:, None, :]
    along = np.einsum("tkd,td->tk", rel, d)
    z[flipped] = z[flipped, WRIST][:, None, :] + 2.0 * along[..., None] * d[:, None, :] - rel
    return flipped


def _swap(term: Swap | None, z: np.ndarray, c: np.ndarray, u: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Exchange the chosen pair's labels in place (positions and confidences) in the chosen frames."""
    swapped = np.zeros(c.shape, dtype=bool)
    if term is None:
        return swapped
    for t in np.flatnonzero(u < term.rate):
        for i, j in term.keypoint_pairs(term.pair or NEIGHBOURS[which[t]]):
            z[t, [i, j]] = z[t, [j, i]]
            c[t, [i, j]] = c[t, [j, i]]
            swapped[t, [i, j]] = True
    return swapped


def _jitter(term: Jitter | None, normal: np.ndarray) -> np.ndarray:
    """(T, 2) offsets of RMS length ``term.rms_px``: white, or AR(1) started from its stationary law."""
    if term is None:
        return np.zeros_like(normal)
    offsets = normal * (term.rms_px / np.sqrt(2.0))
    if term.tau_frames > 0:
        a = np.exp(-1.0 / term.tau_frames)
        innovation = np.sqrt(1.0 - a * a)  # keeps the variance stationary
        for t in range(1, len(offsets)):
            offsets[t] = a * offsets[t - 1] + innovation * offsets[t]
    return offsets


def _reconfide(term: ConfidenceNoise | None, c: np.ndarray, u: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Shuffle or redraw the visible keypoints' confidences in place; the keypoints reweighted."""
    visible = c > 0
    if term is None:
        return np.zeros_like(visible)
    if term.mode == "redraw":
        a, b = term.span
        c[visible] = (a + (b - a) * u)[visible]
    else:
        for t in range(len(c)):
            idx = np.flatnonzero(visible[t])
            c[t, idx] = c[t, idx[np.argsort(keys[t, idx])]]
    return visible


def _outliers(term: Outliers | None, z: np.ndarray, c: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Move the chosen visible keypoints in place and give them confident scores; the keypoints moved."""
    pick, length_u, angle_u, confidence_u = u
    if term is None:
        return np.zeros(c.shape, dtype=bool)
    moved = (pick < term.rate) & (c > 0)
    (a, b), (ca, cb) = term.displacement_px, term.confidence
    length = a + (b - a) * length_u[moved]
    angle = 2.0 * np.pi * angle_u[moved]
    z[moved] += length[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    c[moved] = ca + (cb - ca) * confidence_u[moved]
    return moved


def _misses(term: Misses | None, u: np.ndarray) -> np.ndarray:
    """(T,) bool frames missed: independent frames, or runs of ``term.burst`` frames (a renewal process)."""
    missed = np.zeros(len(u), dtype=bool)
    if term is None:
        return missed
    L = term.burst
    start_p = term.rate / (L * (1.0 - term.rate) + term.rate)
    t = 0
    while t < len(u):
        if u[t] < start_p:
            missed[t:t + L] = True
            t += L
        else:
            t += 1
    return missed
