"""Documented failures that are not fixed yet, as strict xfails (issue 16).

Each test asserts what a correct filter would do and is marked ``xfail(strict=True,
raises=AssertionError)``: while the failure stands the suite passes; when a change fixes it the
test passes, ``strict`` turns that into a failure, and the mark (and the README's paragraph)
must go.  Any other exception is a real failure.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxnav.monte_carlo import run_filter_seeds
from jaxnav.sim import get_preset
from jaxnav.stats import nees_band


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="README: the paper's cross-covariance mode (P21 = Φ P11, P31 = P32 = 0, MATH.md §9.3) diverges "
    "with sequential triplets; clone mode is the default",
)
def test_paper_mode_sequential_nees_is_consistent():
    """60 s of ``paper-loop`` with sequential trifocal updates in ``mode="paper"``: the NEES
    should be in the 99 % band of ``χ²_{15·R}/R`` (R = 2 runs suffice against a divergence).
    Documented: 1e6-1e7 over 60 s (measured 7e7)."""
    cfg = get_preset("paper-loop").replace(duration=60.0)
    kw = {"mode": "paper"}
    st = run_filter_seeds(cfg, range(2), ("trifocal",), ("sequential",), filter_kw=kw)[("sequential", "trifocal")]
    nees = float(np.mean(st.nees[1:]) / 2)
    lo, hi = nees_band(15, 2, confidence=0.99)
    print(f"paper-mode NEES {nees:.3g}, band {lo:.1f}-{hi:.1f}")
    assert st.finite and lo <= nees <= hi, nees
