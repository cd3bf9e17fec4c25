"""Residuals and their state and image Jacobians in closed form, as the filter's update uses
them (MATH.md §11 for the trifocal rows, §7.2 for the three-view rows, §8 for the epipolar
row; issue 15: run time).

:func:`residual_and_pose_jacobians` returns what
:func:`jaxnav.constraints.autodiff.residual_and_jacobians` returns for the same residual,
``(r, H1, H2, H3, D)``, in the nonzero ``δp`` and ``φ`` columns of each ``H_k``
(:func:`full_jacobians` gives all 15), from the gradients of each row with respect to the geometric vectors
(line-of-sight vectors, plane normals, camera centres) chained through the perturbation
model of MATH.md §11.2 (``p_k ← p_k + δp_k``, ``C_k ← Exp(φ_k) C_k``) and, on request, through
the scale normalization (:func:`jaxnav.constraints.common.scale_normalized`).  They agree
with automatic differentiation to rounding (``tests/test_analytic.py``); one feature costs a
few hundred flops instead of the several passes of ``jax.jacrev`` through the residual.
:mod:`jaxnav.constraints.jacobians` gives the 15-column forms the constraint tests check
against autodiff and finite differences.

Each method's rows come as :class:`Partials` of one feature: the residual ``h (q,)``, the
gradient with respect to the three camera centres ``G_c (q, 3, 3)``, the attitude gradient
of the rotated vectors alone ``G_R (q, 3, 3)`` (``Σ v × ∂h/∂v`` over the vectors ``v = R_k u``
of view ``k``), and ``D (q, 6)``.  Then ``∂h/∂δp_k = G_c[:, k]`` and
``∂h/∂φ_k = G_R[:, k] + (C_k ℓ^b) × G_c[:, k]`` (MATH.md §11.3; the centre
``c_k = p_k + C_k ℓ^b`` moves with the attitude through the lever arm).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.common import baseline_scale, homogeneous
from jaxnav.smallmat import mm, mv
from jaxnav.types import IDX_P, IDX_PHI

#: the methods with closed-form Jacobians here, and the views their scale normalization uses
NORMALIZED_VIEWS = {"trifocal": (0, 1, 2), "threeview": (0, 1, 2), "epipolar": (0, 2)}


class Partials(NamedTuple):
    """One feature's rows and their gradients (module docstring): ``h (q,)``,
    ``G_c (q, 3, 3)`` and ``G_R (q, 3, 3)`` (row, view, n-frame vector), ``D (q, 6)``."""

    h: Array
    G_c: Array
    G_R: Array
    D: Array


def _dot(a: Array, b: Array) -> Array:
    """``Σ_i a_i b_i`` over the last axis of length 3, written out (elementwise, so XLA fuses it)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _lines(x: Array) -> Array:
    """The axis-parallel lines ``(1, 0, −x)``, ``(0, 1, −y)`` through ``x = (x, y, 1)``, ``(2, 3)``."""
    one, zero = jnp.ones_like(x[0]), jnp.zeros_like(x[0])
    return jnp.stack([jnp.stack([one, zero, -x[0]]), jnp.stack([zero, one, -x[1]])])


def trifocal_partials(R: Array, c: Array, y: Array) -> Partials:
    """The four rows ``h_ab`` of MATH.md §6.2 (``(a, b) = (1,1), (1,2), (2,1), (2,2)``) with the
    gradients of §11.1 and the image rows of §11.4.  ``R (3, 3, 3)`` camera-to-n rotations,
    ``c (3, 3)`` camera centres, ``y (3, 2)`` normalized coordinates."""
    xh = homogeneous(y)
    d = mv(R[0], xh[0])
    m = mv(R[1][None], _lines(xh[1]))  # (2, 3): m_a = R2 l'_a
    n = mv(R[2][None], _lines(xh[2]))  # (2, 3): n_b = R3 l''_b
    b12, b13 = c[0] - c[1], c[0] - c[2]
    md, mb, nd, nb = _dot(m, d), _dot(m, b12), _dot(n, d), _dot(n, b13)  # (2,) each
    h = (md[:, None] * nb[None, :] - mb[:, None] * nd[None, :]).reshape(4)
    # gradients per row (a, b), (2, 2, 3) each, flattened to the row order
    g_d = nb[None, :, None] * m[:, None, :] - mb[:, None, None] * n[None, :, :]
    g_m = nb[None, :, None] * d - nd[None, :, None] * b12
    g_n = md[:, None, None] * b13 - mb[:, None, None] * d
    g_b12 = -nd[None, :, None] * m[:, None, :]
    g_b13 = md[:, None, None] * n[None, :, :]
    g_d, g_m, g_n, g_b12, g_b13 = (jnp.broadcast_to(g, (2, 2, 3)).reshape(4, 3) for g in (g_d, g_m, g_n, g_b12, g_b13))
    G_c = jnp.stack([g_b12 + g_b13, -g_b12, -g_b13], axis=1)
    m_row = jnp.repeat(m, 2, axis=0)  # m_a of row (a, b)
    n_row = jnp.tile(n, (2, 1))  # n_b of row (a, b)
    G_R = jnp.stack([jnp.cross(d, g_d), jnp.cross(m_row, g_m), jnp.cross(n_row, g_n)], axis=1)
    # image rows: ∂d/∂(x1, y1) = R1[:, :2]; ∂m_a/∂x2 or ∂y2 = −R2[:, 2] (a = 1 or 2); same for n_b
    a_is = jnp.asarray([0.0, 0.0, 1.0, 1.0], dtype=d.dtype)  # a = 2
    b_is = jnp.asarray([0.0, 1.0, 0.0, 1.0], dtype=d.dtype)  # b = 2
    Dm = -_dot(g_m, R[1][:, 2])
    Dn = -_dot(g_n, R[2][:, 2])
    D1 = jnp.stack([_dot(g_d, R[0][:, 0]), _dot(g_d, R[0][:, 1])], axis=1)
    D = jnp.concatenate([D1, jnp.stack([(1 - a_is) * Dm, a_is * Dm, (1 - b_is) * Dn, b_is * Dn], axis=1)], axis=1)
    return Partials(h, G_c, G_R, D)


def threeview_partials(R: Array, c: Array, y: Array) -> Partials:
    """Indelman's rows ``(r_tv, r_23, r_12)`` (MATH.md §7.2) with their gradients; arguments
    as :func:`trifocal_partials`."""
    q = mv(R, homogeneous(y))
    q1, q2, q3 = q[0], q[1], q[2]
    T12, T23 = c[1] - c[0], c[2] - c[1]
    T13 = T12 + T23
    x12, x23 = jnp.cross(q1, q2), jnp.cross(q2, q3)
    h = jnp.stack([_dot(x12, jnp.cross(q3, T23)) - _dot(x23, jnp.cross(q1, T12)), _dot(x23, T23), _dot(x12, T12)])
    z = jnp.zeros(3, dtype=q.dtype)
    q12, q13, q23 = _dot(q1, q2), _dot(q1, q3), _dot(q2, q3)
    tv_q = jnp.stack([
        _dot(q2, T13) * q3 - q23 * T23 - _dot(q3, T12) * q2,
        q13 * T13 - _dot(q1, T23) * q3 - _dot(q3, T12) * q1,
        _dot(q2, T13) * q1 - _dot(q1, T23) * q2 - q12 * T12,
    ])  # fmt: skip
    tv_T12 = q13 * q2 - q12 * q3
    tv_T23 = q13 * q2 - q23 * q1
    g_q = jnp.stack([tv_q, jnp.stack([z, jnp.cross(q3, T23), jnp.cross(T23, q2)]),
                     jnp.stack([jnp.cross(q2, T12), jnp.cross(T12, q1), z])])  # fmt: skip
    gT12 = jnp.stack([tv_T12, z, x12])
    gT23 = jnp.stack([tv_T23, x23, z])
    G_c = jnp.stack([-gT12, gT12 - gT23, gT23], axis=1)
    return Partials(h, G_c, jnp.cross(q[None], g_q), _los_image_rows(g_q, R))


def epipolar_partials(R: Array, c: Array, y: Array, views: tuple[int, int] = (1, 3)) -> Partials:
    """``r = (q_j × q_k)ᵀ (c_k − c_j)`` of 1-based ``views (j, k)`` (MATH.md §8) with its
    gradients, ``q = 1`` row; arguments as :func:`trifocal_partials`."""
    q = mv(R, homogeneous(y))
    j, k = views[0] - 1, views[1] - 1
    base = c[k] - c[j]
    gb = jnp.cross(q[j], q[k])
    g_q = jnp.zeros((1, 3, 3), dtype=q.dtype).at[0, j].set(jnp.cross(q[k], base)).at[0, k].set(jnp.cross(base, q[j]))
    G_c = jnp.zeros((1, 3, 3), dtype=q.dtype).at[0, k].set(gb).at[0, j].set(-gb)
    return Partials(_dot(gb, base)[None], G_c, jnp.cross(q[None], g_q), _los_image_rows(g_q, R))


def _los_image_rows(g_q: Array, R: Array) -> Array:
    """``D (q, 6)`` from line-of-sight gradients ``g_q (q, 3, 3)``: ``∂q_k/∂(x_k, y_k) = R_k[:, :2]``."""
    return jnp.stack([_dot(g_q, R[None, :, :, 0]), _dot(g_q, R[None, :, :, 1])], axis=-1).reshape(g_q.shape[0], 6)


def normalize_partials(f: Partials, c: Array, views: tuple[int, ...], floor: float = 1e-9) -> Partials:
    """The partials of ``h / s`` with ``s`` the baseline scale of the centres ``c[views]``
    (:func:`jaxnav.constraints.common.baseline_scale`, floored at ``floor`` m, where its
    gradient is zero): ``∂(h/s) = ∂h / s − h ∂s / s²``; ``s`` depends on the centres only."""
    cv = jnp.stack([c[k] for k in views])  # (K, 3), static picks
    s = baseline_scale(cv, floor)
    g = jnp.where(s > floor, 1.0, 0.0) * (cv[1:] - cv[:1]) / s  # ∂s/∂c of views[1:]
    by_view = {views[0]: -jnp.sum(g, axis=0), **{k: g[i] for i, k in enumerate(views[1:])}}
    grad_s = jnp.stack([by_view.get(k, jnp.zeros(3, dtype=c.dtype)) for k in range(3)])
    G_c = f.G_c / s - f.h[:, None, None] * grad_s[None] / (s * s)
    return Partials(f.h / s, G_c, f.G_R / s, f.D / s)


PARTIALS = {"trifocal": trifocal_partials, "threeview": threeview_partials, "epipolar": epipolar_partials}


def residual_and_pose_jacobians(
    method: str,
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    normalize: bool = False,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array]:
    """``(r (N, q), Hp (N, q, 3, 6), D (N, q, 6))`` of ``method`` in closed form: the trifocal
    rows (all four, MATH.md §6.2), the three-view rows or the epipolar row ``r_13`` (views 1
    and 3, as the filter uses it), divided by the baseline scale when ``normalize``.

    ``Hp[:, :, k] = [∂r/∂δp_k | ∂r/∂φ_k]``: the nonzero columns of ``H_k`` (MATH.md §11.3).
    ``positions (3, 3)``, ``rotations (3, 3, 3)`` (``C_b^n`` at t1, t2, t3), ``points (N, 3, 2)``
    normalized; masked features are zero in every output.
    """
    views = NORMALIZED_VIEWS[method] if normalize else None
    return partials_jacobians(PARTIALS[method], positions, rotations, points, mask=mask, normalize_views=views,
                              R_cb=R_cb, lever_arm=lever_arm)  # fmt: skip


def partials_jacobians(
    partials: Callable[[Array, Array, Array], Partials],
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    normalize_views: tuple[int, ...] | None = None,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array]:
    """:func:`residual_and_pose_jacobians` for any per-feature ``partials(R, c, y)`` (one of
    :data:`PARTIALS`, or :func:`epipolar_partials` of other views), divided by the baseline
    scale of the centres ``normalize_views`` (``None``: raw rows)."""
    p = jnp.asarray(positions)
    C = jnp.asarray(rotations)
    Rcb = jnp.eye(3, dtype=C.dtype) if R_cb is None else jnp.asarray(R_cb, dtype=C.dtype)
    lever = jnp.zeros(3, dtype=C.dtype) if lever_arm is None else jnp.asarray(lever_arm, dtype=C.dtype)
    R = mm(C, Rcb[None])  # camera-to-n rotations and centres (MATH.md §1.2)
    Cl = mv(C, lever[None])  # (3, 3): the rotated lever arms
    c = p + Cl

    def one(y: Array) -> tuple[Array, Array, Array]:
        f = partials(R, c, y)
        if normalize_views is not None:
            f = normalize_partials(f, c, normalize_views)
        H_phi = f.G_R + jnp.cross(Cl[None], f.G_c)  # (q, 3, 3)
        return f.h, jnp.concatenate([f.G_c, H_phi], axis=-1), f.D

    r, Hp, D = jax.vmap(one)(jnp.asarray(points))
    if mask is not None:
        m = jnp.asarray(mask)
        r = jnp.where(m[:, None], r, 0.0)
        Hp = jnp.where(m[:, None, None, None], Hp, 0.0)
        D = jnp.where(m[:, None, None], D, 0.0)
    return r, Hp, D


def full_jacobians(Hp: Array) -> tuple[Array, Array, Array]:
    """``H1, H2, H3 (..., 15)`` (MATH.md §2.2 columns) from pose Jacobians ``Hp (..., 3, 6)``."""
    z3 = jnp.zeros((*Hp.shape[:-1], 3), dtype=Hp.dtype)
    H = jnp.concatenate([Hp[..., :3], z3, Hp[..., 3:], z3, z3], axis=-1)  # [δp, δv, φ, δb_a, δb_g]
    return H[..., 0, :], H[..., 1, :], H[..., 2, :]


def pose_jacobians(H1: Array, H2: Array, H3: Array) -> Array:
    """``Hp (..., 3, 6)`` from ``H1, H2, H3 (..., 15)``: their ``δp`` and ``φ`` columns."""
    return jnp.stack([jnp.concatenate([H[..., IDX_P], H[..., IDX_PHI]], axis=-1) for H in (H1, H2, H3)], axis=-2)


__all__ = [
    "NORMALIZED_VIEWS",
    "PARTIALS",
    "Partials",
    "epipolar_partials",
    "full_jacobians",
    "normalize_partials",
    "partials_jacobians",
    "pose_jacobians",
    "residual_and_pose_jacobians",
    "threeview_partials",
    "trifocal_partials",
]
