"""jaxnav.smallmat against jnp.matmul: the same products to rounding, below and above UNROLL."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.smallmat import UNROLL, mm, mmt, mv, tmm


@pytest.mark.parametrize("k", [1, 3, UNROLL, UNROLL + 19])
def test_products_equal_matmul(k):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(5, 4, k))
    b = rng.normal(size=(5, k, 3))
    c = rng.normal(size=(5, 2, k))
    x = rng.normal(size=(5, k))
    # k terms of size ~1 in float64: rounding is a few k·eps
    tol = 8 * k * np.finfo(np.float64).eps
    np.testing.assert_allclose(mm(jnp.asarray(a), jnp.asarray(b)), a @ b, rtol=0, atol=tol)
    np.testing.assert_allclose(tmm(jnp.asarray(b), jnp.asarray(b)), np.swapaxes(b, 1, 2) @ b, rtol=0, atol=tol)
    np.testing.assert_allclose(mmt(jnp.asarray(a), jnp.asarray(c)), a @ np.swapaxes(c, 1, 2), rtol=0, atol=tol)
    np.testing.assert_allclose(mv(jnp.asarray(a), jnp.asarray(x)), np.einsum("fmk,fk->fm", a, x), rtol=0, atol=tol)
    # a shared left factor broadcasts over the batch, as jnp.matmul does
    np.testing.assert_allclose(mm(jnp.asarray(a[0]), jnp.asarray(b)), a[0] @ b, rtol=0, atol=tol)


def test_contraction_mismatch_is_named():
    with pytest.raises(ValueError, match=r"mm: contraction sizes differ, \(2, 3\) @ \(4, 2\)"):
        mm(jnp.zeros((2, 3)), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="mv: contraction sizes differ"):
        mv(jnp.zeros((2, 3)), jnp.zeros(4))
