"""The textbook Kalman update with the dense ``(rN) × (rN)`` innovation matrix (a test oracle).

``jaxnav.iekf.structured_update`` never forms this matrix (PERFORMANCE-PROTOTYPE.md); the
tests check it against this and ``benchmarks/bench_update.py`` times the two side by side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


def dense_update(P: ArrayLike, H: ArrayLike, z: ArrayLike, R: ArrayLike) -> tuple[Array, Array, Array]:
    """The textbook Kalman update on the stacked rows, with the dense
    ``(rN) × (rN)`` innovation matrix and Joseph form.  ``(dx, P⁺, NIS)``"""
    P = jnp.asarray(P)
    H = jnp.asarray(H)
    N, r, n = H.shape
    Hs = H.reshape(N * r, n)
    zs = jnp.asarray(z).reshape(N * r)
    Rs = jax.scipy.linalg.block_diag(*jnp.asarray(R))
    S = Hs @ P @ Hs.T + Rs
    K = jnp.linalg.solve(S, Hs @ P).T
    IKH = jnp.eye(n, dtype=P.dtype) - K @ Hs
    Pp = IKH @ P @ IKH.T + K @ Rs @ K.T
    return K @ zs, 0.5 * (Pp + Pp.T), zs @ jnp.linalg.solve(S, zs)
