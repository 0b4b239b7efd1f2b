"""Commands are leaves (issue 13): a command parses arguments, builds a spec, makes library calls and prints.

- No command module imports another command module.
- Nothing outside the CLI entry points (``replay/cli.py``, ``recorder/cli.py``) imports a command
  module; the library never imports a CLI entry point (so it never drives a command by argv).
- Nobody builds ``argparse.Namespace(...)`` by hand (the way to call a command's work is its library
  function, not a fake parse), and the library never redirects stdout (to silence a command).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("schemas", "tracking", "common", "formats", "recorder", "replay")
"""Folders of the installed package."""
SCANNED = LIBRARY + ("tests", "benchmarks", "examples")
ENTRY_POINTS = {"replay/cli.py", "recorder/cli.py"}
COMMAND_PACKAGES = ("handreplay.replay.commands", "handreplay.recorder.commands")
CLI_MODULES = {"handreplay.replay.cli", "handreplay.recorder.cli"}

KNOWN_COMMAND_IMPORTS: set[tuple[str, str]] = set()
"""(file, imported command module) pairs still tolerated, each with its owner."""


def _module_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] in ("schemas", "tracking", "common", "formats", "recorder", "replay"):
        parts.insert(0, "handreplay")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute or relative, ``from X import name`` counted as X and X.name."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = _module_of(path).rsplit(".", 0 if path.name == "__init__.py" else 1)[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)] if node.level > 1 else anchor
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value)
    return names


def _commands_imported(path: Path) -> set[str]:
    return {m for m in _imported_modules(path)
            if any(m.startswith(p + ".") for p in COMMAND_PACKAGES) and m.count(".") == 3}


def _namespace_calls(path: Path) -> int:
    tree = ast.parse(path.read_text(), filename=str(path))
    return sum(1 for node in ast.walk(tree) if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
               and node.func.attr == "Namespace" and getattr(node.func.value, "id", None) == "argparse")


def _redirects_stdout(path: Path) -> bool:
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr == "redirect_stdout":
            return True
        if isinstance(node, ast.Name) and node.id == "redirect_stdout":
            return True
        if isinstance(node, ast.Assign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                for t in ast.walk(target):
                    if isinstance(t, ast.Attribute) and t.attr == "stdout" and getattr(t.value, "id", None) == "sys":
                        return True
    return False


def _sources(folders: tuple[str, ...]) -> list[Path]:
    return sorted(p for folder in folders if (ROOT / folder).is_dir() for p in (ROOT / folder).rglob("*.py")
                  if "_pb2" not in p.name)


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_no_command_imports_another_and_only_the_cli_imports_commands() -> None:
    offenders = set()
    for path in _sources(SCANNED):
        if _rel(path) in ENTRY_POINTS:
            continue
        for module in _commands_imported(path) - {_module_of(path)}:
            offenders.add((_rel(path), module))
    assert offenders - KNOWN_COMMAND_IMPORTS == set()
    # The known exceptions must still be real, or the list goes stale.
    assert KNOWN_COMMAND_IMPORTS <= offenders, sorted(KNOWN_COMMAND_IMPORTS - offenders)


def test_the_library_never_drives_a_command() -> None:
    offenders = {_rel(p): sorted(_imported_modules(p) & CLI_MODULES) for p in _sources(LIBRARY)
                 if _rel(p) not in ENTRY_POINTS}
    assert {k: v for k, v in offenders.items() if v} == {}
    assert [_rel(p) for p in _sources(LIBRARY) if _redirects_stdout(p)] == []


def test_nobody_builds_argparse_namespaces() -> None:
    assert {_rel(p): n for p in _sources(SCANNED) if (n := _namespace_calls(p))} == {}


def test_the_checker_sees_what_it_forbids(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Guards the test itself: an ast walk that found nothing would pass vacuously.
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    folder = tmp_path / "replay" / "commands"
    folder.mkdir(parents=True)
    probe = folder / "probe.py"
    probe.write_text(
        "import argparse, contextlib, sys, importlib\n"
        "from handreplay.replay.commands import run\n"
        "from . import eval as e\n"
        "from .train import expand\n"
        "import handreplay.recorder.commands.info\n"
        "from handreplay.replay.cli import main\n"
        "importlib.import_module('handreplay.replay.commands.view')\n"
        "args = argparse.Namespace(x=1)\n"
        "with contextlib.redirect_stdout(None):\n    pass\n"
    )
    assert _commands_imported(probe) == {
        "handreplay.replay.commands.run", "handreplay.replay.commands.eval", "handreplay.replay.commands.train",
        "handreplay.recorder.commands.info", "handreplay.replay.commands.view"}
    assert "handreplay.replay.cli" in _imported_modules(probe)
    assert _namespace_calls(probe) == 1 and _redirects_stdout(probe)
    other = tmp_path / "replay" / "x.py"
    other.write_text("import sys\nsys.stdout = open('/dev/null', 'w')\n")
    assert _redirects_stdout(other)
    clean = tmp_path / "replay" / "y.py"
    clean.write_text("import sys\nprint('x', file=sys.stdout)\nfrom handreplay.replay.pipeline import run\n")
    assert not _redirects_stdout(clean) and _commands_imported(clean) == set() and _namespace_calls(clean) == 0
