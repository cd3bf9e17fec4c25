"""State and image Jacobians of any per-feature residual by automatic differentiation
(MATH.md §9.1, §11.5).

A feature has at most four residual rows and 24 inputs (18 pose errors, 6 image
coordinates).  Forward mode (``jax.jacfwd``, one pushforward per input) pushes the pose
directions through the pose-only part of the residual (camera frames, baselines) once for
all the features of a call; reverse mode (``jax.jacrev``, one pullback per row) pulls every
row back through it per feature but needs only four passes.  So :func:`residual_and_jacobians`
takes reverse mode for a single feature (the update linearizes each feature at its own
point under ``vmap``, MATH.md §9.8) and forward mode for many features at one point; the two
agree to rounding.

The state perturbation is that of MATH.md §2.2 / §11.2: ``p_k = p̂_k + δp_k`` and
``C_k = Exp(φ_k) Ĉ_k`` at each of the three image times, so the rows of ``H_k`` are the
derivatives w.r.t. the 15-element error state at ``t_k`` (zero in the velocity and bias
columns).  ``D`` is the derivative w.r.t. the six image coordinates ``(x1, y1, x2, y2, x3, y3)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.rotations import so3_exp
from jaxnav.types import IDX_P, IDX_PHI


def residual_and_jacobians(
    residual: Callable[..., Array],
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    reverse: bool | None = None,
    **kw: Any,
) -> tuple[Array, Array, Array, Array, Array]:
    """``(r, H1, H2, H3, D)`` in one autodiff pass (the residual is its primal).

    Shapes: ``r (N, rows)``, ``H_k (N, rows, 15)``, ``D (N, rows, 6)``; masked features are
    zero in every output.  ``reverse``: reverse mode (``None``: when ``N = 1``, see the module
    docstring).  See :func:`measurement_jacobians` for the other arguments.
    """
    p = jnp.asarray(positions)
    C = jnp.asarray(rotations)
    pts = jnp.asarray(points)
    jac = jax.jacrev if (pts.shape[0] == 1 if reverse is None else reverse) else jax.jacfwd

    def one(y: Array) -> tuple[Array, Array, Array, Array, Array]:
        def f(delta: Array, yy: Array) -> tuple[Array, Array]:
            r = residual(p + delta[:, :3], so3_exp(delta[:, 3:]) @ C, yy[None], **kw)[0]
            return r, r

        (Jd, Jy), r = jac(f, argnums=(0, 1), has_aux=True)(jnp.zeros((3, 6), dtype=p.dtype), y)
        rows = Jd.shape[0]
        H = jnp.zeros((rows, 3, 15), dtype=p.dtype)
        H = H.at[..., IDX_P].set(Jd[..., :3]).at[..., IDX_PHI].set(Jd[..., 3:])
        return r, H[:, 0], H[:, 1], H[:, 2], Jy.reshape(rows, 6)

    r, H1, H2, H3, D = jax.vmap(one)(pts)
    if mask is not None:
        m = jnp.asarray(mask)
        r = jnp.where(m[:, None], r, 0.0)
        H1, H2, H3, D = (jnp.where(m[:, None, None], x, 0.0) for x in (H1, H2, H3, D))
    return r, H1, H2, H3, D


def residual_and_point_jacobian(
    residual: Callable[..., Array],
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    **kw: Any,
) -> tuple[Array, Array]:
    """``(r, D)``: residuals ``(N, rows)`` and image Jacobians ``(N, rows, 6)`` only (the six
    image columns, not the 18 pose columns), e.g. for the Sampson point (MATH.md §9.7).
    Arguments as in :func:`measurement_jacobians`."""
    p = jnp.asarray(positions)
    C = jnp.asarray(rotations)

    def one(y: Array) -> tuple[Array, Array]:
        def f(yy: Array) -> tuple[Array, Array]:
            r = residual(p, C, yy[None], **kw)[0]
            return r, r

        Jy, r = jax.jacrev(f, has_aux=True)(y)
        return r, Jy.reshape(r.shape[0], 6)

    r, D = jax.vmap(one)(jnp.asarray(points))
    if mask is not None:
        m = jnp.asarray(mask)
        r = jnp.where(m[:, None], r, 0.0)
        D = jnp.where(m[:, None, None], D, 0.0)
    return r, D


def measurement_jacobians(
    residual: Callable[..., Array],
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    **kw: Any,
) -> tuple[Array, Array, Array, Array]:
    """``(H1, H2, H3, D)`` of ``residual`` for each of N features, by automatic differentiation
    (forward mode for ``N > 1``, reverse mode for one feature: the module docstring; ``reverse=``
    chooses, as in :func:`residual_and_jacobians`).

    Args:
        residual: a function ``residual(positions, rotations, points (N, 3, 2), **kw) -> (N, rows)``
            whose rows for a feature depend only on that feature (``trifocal_residual``,
            ``threeview_residual``, ``epipolar_residual``).
        positions: ``(3, 3)`` IMU positions in n at t1, t2, t3.
        rotations: ``(3, 3, 3)`` ``C_b^n`` at those times.
        points: ``(N, 3, 2)`` image coordinates.
        mask: optional ``(N,)`` validity; Jacobians of invalid features are zero (the inputs
            of masked slots are still evaluated, so keep them finite, e.g. zeros).
        **kw: passed to ``residual`` (``R_cb``, ``lever_arm``, ``rows``, ``K``, ...).

    Returns:
        ``H1, H2, H3`` of shape ``(N, rows, 15)`` and ``D`` of shape ``(N, rows, 6)``.
    """
    return residual_and_jacobians(residual, positions, rotations, points, mask=mask, **kw)[1:]
