"""Analytic Jacobians of the residuals (MATH.md §11 for the trifocal rows, §7.2 for the
three-view rows, §8 for the epipolar row) in all 15 error-state columns of each view: the
closed forms of :mod:`jaxnav.constraints.analytic` (what the filter uses), for the tests
that check them against autodiff (:mod:`jaxnav.constraints.autodiff`) and finite
differences.  All return ``(H1, H2, H3, D)`` with shapes ``(N, rows, 15)`` and
``(N, rows, 6)``, the trifocal ones for the four unprojected rows (``rows=4``).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.analytic import (
    Partials,
    epipolar_partials,
    full_jacobians,
    partials_jacobians,
    threeview_partials,
    trifocal_partials,
)


def _jacobians(
    partials: Callable[[Array, Array, Array], Partials],
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    R_cb: ArrayLike | None,
    lever_arm: ArrayLike | None,
) -> tuple[Array, Array, Array, Array]:
    _, Hp, D = partials_jacobians(partials, positions, rotations, points, R_cb=R_cb, lever_arm=lever_arm)
    return (*full_jacobians(Hp), D)


def trifocal_jacobians_analytic(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array, Array]:
    """MATH.md §11.1-11.4 for the four rows ``h_ab`` of each feature."""
    return _jacobians(trifocal_partials, positions, rotations, points, R_cb, lever_arm)


def threeview_jacobians_analytic(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array, Array]:
    """MATH.md §7.2 gradients, chained through ``∂q_k/∂φ_k = −[q_k]_×`` and the lever arm."""
    return _jacobians(threeview_partials, positions, rotations, points, R_cb, lever_arm)


def epipolar_jacobians_analytic(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
    views: tuple[int, int] = (2, 3),
) -> tuple[Array, Array, Array, Array]:
    """MATH.md §8: ``r = (q_j × q_k)ᵀ b``, ``b = c_k − c_j``; ``∂r/∂q_j = (q_k × b)ᵀ``,
    ``∂r/∂q_k = (b × q_j)ᵀ``, ``∂r/∂b = (q_j × q_k)ᵀ``."""
    return _jacobians(partial(epipolar_partials, views=views), positions, rotations, points, R_cb, lever_arm)
