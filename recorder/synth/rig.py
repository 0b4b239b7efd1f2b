"""A seeded rig of cameras around the synthetic hand (``recorder synth --cameras N``).

Camera 0 is the generator's own camera, at the rig frame's origin: its keypoints, and everything
else of the recording, are exactly those of a one-camera run of the generator. Cameras 1 .. N-1
have camera 0's intrinsics and look at the centre of the hand's workspace (the median of the
ground-truth joints over the sequence) from camera 0's distance: camera ``c`` at azimuth
``360 c / N`` degrees about the vertical (camera 0's y axis) through that centre, plus a seeded
jitter of up to 15 degrees, and a seeded elevation within 20 degrees, image "down" along camera 0's
y. Each observes the ground-truth joints with the generator's noise model (``observe_pixels``),
drawn from its own seeded stream, and is triggered with camera 0 (same frame times).

Randomness: ``SeedSequence(seed, spawn_key=(subject, 3, sequence))`` draws the rig,
``(subject, 4, sequence, c)`` camera ``c``'s noise (the generator's keys are ``(subject, 0..2, ...)``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from handreplay.formats.recording import MAX_CAMERAS, Recording, View
from handreplay.recorder.synth.generator import SynthSettings, observe_pixels
from handreplay.tracking.rig import Rig, ring_rig

AZIMUTH_JITTER_DEG = 15.0
ELEVATION_DEG = 20.0


def synthetic_rig(recording: Recording, n_cameras: int, rng: np.random.Generator) -> Rig:
    """Camera 0 of ``recording`` and ``n_cameras - 1`` cameras around its hand (module docstring)."""
    if not 1 <= n_cameras <= MAX_CAMERAS:
        raise ValueError(f"cameras must be 1 .. {MAX_CAMERAS}, got {n_cameras}")
    if recording.joints is None:
        raise ValueError("a synthetic rig needs the recording's ground-truth joints")
    centre = np.median(recording.joints.reshape(-1, 3), axis=0)
    c = np.arange(1, n_cameras)
    jitter = rng.uniform(-1.0, 1.0, (len(c), 2))  # per camera: azimuth, elevation
    return ring_rig(recording.camera, centre, 360.0 * c / n_cameras + AZIMUTH_JITTER_DEG * jitter[:, 0],
                    ELEVATION_DEG * jitter[:, 1])


def with_cameras(recording: Recording, n_cameras: int, *, seed: int, subject: int, sequence: int = 0,
                 settings: SynthSettings | None = None) -> Recording:
    """``recording`` seen by a seeded rig of ``n_cameras`` (itself when 1); ``info.generator`` notes the rig."""
    if n_cameras == 1:
        return recording
    settings = settings or SynthSettings()
    rig = synthetic_rig(recording, n_cameras,
                        np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(subject, 3, sequence))))
    assert recording.joints is not None
    views = []
    for c, camera in enumerate(rig.cameras[1:], start=1):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(subject, 4, sequence, c)))
        keypoints = observe_pixels(rng, camera.project(recording.joints), camera.camera, settings)
        views.append(View(camera, keypoints, recording.timestamps_ns.copy()))
    generator = {**recording.info.generator, "cameras": n_cameras}
    return dataclasses.replace(recording, views=views, info=dataclasses.replace(recording.info, generator=generator))
