"""The defaults and limits the ``replay`` commands' help shows, defined here for the library that uses them
(``replay.pipeline``, ``replay.training``, ``replay.diff``): this module imports nothing, so that
``replay --help`` and an argument error answer without loading numpy (issue 26)."""

from __future__ import annotations

KEPT_PARTICLES = 64
"""Particles of each frame's cloud a run keeps by default: the heaviest, ~9 kB a frame (schemas/RUNS.md)."""
KEPT_PER_MODEL = 8
"""Of them, at least this many of each model that has particles, so every hypothesis stays visible."""
DEFAULT_COMPONENTS = 4
"""Latent dimensions per action when neither ``n_components`` nor ``variance`` is given."""
MAX_FRAMES = 200
"""Most aligned frames per execution (``--frames``): the EM's cost grows with its square."""
DEFAULT_TOLERANCE_MM = 10.0
"""Estimates further apart than this (mean joint distance) count as diverged: about a finger's width."""
FAIL_ON = ("difference", "error")
"""What ``--fail-above`` compares: the mean estimate difference, or B's mean error minus A's."""
