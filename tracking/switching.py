"""The online switching criterion: free motion or which learnt action, with hysteresis.

Both trackers feed it, every frame, each model's log-likelihood of that frame's
observation (``log_evidence``: free motion, and each action). It keeps a posterior over
the models by the forward recursion of a hidden Markov model (a sticky chain: free motion
enters action k with probability ``p_enter / K`` a frame, an action aborts back to free with
``p_abort``, and one action never jumps straight into another):

    prior_t(m)     = sum_m' T(m' -> m) post_{t-1}(m')
    post_t(m)     ~= prior_t(m) exp(beta * log_evidence_t(m))

``beta`` (``temperature``) tempers the evidence: keypoint likelihoods treat 21 keypoints
as independent, which overstates how sure one frame is, and without tempering the
decision would flicker with the noise. The decision changes only when another model has
been the most probable one, with a posterior of at least ``enter_threshold``, for
``min_frames`` frames in a row (hysteresis), or when the current action completes (its
phase reaches ``completion_phase``): the hand is then free again, and the finished action's
posterior mass moves to free. When the leader is another action, the decision goes to free
first (reason ``abort``): an action ends before the next begins, in the decisions as in the
chain. A posterior never drops below ``floor``, so the chain can always
recover from a wrong turn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from handreplay.tracking.tracker import MODEL_FREE, Decision


@dataclass(frozen=True)
class SwitchingSettings:
    """Settings of ``SwitchingCriterion`` (see the module docstring)."""

    p_enter: float = 0.05
    p_abort: float = 0.02
    temperature: float = 0.3
    enter_threshold: float = 0.8
    min_frames: int = 3
    completion_phase: float = 0.97
    floor: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("p_enter", "p_abort", "enter_threshold", "completion_phase"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        if self.min_frames < 1:
            raise ValueError(f"min_frames must be at least 1, got {self.min_frames}")
        if not 0.0 < self.floor < 0.5:
            raise ValueError(f"floor must be in (0, 0.5), got {self.floor}")

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


class SwitchingCriterion:
    """Forward recursion over (free, actions...) and a decision with hysteresis."""

    def __init__(self, model_names: Sequence[str], settings: SwitchingSettings | None = None) -> None:
        names = tuple(model_names)
        if not names or names[0] != MODEL_FREE or len(set(names)) != len(names):
            raise ValueError(f"model names must start with {MODEL_FREE!r} and be distinct, got {names}")
        self.model_names = names
        self.settings = settings or SwitchingSettings()
        self._T = self._transitions()
        self.reset()

    def reset(self, model: str = MODEL_FREE) -> None:
        """Start over, certain of ``model``."""
        self._post = np.full(len(self.model_names), self.settings.floor)
        self._post[self.model_names.index(model)] = 1.0
        self._post /= self._post.sum()
        self.model = model
        self._leader: str | None = None
        self._lead_frames = 0

    @property
    def posterior(self) -> dict[str, float]:
        return {name: float(p) for name, p in zip(self.model_names, self._post)}

    def _transitions(self) -> np.ndarray:
        """T[m', m] = p(model m at t | model m' at t-1)."""
        s = self.settings
        n = len(self.model_names)
        T = np.zeros((n, n))
        k = n - 1
        T[0, 0] = 1.0 - (s.p_enter if k else 0.0)
        if k:
            T[0, 1:] = s.p_enter / k
            for i in range(1, n):
                T[i, i] = 1.0 - s.p_abort
                T[i, 0] = s.p_abort
        return T

    def update(self, log_evidence: Mapping[str, float] | Sequence[float], *, phase: float | None = None) -> Decision:
        """One frame: the models' log-likelihoods and the current action's phase (None when free)."""
        s = self.settings
        ev = self._evidence_array(log_evidence)
        previous = self.model
        prior = self._post @ self._T
        # Subtracting the best finite evidence keeps exp() in range; -inf (a model without
        # particles) simply gets no support from this frame.
        finite = np.isfinite(ev)
        shift = ev[finite].max() if finite.any() else 0.0
        like = np.zeros_like(ev)
        like[finite] = np.exp(s.temperature * (ev[finite] - shift))
        post = prior * like
        if post.sum() <= 0:
            post = prior
        post = post / post.sum()
        reason = "hold"
        current = self.model_names.index(self.model)
        if current and phase is not None and phase >= s.completion_phase:
            # The action ran to completion: the hand is free again.
            post[0] += post[current]
            post[current] = 0.0
            self.model = MODEL_FREE
            self._leader, self._lead_frames = None, 0
            reason = "completed"
        self._post = self._floored(post)
        if reason == "hold":
            reason = self._hysteresis()
        return Decision(
            model=self.model,
            previous=previous,
            reason=reason,
            log_evidence={name: float(e) for name, e in zip(self.model_names, ev)},
            posterior=self.posterior,
        )

    def _hysteresis(self) -> str:
        s = self.settings
        best = int(np.argmax(self._post))
        leader = self.model_names[best]
        if leader == self.model or self._post[best] < s.enter_threshold:
            self._leader, self._lead_frames = None, 0
            return "hold"
        if leader != self._leader:
            self._leader, self._lead_frames = leader, 0
        self._lead_frames += 1
        if self._lead_frames < s.min_frames:
            return "pending"
        self._leader, self._lead_frames = None, 0
        if self.model != MODEL_FREE and leader != MODEL_FREE:
            self.model = MODEL_FREE
            return "abort"
        self.model = leader
        return "evidence"

    def _floored(self, post: np.ndarray) -> np.ndarray:
        post = np.maximum(post, self.settings.floor)
        return post / post.sum()

    def _evidence_array(self, log_evidence: Mapping[str, float] | Sequence[float]) -> np.ndarray:
        if isinstance(log_evidence, Mapping):
            missing = set(self.model_names) - set(log_evidence)
            if missing:
                raise ValueError(f"no evidence for {sorted(missing)}")
            ev = np.array([float(log_evidence[n]) for n in self.model_names])
        else:
            ev = np.asarray(log_evidence, dtype=float)
            if ev.shape != (len(self.model_names),):
                raise ValueError(f"expected {len(self.model_names)} evidences, got shape {ev.shape}")
        if np.any(np.isnan(ev)) or np.any(ev == np.inf):
            raise ValueError("evidence must not be NaN or +inf")
        return ev
