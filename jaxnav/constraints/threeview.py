"""Indelman's three-view constraints (MATH.md §7.1-7.2), navigation-frame form.

For one landmark seen at t1, t2, t3 with LOS vectors ``q_k = R_k x̄_k`` and translations
``T12 = c2 − c1``, ``T23 = c3 − c2``::

    r_tv = (q1 × q2)ᵀ [q3]_× T23 − (q2 × q3)ᵀ [q1]_× T12     (scale: |T23| vs |T12|)
    r_23 = (q2 × q3)ᵀ T23                                      (epipolar 2-3)
    r_12 = (q1 × q2)ᵀ T12                                      (epipolar 1-2)

Row order per triplet: ``(r_tv, r_23, r_12)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.common import camera_frames, homogeneous, los_vectors


def threeview_rows(q: Array, c: Array) -> Array:
    """``(r_tv, r_23, r_12)`` from LOS vectors ``q (3, 3)`` and camera centres ``c (3, 3)``."""
    T12 = c[1] - c[0]
    T23 = c[2] - c[1]
    q1, q2, q3 = q[0], q[1], q[2]
    r_tv = jnp.dot(jnp.cross(q1, q2), jnp.cross(q3, T23)) - jnp.dot(jnp.cross(q2, q3), jnp.cross(q1, T12))
    r_23 = jnp.dot(jnp.cross(q2, q3), T23)
    r_12 = jnp.dot(jnp.cross(q1, q2), T12)
    return jnp.stack([r_tv, r_23, r_12])


def threeview_feature(
    positions: ArrayLike,
    rotations: ArrayLike,
    y: ArrayLike,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> Array:
    """The three rows of one triplet ``y (3, 2)``, ``(3,)``."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    return threeview_rows(los_vectors(R, jnp.asarray(y)), c)


def threeview_residual(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> Array:
    """Three-view constraints of N triplets ("triplets only" variant, MATH.md §7.2).

    Args and conventions as :func:`jaxnav.trifocal_residual`: ``positions (3, 3)``,
    ``rotations (3, 3, 3)`` (``C_b^n``), ``points (N, 3, 2)`` normalized.

    Returns:
        ``(N, 3)`` rows ``(r_tv, r_23, r_12)``.
    """
    return jax.vmap(lambda y: threeview_feature(positions, rotations, y, R_cb, lever_arm))(jnp.asarray(points))


def threeview_residual_with_pairs(
    positions: ArrayLike,
    rotations: ArrayLike,
    triplets: ArrayLike,
    pairs12: ArrayLike,
    pairs23: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> Array:
    """Indelman's "all pairs" variant (MATH.md §7.2): ``z = [U; F; 0] T23 − [W; 0; G] T12``.

    Args:
        triplets: ``(N123, 3, 2)`` points seen in all three views.
        pairs12: ``(N12, 2, 2)`` points matched between views 1 and 2 (triplets included).
        pairs23: ``(N23, 2, 2)`` points matched between views 2 and 3 (triplets included).

    Returns:
        ``(N123 + N23 + N12,)``: the ``r_tv`` rows of the triplets, then ``r_23`` of every
        2-3 pair, then ``r_12`` of every 1-2 pair.  An image point can appear in several
        rows, so ``D R Dᵀ`` of this stack is not block-diagonal.
    """
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    T12, T23 = c[1] - c[0], c[2] - c[1]

    def tv(y: Array) -> Array:
        return threeview_rows(los_vectors(R, y), c)[0]

    def r23(y: Array) -> Array:
        q = jnp.einsum("kij,kj->ki", R[1:], homogeneous(y))
        return jnp.dot(jnp.cross(q[0], q[1]), T23)

    def r12(y: Array) -> Array:
        q = jnp.einsum("kij,kj->ki", R[:2], homogeneous(y))
        return jnp.dot(jnp.cross(q[0], q[1]), T12)

    return jnp.concatenate(
        [
            jax.vmap(tv)(jnp.asarray(triplets)),
            jax.vmap(r23)(jnp.asarray(pairs23)),
            jax.vmap(r12)(jnp.asarray(pairs12)),
        ]
    )
