"""handreplay: record, replay and debug 3D hand trackers with learnt action priors.

The distribution installs one import name. Its subpackages live in the repository's top-level
folders (``schemas/``, ``tracking/``, ``recorder/``, ``replay/``) and are installed as
``handreplay.schemas``, ``handreplay.tracking``, ``handreplay.recorder`` and ``handreplay.replay``.
"""

from __future__ import annotations
