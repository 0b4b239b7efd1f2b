"""The layers (CONTRIBUTING.md, "Layers"): schemas and tracking import nothing of ours, common (the
plumbing) nothing either, formats (every file format) only those three, recorder those and formats,
replay everything; nothing imports replay; tracking/ does no I/O; every import of ours goes through
the one import name `handreplay`, whose folders are links to the top-level ones; and no test module
imports another (shared fixtures are in tests/conftest.py, shared helpers in tests/support.py)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "tracking", "common", "formats", "recorder", "replay")
ALLOWED = {
    "schemas": set(),
    "tracking": set(),
    "common": set(),
    "formats": {"schemas", "tracking", "common"},
    "recorder": {"schemas", "tracking", "common", "formats"},
    "replay": {"schemas", "tracking", "common", "formats", "recorder"},
}
# Modules whose presence in tracking/ would mean file, network or process I/O.
IO_MODULES = {"io", "os", "pathlib", "shutil", "socket", "subprocess", "mcap", "mcap_protobuf", "rerun",
              "cv2", "json", "pickle", "tempfile", "urllib", "requests", "tqdm", "zipfile", "csv"}


def _top_name(module: str) -> str:
    """The package a module belongs to: ``handreplay.tracking.x`` -> ``tracking``, ``os.path`` -> ``os``."""
    parts = module.split(".")
    if parts[0] == "handreplay" and len(parts) > 1:
        return parts[1]
    return parts[0]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(_top_name(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(_top_name(node.module))
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "open":
            names.add("open()")
    return names


def _bare_imports(path: Path) -> set[str]:
    """Imports of our packages by their folder name (``import tracking``), which bypass ``handreplay``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names if alias.name.split(".")[0] in PACKAGES)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] in PACKAGES:
                names.add(node.module)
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


def test_every_import_of_ours_goes_through_handreplay() -> None:
    # A bare `import schemas` would load PyPI's `schemas` where it is installed, or this checkout's
    # folder a second time under another name.
    sources = [p for p in ROOT.rglob("*.py") if not ({".venv", ".ci-venv", ".git", "build"} & set(p.parts))]
    offenders = {str(p.relative_to(ROOT)): sorted(_bare_imports(p)) for p in sources}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_every_package_folder_is_linked_under_the_import_name() -> None:
    # handreplay/NAME -> ../NAME: the checkout has the installed layout, so static analysers and a
    # plain `sys.path` entry resolve `handreplay.NAME...` without an import hook.
    for name in (*PACKAGES, "recordings"):
        link = ROOT / "handreplay" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), link
        assert (ROOT / name / "__init__.py").is_file()
    linked = {p.name for p in (ROOT / "handreplay").iterdir() if p.is_symlink()}
    assert linked == {*PACKAGES, "recordings"}


def _test_module_imports(source: str, prefix: str = "test_") -> set[str]:
    """The test modules (named ``prefix*``) that ``source`` imports: at its top, inside a function, or
    in a string of code that a test hands to a child Python (``python -c``)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names if alias.name.split(".")[0].startswith(prefix))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0].startswith(prefix):
            names.add(node.module)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "import " in node.value:
            try:
                names |= _test_module_imports(node.value, prefix)
            except SyntaxError:  # prose that mentions importing, not code
                pass
    return names


def test_no_test_module_imports_another() -> None:
    # Shared fixtures live in tests/conftest.py and shared helpers in tests/support.py: a test module
    # that imported another would run that module's fixtures and side effects, and break when it moves.
    offenders = {
        str(path.relative_to(ROOT)): sorted(_test_module_imports(path.read_text()))
        for path in sorted((ROOT / "tests").rglob("*.py"))
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_checker_sees_imports(tmp_path: Path) -> None:
    # Guards the test itself: an ast walk that found nothing would pass vacuously.
    probe = tmp_path / "probe.py"
    probe.write_text("import os\nfrom handreplay.replay.cli import main\nimport tracking.x\nopen('x')\n")
    assert _imports(probe) == {"os", "replay", "tracking", "open()"}
    assert _bare_imports(probe) == {"tracking.x"}
    # The probe's modules are named probe_*, so that this file's own check does not find them.
    code = "import probe_a\nfrom probe_b import f\nimport support\ndef g():\n    from probe_c.x import h\n"
    child = f"CHILD = {'from probe_d import x'!r}\nNOTE = 'import this, or not'\n"
    assert _test_module_imports(code + child, "probe_") == {"probe_a", "probe_b", "probe_c.x", "probe_d"}
