"""χ² bands and NEES against MATH.md §13.15 and an independent computation."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.metrics import nees, rmse
from jaxnav.stats import chi2_quantile, nees_band


@pytest.mark.parametrize(
    ("dof", "runs", "lo", "hi"),
    [(15, 20, 12.7, 17.5), (15, 50, 13.5, 16.6), (15, 100, 13.9, 16.1), (15, 200, 14.3, 15.8), (3, 50, 2.36, 3.72)],
)
def test_nees_band_matches_math_table(dof, runs, lo, hi):
    a, b = nees_band(dof, runs)
    assert a == pytest.approx(lo, abs=0.06) and b == pytest.approx(hi, abs=0.06)


def test_chi2_quantile_against_sampling():
    rng = np.random.default_rng(0)
    s = (rng.standard_normal((200000, 30)) ** 2).sum(1)
    assert chi2_quantile(0.975, 30) == pytest.approx(np.quantile(s, 0.975), rel=5e-3)


def test_nees_and_rmse():
    P = jnp.array([[4.0, 1.0], [1.0, 2.0]])
    e = jnp.array([1.0, -2.0])
    assert float(nees(e, P)) == pytest.approx(float(e @ jnp.linalg.solve(P, e)))
    assert float(rmse(jnp.array([[3.0, 4.0], [0.0, 0.0]]))) == pytest.approx(np.sqrt(12.5))
