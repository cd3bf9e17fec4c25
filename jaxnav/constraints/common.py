"""Shared pieces of the constraint residuals: camera frames from navigation states."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike


def camera_frames(
    positions: ArrayLike, rotations: ArrayLike, R_cb: ArrayLike | None = None, lever_arm: ArrayLike | None = None
) -> tuple[Array, Array]:
    """Camera-to-n rotations ``R_k = C_k C_c^b`` ``(K, 3, 3)`` and centres ``c_k = p_k + C_k ℓ^b``
    ``(K, 3)`` from IMU positions ``(K, 3)`` and ``C_b^n`` ``(K, 3, 3)`` (MATH.md §1.2, §6.1)."""
    p = jnp.asarray(positions)
    C = jnp.asarray(rotations)
    Rcb = jnp.eye(3, dtype=C.dtype) if R_cb is None else jnp.asarray(R_cb, dtype=C.dtype)
    lever = jnp.zeros(3, dtype=C.dtype) if lever_arm is None else jnp.asarray(lever_arm, dtype=C.dtype)
    return C @ Rcb, p + jnp.einsum("kij,j->ki", C, lever)


def homogeneous(xy: ArrayLike) -> Array:
    """``(..., 2) -> (..., 3)`` by appending 1."""
    xy = jnp.asarray(xy)
    return jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)


def los_vectors(R: Array, y: Array) -> Array:
    """Line-of-sight vectors ``q_k = R_k x̄_k`` in n, ``(K, 3)``, for one feature ``y (K, 2)``."""
    return jnp.einsum("kij,kj->ki", R, homogeneous(y))
