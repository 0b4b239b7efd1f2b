"""The files the package ships for its defaults: the demo recording, the default action priors and shape model.

They live in the repository's ``recordings/`` folder, installed as package data of
``handreplay.recordings`` (pyproject.toml), and are found through ``importlib.resources``, so the
defaults work from a wheel installed anywhere as well as from an editable checkout.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

DEMO_RECORDING = "demo.mcap"
DEFAULT_PRIORS = "priors.npz"
DEFAULT_SHAPE_MODEL = "shape_model.npz"


def bundled_file(name: str) -> Path | None:
    """The path of bundled file ``name`` (e.g. ``demo.mcap``), or None when this install lacks it.

    Installed wheels unpack to the file system, so the resource is a real file whose path can be
    recorded in a run's lineage and opened by the MCAP reader."""
    try:
        resource = resources.files("handreplay.recordings") / name
    except ModuleNotFoundError:
        return None
    path = Path(str(resource))
    return path if path.is_file() else None


def demo_recording() -> Path:
    """The bundled demo recording (a synthetic held-out subject, 806 frames), wherever the package is installed.

    What ``replay run`` replays when no recording is given; from Python, the way to it that does not
    depend on the current folder (``recordings/demo.mcap`` exists only in a checkout).

    Returns
    -------
    Path
        The installed ``demo.mcap``.

    Raises
    ------
    FileNotFoundError
        Where this install carries no demo recording (a wheel built without its package data).
    """
    path = bundled_file(DEMO_RECORDING)
    if path is None:
        raise FileNotFoundError("this install of handreplay carries no bundled demo recording (handreplay.recordings)")
    return path

