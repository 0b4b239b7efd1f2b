"""Synthetic grasp recordings: actions (key postures), subjects, sequences, presets.

Typical use::

    from handreplay.recorder.synth import generate_sequence, make_subject
    recording = generate_sequence(make_subject(seed=0, index=3), ["tripod", "spherical"],
                                  executions_per_action=2)

``recorder synth`` (``recorder/commands/synth.py``) writes such sequences to MCAP.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Names load on first use, so that `recorder.synth.catalogue` (what `recorder --help` shows) can be imported
# without the generator's numpy and scipy.
_PUBLIC = {
    "ACTIONS": "actions", "DEFAULT_ACTIONS": "catalogue", "Action": "actions", "get_action": "actions",
    "style_synergies": "actions", "Subject": "generator", "SynthSettings": "generator",
    "generate_dataset": "generator", "generate_sequence": "generator", "make_subject": "generator",
    "make_subjects": "generator", "PRESETS": "presets", "Preset": "presets",
}


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


if TYPE_CHECKING:
    from handreplay.recorder.synth.actions import (
        ACTIONS,
        Action,
        get_action,
        style_synergies,
    )
    from handreplay.recorder.synth.catalogue import DEFAULT_ACTIONS
    from handreplay.recorder.synth.generator import (
        Subject,
        SynthSettings,
        generate_dataset,
        generate_sequence,
        make_subject,
        make_subjects,
    )
    from handreplay.recorder.synth.presets import PRESETS, Preset

__all__ = [
    "ACTIONS",
    "DEFAULT_ACTIONS",
    "PRESETS",
    "Action",
    "Preset",
    "Subject",
    "SynthSettings",
    "generate_dataset",
    "generate_sequence",
    "get_action",
    "make_subject",
    "make_subjects",
    "style_synergies",
]
