"""Helpers shared by several test files (imported as ``support``; pytest puts tests/ on the path)."""

from __future__ import annotations

import pytest


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The CLI's stderr, asserted to be a single line and no traceback."""
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in captured.err
    return err
