"""The layering of DESIGN.md: schemas and tracking import nothing of ours, nothing imports replay,
and tracking/ does no I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "tracking", "recorder", "replay")
ALLOWED = {
    "schemas": set(),
    "tracking": set(),
    "recorder": {"schemas", "tracking"},
    "replay": {"schemas", "tracking", "recorder"},
}
# Modules whose presence in tracking/ would mean file, network or process I/O.
IO_MODULES = {"io", "os", "pathlib", "shutil", "socket", "subprocess", "mcap", "mcap_protobuf", "rerun",
              "cv2", "json", "pickle", "tempfile", "urllib", "requests", "tqdm", "zipfile", "csv"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "open":
            names.add("open()")
    return names


def _sources(package: str) -> list[Path]:
    return sorted(p for p in (ROOT / package).rglob("*.py") if "_pb2" not in p.name)


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_flow_one_way(package: str) -> None:
    forbidden = set(PACKAGES) - ALLOWED[package] - {package}
    offenders = {
        str(path.relative_to(ROOT)): sorted(_imports(path) & forbidden) for path in _sources(package)
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_tracking_does_no_io() -> None:
    offenders = {
        str(path.relative_to(ROOT)): sorted(_imports(path) & (IO_MODULES | {"open()"}))
        for path in _sources("tracking")
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_checker_sees_imports(tmp_path: Path) -> None:
    # Guards the test itself: an ast walk that found nothing would pass vacuously.
    probe = tmp_path / "probe.py"
    probe.write_text("import os\nfrom replay.cli import main\nopen('x')\n")
    assert _imports(probe) == {"os", "replay", "open()"}
