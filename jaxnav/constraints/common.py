"""Shared pieces of the constraint residuals: camera frames from navigation states."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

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


def baseline_scale(centres: Array, floor: float = 1e-9) -> Array:
    """``s = √(‖c₂ − c₁‖² + ‖c₃ − c₁‖²)`` (m) of camera centres ``(K, 3)`` (``K = 2`` or 3):
    homogeneous of degree 1 in the baselines, floored at ``floor`` metres."""
    d = centres[1:] - centres[:1]
    return jnp.sqrt(jnp.maximum(jnp.sum(d * d), floor * floor))


def scale_normalized(residual: Callable[..., Array], views: tuple[int, ...] = (0, 1, 2)) -> Callable[..., Array]:
    """Wrap a residual ``f(positions, rotations, points, R_cb=, lever_arm=, ...)`` so that it
    is divided by :func:`baseline_scale` of the camera centres of ``views``.

    Why (a change to MATH.md §6.4 item 3): every constraint here is homogeneous of degree 1 in
    the baselines, ``h(αB) = α h(B)``, so its derivative along the overall scale direction is
    ``h`` itself.  At noisy image points ``h ≠ 0`` and the linearized model then reads the
    image noise as information on the metric scale (a feature's ``H_scale`` equals its own
    residual, perfectly correlated with the innovation).  In a Monte Carlo of the first
    update on ``paper-loop`` this drove the along-track velocity 40 % too low and the
    posterior NEES to about 200.  Dividing by ``s`` (degree 1) makes the residual exactly
    invariant to the scale, so ``H`` has the true null direction for any data; the rows are
    otherwise only rescaled, which the Kalman update ignores (MATH.md §6.4 item 4).
    """

    def wrapped(positions: ArrayLike, rotations: ArrayLike, points: ArrayLike, **kw: Any) -> Array:
        _, c = camera_frames(positions, rotations, kw.get("R_cb"), kw.get("lever_arm"))
        return residual(positions, rotations, points, **kw) / baseline_scale(c[jnp.asarray(views)])

    return wrapped
