"""Step 3 of the triplet update (:mod:`jaxnav.update`): each feature's residual, Jacobians and
noise at its linearization point (MATH.md §9.1, §9.7, §6.6).

* :func:`raw_residual_fn`, :func:`residual_rows`: the residual of a method and its rows;
* :func:`sampson_points`: the Sampson (Gauss-Helmert) estimate of the noise-free image points;
* :func:`linearize_features`: ``r``, ``H1..H3``, ``D`` at the measured points, their Sampson
  correction, or the truth (the simulation reference);
* :func:`second_order_noise`, :func:`state_second_order_noise`: the second-order image-noise
  and state terms of the innovation covariance;
* :func:`retract_pose`: ``(p, C) ⊕ (δp, φ)`` in standard or right-invariant coordinates.

Pure functions of arrays; shapes and frames in each docstring.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxnav.constraints import epipolar_residual, residual_and_jacobians, threeview_residual, trifocal_residual
from jaxnav.constraints.analytic import full_jacobians, pose_jacobians, residual_and_pose_jacobians
from jaxnav.constraints.autodiff import residual_and_point_jacobian
from jaxnav.constraints.common import scale_normalized
from jaxnav.constraints.trifocal import row_basis
from jaxnav.iekf import lower_solve, small_cholesky
from jaxnav.rotations import so3_exp, so3_log
from jaxnav.smallmat import mm, mv, tmm
from jaxnav.types import Camera, FilterConfig


class TruthPoints(NamedTuple):
    """The reference linearization point of one triplet (``jacobians_at="truth"``): true IMU
    positions ``(3, 3)`` and ``C_b^n`` ``(3, 3, 3)`` at ``(t1, t2, t3)`` and the noise-free
    pixels ``(M, 3, 2)``."""

    p: Array
    C: Array
    uv: Array


def retract_pose(p: Array, C: Array, dp: Array, dphi: Array, invariant: bool) -> tuple[Array, Array]:
    """``(p, C) ⊕ (δp, φ)``: ``C ← Exp(φ) C``; ``p ← Exp(φ) p + δp′`` (invariant, MATH.md §9.6)
    or ``p ← p + δp`` (MATH.md §2.3)."""
    R = so3_exp(dphi)
    return (R @ p if invariant else p) + dp, R @ C


def pose_offset(p: Array, C: Array, p_to: Array, C_to: Array, invariant: bool) -> tuple[Array, Array]:
    """The ``(δp, φ)`` with ``retract_pose(p, C, δp, φ) = (p_to, C_to)`` (its inverse, ``⊖``):
    ``φ = Log(C_to Cᵀ)``; ``δp = p_to − Exp(φ) p`` (invariant) or ``p_to − p``."""
    dphi = so3_log(C_to @ C.T)
    return p_to - (so3_exp(dphi) @ p if invariant else p), dphi


# ---- residuals ---------------------------------------------------------------------------------


def raw_residual_fn(cfg: FilterConfig) -> Callable[..., Array]:
    """The residual of ``cfg.method`` before any row projection: trifocal with its four rows
    (MATH.md §6.2), three-view (§7), epipolar ``r_13`` (§8); scale-normalized on request
    (:func:`~jaxnav.constraints.common.scale_normalized`)."""
    f: Callable[..., Array]
    views: tuple[int, ...]
    if cfg.method == "trifocal":
        f, views = partial(trifocal_residual, rows=4), (0, 1, 2)
    elif cfg.method == "threeview":
        f, views = threeview_residual, (0, 1, 2)
    else:
        f, views = partial(epipolar_residual, views=(1, 3)), (0, 2)
    return scale_normalized(f, views) if cfg.normalize_scale else f


def residual_rows(cfg: FilterConfig) -> int:
    """Scalar rows per feature of ``cfg.method``: trifocal ``cfg.rows``, three-view 3, epipolar 1."""
    return {"trifocal": cfg.rows, "threeview": 3, "epipolar": 1}[cfg.method]


def _projects(cfg: FilterConfig) -> bool:
    """Whether each feature's rows are projected on a 3-dimensional row space (trifocal rows=3)."""
    return cfg.method == "trifocal" and cfg.rows == 3


def _project(Q: Array | None, *xs: Array) -> tuple[Array, ...]:
    """``Qᵀ x`` for every ``x (M, 4, ...)`` with ``Q (M, 4, 3)``; unchanged for ``Q = None``."""
    if Q is None:
        return xs
    return tuple(tmm(Q, x.reshape(*x.shape[:2], -1)).reshape(x.shape[0], 3, *x.shape[2:]) for x in xs)


def sampson_points(r: Array, D: Array, y: Array, sig: Array, mask: Array) -> Array:
    """First-order (Sampson) estimate of the noise-free image points (MATH.md §9.7, step 2):
    ``ŷ = ỹ − R_y Dᵀ (D R_y Dᵀ)⁻¹ r`` per feature.

    Args:
        r: ``(M, q)`` residuals at ``ỹ`` (``q`` independent rows: projected trifocal rows).
        D: ``(M, q, 6)`` their image Jacobians at ``ỹ``.
        y: ``(M, 3, 2)`` measured normalized coordinates ``ỹ``.
        sig: ``(6,)`` standard deviations of the six coordinates (normalized units).
        mask: ``(M,)`` valid features (the others are returned unchanged).
    """
    q = r.shape[-1]
    S = mm(D * (sig * sig), jnp.swapaxes(D, -1, -2))  # D R_y Dᵀ, R_y diagonal
    S = jnp.where(mask[:, None, None], 0.5 * (S + jnp.swapaxes(S, -1, -2)), jnp.eye(q, dtype=S.dtype))
    L = small_cholesky(S)  # S = L Lᵀ, so R_y Dᵀ S⁻¹ r = R_y (L⁻¹ D)ᵀ (L⁻¹ r)
    Dt = lower_solve(L, jnp.where(mask[:, None, None], D, 0.0))
    u = lower_solve(L, jnp.where(mask[:, None], r, 0.0)[..., None])[..., 0]
    dy = (sig * sig) * tmm(Dt, u[..., None])[..., 0]
    return jnp.where(mask[:, None, None], y - dy.reshape(y.shape), y)


class Features(NamedTuple):
    """Linearized features: ``r (M, rows)``, ``Hp (M, rows, 3, 6)`` the pose Jacobians
    ``[∂r/∂δp_k | ∂r/∂φ_k]`` of views t1, t2, t3 (standard coordinates, MATH.md §2.2; the
    velocity and bias columns of ``H_k`` are zero), ``D (M, rows, 6)``, and the image points
    ``y_lin (M, 3, 2)`` and IMU positions ``p_lin (3, 3)`` they were evaluated at."""

    r: Array
    Hp: Array
    D: Array
    y_lin: Array
    p_lin: Array

    @property
    def H(self) -> tuple[Array, Array, Array]:
        """``H1, H2, H3 (M, rows, 15)``: the Jacobians in all 15 error-state columns."""
        return full_jacobians(self.Hp)


def linearize_features(
    cfg: FilterConfig,
    cam: Camera,
    sig: Array,
    positions: Array,
    rotations: Array,
    y: Array,
    mask: Array,
    truth: TruthPoints | None = None,
) -> Features:
    """Residuals and Jacobians of every feature of one triplet at the poses
    ``positions (3, 3)``, ``rotations (3, 3, 3)`` (views t1, t2, t3), at the image points'
    linearization point of ``cfg.image_points`` (MATH.md §9.1, §9.7):

    * ``"measured"``: ``h``, ``H``, ``D`` at the measured points ``ỹ`` (MATH.md §9.1);
    * ``"sampson"``: at the Sampson-corrected points ``ŷ`` (:func:`sampson_points`), with the
      pseudo-residual ``r′ = h(ŷ) + D(ŷ)(ỹ − ŷ)``; the rows=3 projection is taken at ``ŷ``;
    * with ``truth`` (``cfg.jacobians_at="truth"``): ``H`` and ``D`` at the true poses and
      noise-free points, the residual ``h(x, ỹ)`` at the estimate, projected with the truth's
      row basis (the "ideal EKF" reference of Huang, Mourikis and Roumeliotis).

    ``y (M, 3, 2)`` normalized coordinates; ``sig (6,)`` their standard deviations.
    """
    fn = raw_residual_fn(cfg)
    kw: dict[str, Any] = dict(R_cb=cam.R_cb, lever_arm=cam.lever_arm)
    proj = _projects(cfg)
    jacobians = _jacobians_fn(cfg, cam)

    def basis(D: Array) -> Array | None:
        return jax.vmap(row_basis)(D) if proj else None

    if truth is not None:
        yt = jnp.stack([(truth.uv[..., 0] - cam.cx) / cam.fx, (truth.uv[..., 1] - cam.cy) / cam.fy], axis=-1)
        yt = jnp.where(mask[:, None, None], yt, 0.0)
        _, Hp, D = jacobians(truth.p, truth.C, yt, mask)
        Q = basis(D)
        r = jnp.where(mask[:, None], fn(positions, rotations, y, **kw), 0.0)
        r, Hp, D = _project(Q, r, Hp, D)
        return Features(r, Hp, D, yt, truth.p)
    y_lin = y
    if cfg.image_points == "sampson":
        if cfg.jacobians == "analytic":
            r0, _, D0 = jacobians(positions, rotations, y, mask)
        else:  # the image columns alone
            r0, D0 = residual_and_point_jacobian(fn, positions, rotations, y, mask=mask, **kw)
        # the Sampson step needs independent rows: the trifocal rows are projected for it
        # whatever cfg.rows is (four rows have a near-singular D R_y Dᵀ, MATH.md §6.6)
        r0, D0 = _project(jax.vmap(row_basis)(D0) if cfg.method == "trifocal" else None, r0, D0)
        y_lin = sampson_points(r0, D0, y, sig, mask)
    r, Hp, D = jacobians(positions, rotations, y_lin, mask)
    if cfg.image_points == "sampson":
        r = r + mv(D, (y - y_lin).reshape(y.shape[0], 6))
    r, Hp, D = _project(basis(D), r, Hp, D)
    return Features(r, Hp, D, y_lin, positions)


def _jacobians_fn(cfg: FilterConfig, cam: Camera) -> Callable[[Array, Array, Array, Array], tuple[Array, Array, Array]]:
    """``(positions, rotations, y, mask) -> (r, Hp, D)`` of the raw rows of
    :func:`raw_residual_fn` with ``cam``'s extrinsics (``Hp (M, q, 3, 6)`` as in
    :class:`Features`), in closed form or by autodiff (``cfg.jacobians``)."""
    kw: dict[str, Any] = dict(R_cb=cam.R_cb, lever_arm=cam.lever_arm)
    if cfg.jacobians == "analytic":
        method, normalize = cfg.method, cfg.normalize_scale
        return lambda p, C, y, m: residual_and_pose_jacobians(method, p, C, y, mask=m, normalize=normalize, **kw)
    fn = raw_residual_fn(cfg)

    def autodiff(p: Array, C: Array, y: Array, m: Array) -> tuple[Array, Array, Array]:
        r, H1, H2, H3, D = residual_and_jacobians(fn, p, C, y, mask=m, **kw)
        return r, pose_jacobians(H1, H2, H3), D

    return autodiff


def second_order_noise(
    cfg: FilterConfig, cam: Camera, positions: Array, rotations: Array, feats: Features, sig: Array
) -> Array:
    """Second-order image-noise term of the effective noise at ``feats.y_lin``, ``(M, rows, rows)``.

    ``h(y + v) ≈ h + D v + ½ vᵀ ∇²h v``; for Gaussian ``v ~ N(0, R_y)`` the quadratic part adds
    ``Cov(½ vᵀ A_a v, ½ vᵀ A_b v) = ½ tr(A_a R_y A_b R_y)`` to ``D R_y Dᵀ`` (``A_a`` the Hessian
    of row ``a``).  The trifocal rows are bilinear in the line pencils, and the row pairing two
    near-epipolar lines is second-order small (MATH.md §6.6): without this term its first-order
    noise ``D R_y Dᵀ`` nearly vanishes and the filter over-trusts it and diverges.  With rows=3
    the Hessians are projected with the same (constant) basis as the rows.
    """
    fn = raw_residual_fn(cfg)

    def hess(yy: Array) -> Array:
        f = lambda z: fn(positions, rotations, z.reshape(1, 3, 2), R_cb=cam.R_cb, lever_arm=cam.lever_arm)[0]  # noqa: E731
        return jax.hessian(f)(yy.reshape(6))  # (raw rows, 6, 6)

    A = jax.vmap(hess)(feats.y_lin)
    if _projects(cfg):
        kw = dict(R_cb=cam.R_cb, lever_arm=cam.lever_arm)
        D4 = residual_and_point_jacobian(fn, positions, rotations, feats.y_lin, **kw)[1]
        A = _project(jax.vmap(row_basis)(D4), A)[0]
    AR = A * (sig * sig)[None, None, None, :]  # A_a R_y (R_y diagonal)
    return 0.5 * jnp.einsum("faij,fbji->fab", AR, AR)


def state_second_order_noise(
    cfg: FilterConfig,
    cam: Camera,
    positions: Array,
    rotations: Array,
    y_lin: Array,
    P_pose: Array,
    invariant: bool,
) -> Array:
    """Second-order *state* term of the innovation covariance, ``(M, rows, rows)``: the
    Gaussian second-order filter's ``½ tr(A_a P A_b P)`` with ``A_a`` the Hessian of row ``a``
    with respect to the 18 pose errors ``(δp, φ)`` of views t1, t2, t3 (in the update's error
    coordinates) and ``P_pose (18, 18)`` their prior covariance (same order)."""
    fn = raw_residual_fn(cfg)
    kw = dict(R_cb=cam.R_cb, lever_arm=cam.lever_arm)

    def one(yy: Array) -> Array:
        def f(delta: Array) -> Array:
            d = delta.reshape(3, 6)
            pos, rot = jax.vmap(partial(retract_pose, invariant=invariant))(positions, rotations, d[:, :3], d[:, 3:])
            return fn(pos, rot, yy[None], **kw)[0]

        z = jnp.zeros(18, dtype=positions.dtype)
        A = jax.jacfwd(jax.jacfwd(f))(z)  # (raw rows, 18, 18)
        if _projects(cfg):
            D4 = jax.jacfwd(lambda q: fn(positions, rotations, q.reshape(1, 3, 2), **kw)[0])(yy.reshape(6))
            A = jnp.einsum("ab,aij->bij", row_basis(D4), A)
        AP = A @ P_pose
        return 0.5 * jnp.einsum("aij,bji->ab", AP, AP)

    return jax.vmap(one)(y_lin)


__all__ = [
    "TruthPoints",
    "Features",
    "linearize_features",
    "pose_offset",
    "raw_residual_fn",
    "residual_rows",
    "retract_pose",
    "sampson_points",
    "second_order_noise",
    "state_second_order_noise",
]
