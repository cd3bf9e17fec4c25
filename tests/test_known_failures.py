"""Documented failures that are not fixed yet, as strict xfails (issue 16).

Each test asserts what a correct filter would do and is marked ``xfail(strict=True,
raises=AssertionError)``: while the failure stands the suite passes; when a change fixes it the
test passes, ``strict`` turns that into a failure, and the mark (and the README's paragraph)
must go.  Any other exception is a real failure.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxnav.experiments import run_filter_seeds
from jaxnav.sim import cached_world, get_preset
from jaxnav.stats import nees_band

RUNS = 3


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="README 'Loop mode is still over-confident': the loop update uses the stored first-pass P21 "
    "with P31 = P32 = 0 (MATH.md §9.3), ignoring the correlation between the first pass and the present",
)
def test_loop_mode_nees_is_consistent():
    """The whole 215 s ``paper-loop`` in loop mode (sequential updates in the first pass, loop
    triplets in the second): the run-averaged 15-state NEES over the second pass should lie
    in the 99 % band of ``χ²_{15·R}/R`` (R = 3 runs), as every sequential NEES does.
    Documented: 27 over the whole run (200 runs); 35 over the whole run with 8 runs."""
    cfg = get_preset("paper-loop")
    st = run_filter_seeds(cfg, range(RUNS), ("trifocal",), ("loop",))[("loop", "trifocal")]
    assert st.runs == RUNS and st.finite
    second = np.asarray(cached_world(cfg)[0].schedule.kf_pass) > 0
    nees = float(np.mean(st.nees[second]) / RUNS)
    lo, hi = nees_band(15, RUNS, confidence=0.99)
    print(f"loop-mode NEES {nees:.1f}, band {lo:.1f}-{hi:.1f}")
    assert lo <= nees <= hi, nees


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
