"""Dense Cholesky factorization, PSD square root and triangular solve of one ``(n, n)`` matrix
as plain XLA loops, with no LAPACK call (issue 15: run time).

``jnp.linalg.cholesky``, ``eigh`` and ``solve_triangular`` lower to LAPACK custom calls on
CPU.  XLA:CPU emits a ``while`` loop whose body holds no custom call as one compiled kernel
(its small-while-loop hoisting, :data:`jaxnav.jax_setup.CPU_FLAGS`); a loop with a custom
call in it runs op by op instead, and each of the few hundred small ops of the filter's
update then costs a dispatch.  The update factors matrices of ``n ≤ 39`` once or twice per
Gauss-Newton step, so the ``O(n³)`` loops here cost microseconds.

Every function works on one matrix (``vmap`` batches them) and is differentiable by JAX's
rules for ``fori_loop`` (forward and reverse mode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

#: a pivot below this fraction of its diagonal entry is a zero pivot in :func:`psd_sqrt`
PSD_PIVOT_RTOL = 1e-12

#: a pivot below minus this fraction of its diagonal entry is negative beyond rounding
#: (:func:`psd_sqrt_checked`): the matrix is indefinite, not a rounded semi-definite one
NEGATIVE_PIVOT_RTOL = 1e-8


def _cholesky(A: Array, rtol: float | None) -> tuple[Array, Array]:
    """Right-looking (outer-product) Cholesky; ``rtol``: zero a column whose pivot is below
    ``rtol`` times its diagonal entry (positive semi-definite input), else floor the pivot at
    the smallest normal number (positive definite input).  Returns ``(L, negative)``, the
    count of pivots below ``−NEGATIVE_PIVOT_RTOL`` times their diagonal entry."""
    n = A.shape[-1]
    idx = jnp.arange(n)
    diag0 = jnp.diagonal(A)
    tiny = jnp.finfo(A.dtype).tiny

    def body(j: Array, c: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        S, L, neg = c  # S: the Schur complement still to factor (rows, columns >= j)
        s = S[j, j]
        neg = neg + (s < -NEGATIVE_PIVOT_RTOL * jnp.abs(diag0[j])).astype(neg.dtype)
        if rtol is None:
            ok = jnp.asarray(True)
            d = jnp.sqrt(jnp.maximum(s, tiny))
        else:
            # a non-finite pivot is kept (and propagates): an overflowed covariance must not
            # come out as a finite factor
            ok = (s > rtol * jnp.maximum(diag0[j], tiny)) | ~jnp.isfinite(s)
            d = jnp.sqrt(jnp.where(ok, s, 1.0))
        col = jnp.where(ok & (idx >= j), S[:, j] / d, 0.0)
        L = jax.lax.dynamic_update_slice(L, col[:, None], (0, j))
        S = S - col[:, None] * col[None, :]
        return S, L, neg

    _, L, neg = jax.lax.fori_loop(0, n, body, (A, jnp.zeros_like(A), jnp.zeros((), jnp.int32)))
    return L, neg


def cholesky(A: Array) -> Array:
    """Lower Cholesky factor ``L (n, n)``, ``L Lᵀ = A``, of a symmetric positive definite
    ``A (n, n)`` (only its lower triangle is read after symmetrization by the caller).  A
    non-positive pivot is floored at the smallest normal number (no NaN)."""
    return _cholesky(A, None)[0]


def psd_sqrt(A: Array, rtol: float = PSD_PIVOT_RTOL) -> Array:
    """``L (n, n)`` lower triangular with ``L Lᵀ = A`` for a symmetric positive
    *semi*-definite ``A`` (e.g. a covariance right after a stochastic clone, which has exact
    duplicate rows): the Cholesky factor with the columns of zero pivots set to zero.

    A pivot (Schur complement diagonal) at or below ``rtol`` times its own diagonal entry of
    ``A`` counts as zero: in exact arithmetic it is, and in floating point it is the rounding
    of a difference of equal numbers.  ``L Lᵀ`` then equals ``A`` to that relative rounding.
    Any square root serves the square-root update (:func:`jaxnav.iekf.information_update`):
    ``L (I + Lᵀ A L)⁻¹ Lᵀ`` does not depend on which one.  A non-finite entry of ``A`` gives a
    non-finite ``L`` (never a finite factor of an overflowed covariance).

    A negative pivot is zeroed like a zero one; :func:`psd_sqrt_checked` also counts them.
    """
    return _cholesky(A, rtol)[0]


def psd_sqrt_checked(A: Array, rtol: float = PSD_PIVOT_RTOL) -> tuple[Array, Array]:
    """:func:`psd_sqrt` and the number of its pivots that were negative beyond rounding
    (below ``−NEGATIVE_PIVOT_RTOL`` times their diagonal entry; int32 scalar): an indefinite
    ``A`` (e.g. a joint prior assembled from blocks of different times, MATH.md §9.10) gets
    a square root of a *different*, semi-definite matrix, and the count says so instead of
    the zeroing passing silently."""
    return _cholesky(A, rtol)


def lower_solve_dense(L: Array, B: Array) -> Array:
    """``X (n, m)`` with ``L X = B`` for a lower triangular ``L (n, n)`` (forward
    substitution, one row per loop step)."""
    n = L.shape[-1]
    idx = jnp.arange(n)

    def body(i: Array, X: Array) -> Array:
        row = jnp.where(idx < i, L[i], 0.0)  # the solved rows of X only
        xi = (B[i] - row @ X) / L[i, i]
        return jax.lax.dynamic_update_slice(X, xi[None, :], (i, 0))

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(B))


__all__ = ["NEGATIVE_PIVOT_RTOL", "PSD_PIVOT_RTOL", "cholesky", "lower_solve_dense", "psd_sqrt", "psd_sqrt_checked"]
