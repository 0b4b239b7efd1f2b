"""Synthetic grasp recordings: actions (key postures), subjects, sequences, presets.

Typical use::

    from handreplay.recorder.synth import generate_sequence, make_subject
    recording = generate_sequence(make_subject(seed=0, index=3), ["tripod", "spherical"],
                                  executions_per_action=2)

``recorder synth`` (``recorder/commands/synth.py``) writes such sequences to MCAP.
"""

from handreplay.recorder.synth.actions import (
    ACTIONS,
    DEFAULT_ACTIONS,
    Action,
    get_action,
    style_synergies,
)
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
