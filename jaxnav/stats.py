"""Exact χ² quantiles and the consistency bands built on them (MATH.md §9.4, §13 items 14-15).

The estimator's gates (per-feature and joint NIS tests, :mod:`jaxnav.update`) and the
Monte Carlo NEES bands use the same function, so a gate at probability ``p`` rejects a
consistent feature with probability ``1 − p`` exactly (the Wilson-Hilferty approximation
used before gave 16.55 instead of 16.27 at 3 dof and p = 0.999: a true tail of 0.087 %).
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv


def chi2_quantile(p: float, dof: float) -> float:
    """Quantile of the χ² distribution with ``dof`` degrees of freedom at probability ``p``
    (exact: ``2 P⁻¹(dof/2, p)``, the inverse regularized lower incomplete gamma function)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p}")
    if dof <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {dof}")
    return float(2.0 * gammaincinv(0.5 * dof, p))


def chi2_quantile_table(p: float, rows: int, count: int) -> np.ndarray:
    """``(count + 1,)`` quantiles at ``dof = rows · j`` for ``j = 0 … count`` (entry 0 is 0):
    a lookup table for a test whose degrees of freedom are only known inside a traced
    program (the joint NIS of an update with ``j`` accepted features)."""
    out = np.zeros(count + 1)
    for j in range(1, count + 1):
        out[j] = chi2_quantile(p, rows * j)
    return out


#: the spacing in degrees of freedom of :func:`chi2_quantile_grid`
GRID_STEP = 0.125


def chi2_quantile_grid(p: float, dof_max: float) -> np.ndarray:
    """Quantiles at ``dof = 0, GRID_STEP, 2 GRID_STEP, … ≥ dof_max`` (entry 0 is 0): the table
    of a test whose (non-integer) degrees of freedom are only known inside a traced program,
    read by linear interpolation (the state-space test, :func:`jaxnav.iekf.state_test_fails`;
    the interpolation error is below 1e-3 of the quantile above 1 dof)."""
    n = int(np.ceil(dof_max / GRID_STEP)) + 1
    return np.array([0.0] + [chi2_quantile(p, GRID_STEP * j) for j in range(1, n + 1)])


def nees_band(dof: int, runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the run-averaged NEES: ``χ²_{dof·runs}`` quantiles / runs (MATH.md §13.15).

    E.g. ``nees_band(15, 200) ≈ (14.25, 15.77)``; ``nees_band(3, 50) ≈ (2.36, 3.72)``.
    """
    a = 0.5 * (1.0 - confidence)
    k = dof * runs
    return chi2_quantile(a, k) / runs, chi2_quantile(1.0 - a, k) / runs


__all__ = ["chi2_quantile", "chi2_quantile_table", "nees_band"]
