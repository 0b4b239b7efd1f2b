"""Packaging: the wheel carries what the defaults need, the dependencies are what the code imports,
both CLIs report their version."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from support import build_wheel

from handreplay.formats.bundled import DEFAULT_PRIORS, DEMO_RECORDING, bundled_file
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "tracking", "common", "formats", "recorder", "replay", "handreplay", "recordings")
OPTIONAL = {"mediapipe": "detect", "distributed": "cluster", "pandas": "export"}
"""Imports that only an extra provides (imported lazily, with an install hint where missing)."""


def _pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def _requirement_name(spec: str) -> str:
    return re.split(r"[<>=!~\[; ]", spec, maxsplit=1)[0].lower().replace("_", "-")


def _third_party_imports() -> set[str]:
    """Top-level names of every module the package's code imports that is not ours or the standard library."""
    names: set[str] = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.Import):
                    names.update(alias.name.split(".")[0] for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n not in {"handreplay", "__future__"}}


@pytest.mark.slow
def test_dependencies_are_exactly_what_the_code_imports() -> None:
    project = _pyproject()["project"]
    declared = {_requirement_name(d) for d in project["dependencies"]}
    distributions = {name: {d.lower().replace("_", "-") for d in dists}
                     for name, dists in importlib.metadata.packages_distributions().items()}
    used: set[str] = set()
    for name in _third_party_imports() - set(OPTIONAL):
        assert name in distributions, f"{name} is imported but no installed distribution provides it"
        # cv2 comes from opencv-python-headless, and also from MediaPipe's opencv-contrib-python where
        # the detect extra is installed: one of the providers must be declared.
        providers = distributions[name] & declared
        assert providers, f"{name} is imported but none of {sorted(distributions[name])} is a dependency"
        used |= providers
    assert declared == used, f"declared but never imported: {sorted(declared - used)}"
    for name, extra in OPTIONAL.items():
        assert any(_requirement_name(d).startswith(name) for d in project["optional-dependencies"][extra])


def test_test_extra_holds_what_only_the_tests_import() -> None:
    test_extra = {_requirement_name(d) for d in _pyproject()["project"]["optional-dependencies"]["test"]}
    assert "filterpy" in test_extra and "filterpy" not in {_requirement_name(d) for d in
                                                           _pyproject()["project"]["dependencies"]}
    # The generator of schemas/v1 (protoc 25.1): newer grpcio-tools need protobuf >= 5, which MediaPipe refuses.
    assert "grpcio-tools==1.62.3" in _pyproject()["project"]["optional-dependencies"]["test"]


def test_bundled_files_are_found_through_the_package() -> None:
    demo, priors = bundled_file(DEMO_RECORDING), bundled_file(DEFAULT_PRIORS)
    assert demo is not None and demo.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert priors is not None and zipfile.is_zipfile(priors)
    assert bundled_file("no-such-file.mcap") is None


@pytest.mark.parametrize(("main", "prog"), [(recorder_main, "recorder"), (replay_main, "replay")])
def test_both_clis_print_their_version(main, prog: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"{prog} (handreplay) {importlib.metadata.version('handreplay')}"


def test_license_is_the_apache_text() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text and "END OF TERMS AND CONDITIONS" in text
    assert _pyproject()["project"]["license"] == {"text": "Apache-2.0"}


def test_the_package_says_it_is_typed() -> None:
    # PEP 561: without handreplay/py.typed in the installed package, mypy and pyright treat every
    # import of handreplay as untyped (Any) and check nothing against its annotations.
    assert (ROOT / "handreplay" / "py.typed").is_file()
    assert "py.typed" in _pyproject()["tool"]["setuptools"]["package-data"]["handreplay"]


@pytest.mark.slow
def test_wheel_carries_the_package_data_and_license(tmp_path: Path) -> None:
    """Build the wheel from a copy of the tracked tree and look inside (pip, no dependencies)."""
    wheel = build_wheel(ROOT, tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("handreplay/recordings/demo.mcap", "handreplay/recordings/priors.npz",
                   "handreplay/replay/cli.py", "handreplay/formats/bundled.py", "handreplay/common/errors.py", "handreplay/schemas/v1/handreplay_pb2.py",
                   "handreplay/schemas/proto/handreplay/v1/handreplay.proto",
                   "handreplay/py.typed"):
        assert needed in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE") for n in names)
    # Nothing of the checkout beyond the package: no tests, benchmarks, training recordings, nor this
    # repository's report (experiments/: docs/RESULTS.md's tables, targets and layout).
    assert not any(n.startswith(("tests/", "benchmarks/", "experiments/", "handreplay/experiments/",
                                 "handreplay/recordings/train/")) for n in names)
    assert not any(n.endswith(("/experiments.py", "/report.py", "/results_markdown.py", "/experiment_grid.py",
                               "/experiment_data.py")) for n in names)


def test_the_repository_report_is_no_package() -> None:
    """experiments/ (``python experiments/report.py``) is research tooling of this checkout: no package lists it
    and ``handreplay/`` links no folder to it, so neither a wheel nor an editable install carries it."""
    packages = _pyproject()["tool"]["setuptools"]["packages"]
    assert not any("experiments" in p for p in packages)
    assert not (ROOT / "handreplay" / "experiments").exists()
    assert not (ROOT / "replay" / "experiments.py").exists()
    assert (ROOT / "experiments" / "report.py").is_file() and not (ROOT / "experiments" / "__init__.py").exists()
