"""Named generator configurations: the demo sequence, the training set, the bundled samples."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from handreplay.recorder.synth.catalogue import DEFAULT_ACTIONS, PRESET_DESCRIPTIONS
from handreplay.recorder.synth.generator import SynthSettings


@dataclass(frozen=True)
class Preset:
    """Defaults for ``recorder synth``; explicit command-line options override them.

    Attributes:
        name: preset name.
        description: one line for ``--help``.
        actions: actions each subject executes.
        subjects: number of subjects (one sequence each).
        first_subject: index of the first subject (the demo's subject is held out of the
            training subjects ``0 .. 5``).
        executions_per_action: executions of each action per sequence.
        settings: generator settings.
        annotations: whether files carry the optional ``foxglove.ImageAnnotations`` topic.
        cameras: cameras of the rig (``recorder.synth.rig``); 1 is the generator's own camera alone.
    """

    name: str
    description: str
    actions: tuple[str, ...] = DEFAULT_ACTIONS
    subjects: int = 1
    first_subject: int = 0
    executions_per_action: int = 1
    settings: SynthSettings = field(default_factory=SynthSettings)
    annotations: bool = True
    cameras: int = 1


PRESETS: dict[str, Preset] = {
    "demo": Preset(
        "demo",
        PRESET_DESCRIPTIONS["demo"],
        subjects=1,
        first_subject=100,
        executions_per_action=2,
        settings=replace(SynthSettings(), free_frames=(30, 60)),
        annotations=True,
    ),
    "train": Preset(
        "train",
        PRESET_DESCRIPTIONS["train"],
        subjects=6,
        executions_per_action=2,
        settings=replace(SynthSettings(), free_frames=(10, 20)),
        annotations=False,
    ),
}

SAMPLES: tuple[tuple[str, str], ...] = (("demo.mcap", "demo"), ("train", "train"))
"""The bundled samples: (path under the output directory, preset). ``--preset samples``
writes all of them; a path ending in ``.mcap`` is one file, otherwise a directory."""
