"""Dense Cholesky, PSD square root and triangular solve as plain XLA loops (:mod:`jaxnav.linalg`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.linalg import cholesky, lower_solve_dense, psd_sqrt

CHOL = jax.jit(cholesky)
SQRT = jax.jit(psd_sqrt)
SOLVE = jax.jit(lower_solve_dense)


def _spd(n: int, seed: int) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 27, 39])
def test_cholesky_and_solve_match_lapack(n):
    A = _spd(n, n)
    L = np.asarray(CHOL(jnp.asarray(A)))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-11, atol=1e-13)
    B = np.random.default_rng(1).normal(size=(n, 5))
    X = np.asarray(SOLVE(jnp.asarray(L), jnp.asarray(B)))
    np.testing.assert_allclose(L @ X, B, rtol=1e-11, atol=1e-12)


def test_psd_sqrt_of_a_cloned_covariance():
    """A covariance right after a stochastic clone has exact duplicate rows and columns (the
    clone equals the pose it copies): rank-deficient, where a plain Cholesky meets a zero
    pivot.  ``L Lᵀ`` reproduces it to rounding, ``L`` is lower triangular and finite, and the
    duplicate's columns are zero."""
    s = np.geomspace(1e-3, 1e1, 15)  # standard deviations over four decades, as in a 15-state
    P = _spd(15, 3) * np.outer(s, s)
    S = np.zeros((21, 15))
    S[:15] = np.eye(15)
    S[15:18, 0:3] = np.eye(3)  # the clone of δp and φ
    S[18:21, 6:9] = np.eye(3)
    J = S @ P @ S.T
    L = np.asarray(SQRT(jnp.asarray(J)))
    assert np.all(np.isfinite(L)) and np.allclose(np.triu(L, 1), 0.0)
    d = np.sqrt(np.diag(J))
    assert np.abs((L @ L.T - J) / np.outer(d, d)).max() <= 1e-12
    assert np.abs(L[:, 15:]).max() <= 1e-6 * np.abs(L).max()  # zero pivots: the clone adds nothing
    # an overflowed or NaN covariance must not come out as a finite factor
    for bad in (np.inf, np.nan):
        Jb = J.copy()
        Jb[4, 4] = bad
        assert not np.all(np.isfinite(np.asarray(SQRT(jnp.asarray(Jb)))))
        assert not np.all(np.isfinite(np.asarray(CHOL(jnp.asarray(Jb)))))
    # a positive definite matrix gets its ordinary Cholesky factor
    np.testing.assert_allclose(np.asarray(SQRT(jnp.asarray(P))), np.linalg.cholesky(P), rtol=1e-10, atol=1e-16)


def test_gradients_match_lapack_versions():
    """Reverse mode through the loops (``jax.grad``, as the noise tuning uses it) equals the
    gradient through JAX's LAPACK-based ``cholesky`` and ``solve_triangular``."""
    A = jnp.asarray(_spd(6, 0))
    B = jnp.asarray(np.random.default_rng(2).normal(size=(6, 3)))
    W = jnp.asarray(np.random.default_rng(3).normal(size=(6, 3)))

    def ours(a: jax.Array) -> jax.Array:
        return jnp.sum(W * lower_solve_dense(cholesky(0.5 * (a + a.T)), B))

    def lapack(a: jax.Array) -> jax.Array:
        L = jnp.linalg.cholesky(0.5 * (a + a.T))
        return jnp.sum(W * jax.scipy.linalg.solve_triangular(L, B, lower=True))

    np.testing.assert_allclose(np.asarray(jax.grad(ours)(A)), np.asarray(jax.grad(lapack)(A)), rtol=1e-9, atol=1e-12)


def test_compiled_without_lapack_calls():
    """Their whole point: no LAPACK custom call, so XLA:CPU can compile a loop that uses them
    into one kernel (``jaxnav.jax_setup``)."""
    A = jnp.asarray(_spd(5, 1))
    for f in (CHOL, SQRT):
        assert "custom_call_target" not in f.lower(A).compile().as_text()
    assert "custom_call_target" not in SOLVE.lower(A, A).compile().as_text()
    # (the LAPACK version has one, so the check can fail)
    assert "custom_call_target" in jax.jit(jnp.linalg.cholesky).lower(A).compile().as_text()
