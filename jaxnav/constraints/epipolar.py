"""The two-view epipolar constraint (MATH.md §8): ``r = (q_j × q_k)ᵀ (c_k − c_j)``.

It is homogeneous in the baseline, so motion along it (the scale) is unobservable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.common import camera_frames, los_vectors


def epipolar_feature(
    positions: ArrayLike,
    rotations: ArrayLike,
    y: ArrayLike,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
    views: tuple[int, int] = (1, 2),
) -> Array:
    """Epipolar residual of one feature ``y (3, 2)`` between 1-based ``views (j, k)``, ``(1,)``."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    q = los_vectors(R, jnp.asarray(y))
    j, k = views[0] - 1, views[1] - 1
    return jnp.dot(jnp.cross(q[j], q[k]), c[k] - c[j])[None]


def epipolar_residual(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
    views: tuple[int, int] = (2, 3),
) -> Array:
    """Two-view epipolar constraints of N features (MATH.md §8).

    Same argument conventions as :func:`jaxnav.trifocal_residual` (``positions (3, 3)``,
    ``rotations (3, 3, 3)``, ``points (N, 3, 2)``); only the two ``views`` (1-based, default
    ``(2, 3)``) enter.  Returns ``(N, 1)``.
    """
    if len(views) != 2 or not all(v in (1, 2, 3) for v in views) or views[0] == views[1]:
        raise ValueError(f"views must be two different indices in 1..3, got {views}")
    f = lambda y: epipolar_feature(positions, rotations, y, R_cb, lever_arm, views)  # noqa: E731
    return jax.vmap(f)(jnp.asarray(points))
