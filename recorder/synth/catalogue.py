"""The synthetic actions' names and descriptions and the presets' names and descriptions: what ``recorder
synth --help`` shows, in a module that imports nothing heavy, so that the command lines' help answers at once
(issue 26). The actions themselves (key postures): ``actions.py``; the presets' settings: ``presets.py``."""

from __future__ import annotations

ACTION_DESCRIPTIONS: dict[str, str] = {
    "power_cylinder": "Power grasp of a cylinder (bottle, ~6 cm): all fingers wrap around, the thumb closes over them.",
    "precision_pinch": "Two-finger pinch, thumb tip to index tip (a coin or a key); the other fingers tuck in.",
    "tripod": "Tripod (three-jaw chuck): thumb against index and middle tips (a pen cap, a nut).",
    "lateral_key": "Lateral (key) grasp: the thumb pad presses onto the side of the curled index (a key, a card).",
    "spherical": "Spherical grasp of a ball (~8 cm): fingers spread and curl evenly, the thumb opposes.",
    "hook": "Hook grasp (a bag handle): fingers bend at the middle and distal joints, thumb stays out.",
}
"""Action name -> the grasp and a typical object; ``actions.ACTIONS`` has one action for each, in this order."""

DEFAULT_ACTIONS = ("power_cylinder", "precision_pinch", "tripod", "lateral_key", "spherical")
"""The five grasps of the bundled samples."""

DEFAULT_SEED = 0

PRESET_DESCRIPTIONS: dict[str, str] = {
    "demo": "one held-out subject (index 100), 5 grasps x 2 executions mixed with 1-2 s of free motion (~27 s)",
    "train": "6 subjects (indices 0-5), 5 grasps x 2 executions each, short free gaps, no image annotations",
}
"""Preset name -> one line for ``--help``; ``presets.PRESETS`` has one preset for each."""

PRESET_NAMES = (*PRESET_DESCRIPTIONS, "samples")
"""What ``--preset`` takes: the presets and ``samples`` (all the bundled samples)."""


def describe_actions() -> str:
    """One line per action: name and description (for ``--help``)."""
    width = max(len(name) for name in ACTION_DESCRIPTIONS)
    return "\n".join(f"{name:<{width}}  {description}" for name, description in ACTION_DESCRIPTIONS.items())
