"""Every tracker computes what it computed when the digests were stored (tests/run_digests.py).

A refactor must leave these equal; a change meant to alter what a tracker computes rewrites
them (``python tests/run_digests.py --write``) and says so in its commit."""

from __future__ import annotations

from pathlib import Path

import pytest
from run_digests import CASES, _tokens, case_digest, stored


@pytest.mark.parametrize("case", list(CASES))
def test_a_tracker_run_on_the_demo_matches_its_stored_digest(tmp_path: Path, case: str) -> None:
    assert case_digest(case, tmp_path) == stored()[case], f"{case}: the run differs from its stored digest"


def test_the_digest_text_sees_one_changed_value_and_not_the_last_bit() -> None:
    # Guards the guard: a canonical text blind to the content would pass any refactor.
    import numpy as np

    a = np.linspace(0.0, 1.0, 27)
    b = a.copy()
    b[5] += 1e-6
    c = a.copy()
    c[5] = np.nextafter(c[5], 2.0)
    assert list(_tokens(a)) != list(_tokens(b))
    assert list(_tokens(a)) == list(_tokens(c))
    assert len(set(stored().values())) == len(CASES)  # every case computes something of its own
