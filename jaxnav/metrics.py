"""Error metrics and consistency statistics: position errors, RMSE, NEES and χ² bands."""

from __future__ import annotations

from statistics import NormalDist

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike


def rmse(x: ArrayLike, axis: int | tuple[int, ...] | None = None) -> Array:
    """Root mean square of vector norms: ``sqrt(mean(|x|²))`` over ``axis`` of ``(..., d)``."""
    x = jnp.asarray(x)
    return jnp.sqrt(jnp.mean(jnp.sum(x * x, axis=-1), axis=axis))


def nees(err: ArrayLike, P: ArrayLike) -> Array:
    """Normalized estimation error squared ``eᵀ P⁻¹ e``; ``err (..., n)``, ``P (..., n, n)``.

    Solved with a Cholesky factor (``P`` must be symmetric positive definite).
    """
    err = jnp.asarray(err)
    L = jnp.linalg.cholesky(jnp.asarray(P))
    y = jnp.linalg.solve(L, err[..., None])[..., 0]
    return jnp.sum(y * y, axis=-1)


def chi2_quantile(p: float, dof: float) -> float:
    """Quantile of the χ² distribution (Wilson-Hilferty; relative error < 1e-3 for dof ≥ 15)."""
    z = NormalDist().inv_cdf(p)
    h = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - h + z * np.sqrt(h)) ** 3)


def nees_band(dof: int, runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the run-averaged NEES: ``χ²_{dof·runs}`` quantiles / runs (MATH.md §13.15).

    E.g. ``nees_band(15, 200) ≈ (14.25, 15.77)``; ``nees_band(3, 50) ≈ (2.36, 3.72)``.
    """
    a = 0.5 * (1.0 - confidence)
    k = dof * runs
    return chi2_quantile(a, k) / runs, chi2_quantile(1.0 - a, k) / runs
