"""The public API of ``import handreplay`` (docs/API.md): every name resolves, loads lazily and is documented
with numpydoc sections that name every parameter."""

from __future__ import annotations

import dataclasses
import inspect
import re
import subprocess
import sys

import pytest

import handreplay

SECTION = re.compile(r"^\s*(Parameters|Returns|Yields|Raises|See Also|Notes|Examples|Attributes)\n\s*-{3,}\s*$",
                     re.MULTILINE)


def documented_parameters(doc: str) -> set[str]:
    """Names in a numpydoc ``Parameters`` section (``a, b : type`` documents both; ``**options`` too)."""
    match = re.search(r"^\s*Parameters\n\s*-{3,}\n(.*?)(?=^\s*\w[\w ]*\n\s*-{3,}\s*$|\Z)", doc, re.MULTILINE | re.DOTALL)
    if match is None:
        return set()
    block = match.group(1)
    indent = min((len(line) - len(line.lstrip()) for line in block.splitlines() if line.strip()), default=0)
    names: set[str] = set()
    for line in block.splitlines():
        if line.strip() and len(line) - len(line.lstrip()) == indent:
            head = line.strip().split(" : ")[0]
            names.update(n.strip().lstrip("*") for n in head.split(","))
    return names


def test_the_parser_reads_numpydoc() -> None:
    doc = """Do it.

    Parameters
    ----------
    a, b : int
        Two numbers.
    c : str, optional
        A name.
    **options
        More.

    Returns
    -------
    int
        The sum.
    """
    assert documented_parameters(doc) == {"a", "b", "c", "options"}
    assert documented_parameters("One line.") == set()


def test_every_public_name_resolves() -> None:
    for name in handreplay.__all__:
        assert getattr(handreplay, name) is not None, name
    assert set(handreplay.__all__) <= set(dir(handreplay))
    with pytest.raises(AttributeError):
        handreplay.no_such_thing  # noqa: B018


FUNCTIONS = ("read_recording", "write_recording", "make_tracker", "load_priors", "save_priors", "train_priors",
             "prepare", "execute", "run", "train", "read_run", "evaluate", "evaluate_file", "grid", "sweep")
SPECS = ("RunSpec", "TrainSpec")


@pytest.mark.parametrize("name", FUNCTIONS)
def test_public_functions_have_numpydoc_naming_every_parameter(name: str) -> None:
    func = getattr(handreplay, name)
    doc = inspect.getdoc(func) or ""
    assert SECTION.search(doc), f"{name}: no numpydoc section"
    parameters = {p for p in inspect.signature(func).parameters if p != "self"}
    assert parameters <= documented_parameters(doc), f"{name}: undocumented {sorted(parameters - documented_parameters(doc))}"
    returns = inspect.signature(func).return_annotation
    if returns not in ("None", None, inspect.Signature.empty):
        assert re.search(r"^Returns\n-{3,}", doc, re.MULTILINE), f"{name}: returns {returns} but has no Returns"


@pytest.mark.parametrize("name", SPECS)
def test_specs_document_every_field(name: str) -> None:
    cls = getattr(handreplay, name)
    fields = {f.name for f in dataclasses.fields(cls)}
    assert fields <= documented_parameters(inspect.getdoc(cls) or ""), sorted(fields - documented_parameters(cls.__doc__))


def test_import_handreplay_loads_nothing_heavy() -> None:
    code = ("import sys, handreplay; handreplay.__all__; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'numpy', 'scipy', 'mcap', 'rerun', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
