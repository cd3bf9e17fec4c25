"""The trifocal tensor and its constraints in the navigation frame (MATH.md §5-6).

Index convention (HZ): ``T[i, j, k]`` with ``i`` for view 1, ``j`` for view 2, ``k`` for
view 3; ``T[i] = a_i b_4ᵀ − a_4 b_iᵀ`` for canonical cameras ``P1 = [I | 0]``,
``P2 = [A | a_4]``, ``P3 = [B | b_4]``.  Points are homogeneous ``(..., 3)`` with last
coordinate 1 unless stated; image coordinates of features are ``(N, 3, 2)``: feature, view,
(x, y).

The navigation-frame residual (MATH.md §6.2) of one feature, for the axis-parallel lines
``l'_a = e_a − x'^a e_3`` through ``x'`` and ``l''_b = e_b − x''^b e_3`` through ``x''``::

    h_ab = (m_aᵀ d)(n_bᵀ β13) − (m_aᵀ β12)(n_bᵀ d),     a, b ∈ {1, 2}
    d = R1 x̄1,  m_a = R2 l'_a,  n_b = R3 l''_b,  β12 = c1 − c2,  β13 = c1 − c3

ordered ``(a, b) = (1,1), (1,2), (2,1), (2,2)``.  With ``rows=3`` (default) each feature's
four rows are projected on the three left singular vectors of its 4×6 image Jacobian
(MATH.md §6.6; the fourth direction is degenerate at the truth).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.common import camera_frames, homogeneous
from jaxnav.rotations import skew

# ---------------------------------------------------------------------------------------
# The tensor (MATH.md §5.1, §6.1)
# ---------------------------------------------------------------------------------------


def trifocal_tensor_canonical(A: ArrayLike, a4: ArrayLike, B: ArrayLike, b4: ArrayLike) -> Array:
    """``T[i] = a_i b4ᵀ − a4 b_iᵀ`` for ``P2 = [A | a4]``, ``P3 = [B | b4]`` (MATH.md §5.1); ``(3, 3, 3)``."""
    A, a4, B, b4 = (jnp.asarray(x) for x in (A, a4, B, b4))
    return jnp.einsum("ji,k->ijk", A, b4) - jnp.einsum("j,ki->ijk", a4, B)


def trifocal_tensor(P1: ArrayLike, P2: ArrayLike, P3: ArrayLike) -> Array:
    """Trifocal tensor of three general 3×4 cameras by the determinant formula (MATH.md §5.1).

    ``T[i, j, k] = (−1)^i det([P1 without row i; row j of P2; row k of P3])`` (0-based ``i``).
    For ``P1 = [I | 0]`` it equals ``a_i b4ᵀ − a4 b_iᵀ``; it is unchanged when every camera
    is multiplied on the right by the same rigid 4×4 transform.  Returns ``(3, 3, 3)``.
    """
    P1, P2, P3 = (jnp.asarray(x) for x in (P1, P2, P3))
    keep = jnp.array([[1, 2], [0, 2], [0, 1]])
    sign = jnp.array([1.0, -1.0, 1.0], dtype=P1.dtype)

    def entry(i: Array, j: Array, k: Array) -> Array:
        m = jnp.concatenate([P1[keep[i]], P2[j][None], P3[k][None]], axis=0)
        return sign[i] * jnp.linalg.det(m)

    idx = jnp.arange(3)
    f = jax.vmap(jax.vmap(jax.vmap(entry, (None, None, 0)), (None, 0, None)), (0, None, None))
    return f(idx, idx, idx)


def relative_cameras(
    positions: ArrayLike, rotations: ArrayLike, R_cb: ArrayLike | None = None, lever_arm: ArrayLike | None = None
) -> tuple[Array, Array, Array, Array]:
    """``(A, a4, B, b4)`` of the cameras at t2, t3 relative to camera 1 (MATH.md §6.1).

    ``A = R2ᵀ R1``, ``a4 = R2ᵀ (c1 − c2)``, ``B = R3ᵀ R1``, ``b4 = R3ᵀ (c1 − c3)``.
    """
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    return R[1].T @ R[0], R[1].T @ (c[0] - c[1]), R[2].T @ R[0], R[2].T @ (c[0] - c[2])


def navigation_cameras(
    positions: ArrayLike, rotations: ArrayLike, R_cb: ArrayLike | None = None, lever_arm: ArrayLike | None = None
) -> Array:
    """Normalized cameras ``P_k = [R_kᵀ | −R_kᵀ c_k]`` in n, ``(3, 3, 4)`` (MATH.md §1.3)."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    Rt = jnp.swapaxes(R, -1, -2)
    return jnp.concatenate([Rt, -jnp.einsum("kij,kj->ki", Rt, c)[..., None]], axis=-1)


def tensor_from_poses(
    positions: ArrayLike, rotations: ArrayLike, R_cb: ArrayLike | None = None, lever_arm: ArrayLike | None = None
) -> Array:
    """The tensor of the three camera poses, view 1 canonical (MATH.md §6.1), ``(3, 3, 3)``."""
    return trifocal_tensor_canonical(*relative_cameras(positions, rotations, R_cb, lever_arm))


# ---------------------------------------------------------------------------------------
# Incidence relations (MATH.md §5.2, §5.3)
# ---------------------------------------------------------------------------------------


def contract_point(T: ArrayLike, x1: ArrayLike) -> Array:
    """``M = Σ_i x^i T_i``, ``(..., 3, 3)`` for ``x1 (..., 3)``."""
    return jnp.einsum("...i,ijk->...jk", jnp.asarray(x1), jnp.asarray(T))


def axis_lines(x: ArrayLike) -> Array:
    """The two image lines through ``x = (x, y, 1)`` parallel to the image axes, ``(..., 2, 3)``:
    ``(1, 0, −x)`` (vertical) and ``(0, 1, −y)`` (horizontal), MATH.md §5.3."""
    x = jnp.asarray(x)
    one = jnp.ones_like(x[..., 0])
    zero = jnp.zeros_like(one)
    return jnp.stack(
        [jnp.stack([one, zero, -x[..., 0]], -1), jnp.stack([zero, one, -x[..., 1]], -1)],
        axis=-2,
    )


def trilinearities(T: ArrayLike, x1: ArrayLike, x2: ArrayLike, x3: ArrayLike) -> Array:
    """The four point-line-line residuals ``l'_aᵀ (Σ_i x^i T_i) l''_b`` (MATH.md §5.3).

    Args:
        T: ``(3, 3, 3)``.
        x1, x2, x3: homogeneous normalized points ``(..., 3)`` (last coordinate 1).

    Returns:
        ``(..., 4)`` ordered ``(a, b) = (1,1), (1,2), (2,1), (2,2)``.
    """
    M = contract_point(T, x1)
    L2 = axis_lines(x2)
    L3 = axis_lines(x3)
    h = jnp.einsum("...aj,...jk,...bk->...ab", L2, M, L3)
    return h.reshape(*h.shape[:-2], 4)


def point_point_point(T: ArrayLike, x1: ArrayLike, x2: ArrayLike, x3: ArrayLike) -> Array:
    """The nine trilinearities ``[x']_× (Σ_i x^i T_i) [x'']_×``, ``(..., 3, 3)`` (MATH.md §5.2)."""
    return skew(x2) @ contract_point(T, x1) @ skew(x3)


def epipolar_line_view2(T: ArrayLike, x1: ArrayLike) -> Array:
    """Epipolar line of ``x1`` in view 2: the left null vector of ``Σ_i x^i T_i`` (MATH.md §5.2)."""
    u, _, _ = jnp.linalg.svd(contract_point(T, x1))
    return u[..., :, 2]


def transfer_point(T: ArrayLike, x1: ArrayLike, x2: ArrayLike, line2: ArrayLike | None = None) -> Array:
    """Point transfer to view 3 (MATH.md §5.2): ``x''ᵀ ≃ l'ᵀ Σ_i x^i T_i``, dehomogenized.

    ``line2`` defaults to the line through ``x2`` perpendicular to the epipolar line of ``x1``
    (HZ's recommendation): for ``l'_e = (l1, l2, l3)``, ``l'_⊥ = (l2, −l1, −x' l2 + y' l1)``.
    Returns ``(..., 3)`` with last coordinate 1.
    """
    x2 = jnp.asarray(x2)
    if line2 is None:
        le = epipolar_line_view2(T, x1)
        line2 = jnp.stack(
            [le[..., 1], -le[..., 0], -x2[..., 0] * le[..., 1] + x2[..., 1] * le[..., 0]],
            axis=-1,
        )
    x3 = jnp.einsum("...j,...jk->...k", jnp.asarray(line2), contract_point(T, x1))
    return x3 / x3[..., 2:3]


# ---------------------------------------------------------------------------------------
# Navigation-frame residual (MATH.md §6.2, §6.5, §6.6)
# ---------------------------------------------------------------------------------------


def _nav_feature_rows(R: Array, c: Array, y: Array) -> Array:
    """``h_ab`` of §6.2 for one feature ``y (3, 2)`` given camera frames ``R (3,3,3)``, ``c (3,3)``."""
    xh = homogeneous(y)
    d = R[0] @ xh[0]
    m = jnp.einsum("ij,aj->ai", R[1], axis_lines(xh[1]))  # (2, 3) normals of the view-2 planes
    n = jnp.einsum("ij,bj->bi", R[2], axis_lines(xh[2]))
    b12 = c[0] - c[1]
    b13 = c[0] - c[2]
    md, mb = m @ d, m @ b12
    nd, nb = n @ d, n @ b13
    return (jnp.outer(md, nb) - jnp.outer(mb, nd)).reshape(4)


def _pixel_feature_rows(R: Array, c: Array, uv: Array, K: Array) -> Array:
    """Rows of §6.5: the tensor of the pixel cameras ``K P_k`` with pixel points and lines."""
    Rt = jnp.swapaxes(R, -1, -2)
    P = jnp.concatenate([Rt, -jnp.einsum("kij,kj->ki", Rt, c)[..., None]], axis=-1)
    KP = K @ P
    T = trifocal_tensor(KP[0], KP[1], KP[2])
    u = homogeneous(uv)
    return trilinearities(T, u[0], u[1], u[2])


_OTHER3 = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _left_null_vector(D: Array) -> Array:
    """Unit ``u (4,)`` spanning the (near-)left null space of a rank-3 ``D (4, 6)``.

    ``adj(D Dᵀ) = Σ_k (Π_{l≠k} λ_l) v_k v_kᵀ`` is dominated by ``λ1 λ2 λ3 v4 v4ᵀ`` when ``λ4 ≪ λ3``,
    so its largest column is ``v4`` up to scale: sixteen 3×3 determinants, no LAPACK call
    (an eigen solver per feature was the slowest step of the update under ``vmap``).  Since
    ``adj`` is of degree 6 in ``D``, pass a ``D`` of moderate scale (unit-scale normalized
    coordinates here).
    """
    G = D @ D.T
    g = [[G[..., a, b] for b in range(4)] for a in range(4)]  # static picks: no gather

    def minor(i: int, j: int) -> Array:  # det of G without row i and column j
        (a, b, c), (x, y, z) = _OTHER3[i], _OTHER3[j]
        return (g[a][x] * (g[b][y] * g[c][z] - g[b][z] * g[c][y]) - g[a][y] * (g[b][x] * g[c][z] - g[b][z] * g[c][x])
                + g[a][z] * (g[b][x] * g[c][y] - g[b][y] * g[c][x]))  # fmt: skip

    # adj(G)[i, j] = (−1)^(i+j) minor(j, i); G is symmetric, so adj is too
    adj = jnp.stack(
        [jnp.stack([(-1.0) ** (i + j) * minor(j, i) for j in range(4)], axis=-1) for i in range(4)], axis=-2
    )
    j = jnp.argmax(jnp.abs(jnp.diagonal(adj)))
    u = jnp.sum(jnp.where(jnp.arange(4) == j, adj, 0.0), axis=-1)  # column j
    n = jnp.linalg.norm(u)
    # D = 0 (no motion at all) has no preferred direction: any unit vector will do
    ok = n > jnp.finfo(D.dtype).tiny ** 0.5
    return jnp.where(ok, u / jnp.where(ok, n, 1.0), jax.nn.one_hot(3, 4, dtype=D.dtype))


def _complement_basis(u: Array) -> Array:
    """Orthonormal ``Q (4, 3)`` with ``Qᵀ u = 0``: three columns of the Householder reflection
    that maps ``e_m`` to ``∓u`` (``m`` the largest entry of ``u``), a deterministic choice."""
    m = jnp.argmax(jnp.abs(u))
    w = u + jnp.where(u[m] < 0, -1.0, 1.0) * jax.nn.one_hot(m, 4, dtype=u.dtype)
    Hh = jnp.eye(4, dtype=u.dtype) - 2.0 * jnp.outer(w, w) / (w @ w)
    # the columns other than m, by selects (no gather): column t is Hh's t (t < m) or t + 1
    return jnp.stack([jnp.where(t < m, Hh[:, t], Hh[:, t + 1]) for t in range(3)], axis=-1)


def row_basis(D: Array) -> Array:
    """``Q (4, 3)``, an orthonormal basis of the row space of one feature's rank-3 image
    Jacobian ``D (4, 6)`` (MATH.md §6.6): the complement of its left null vector
    (:func:`_left_null_vector`, :func:`_complement_basis`), held constant (``stop_gradient``).
    Any positive multiple of ``D`` gives the same ``Q``."""
    return jax.lax.stop_gradient(_complement_basis(_left_null_vector(jax.lax.stop_gradient(D))))


def project_rows(h: Array, D: Array, rows: int) -> tuple[Array, Array]:
    """The ``rows=3`` projection of MATH.md §6.6 onto the row space of ``D (4, 6)``.

    MATH.md takes ``Q = U[:, :3]`` of the SVD of ``D``.  Any orthonormal basis of the same
    3-dimensional space gives the same update (an invertible transform of a feature's rows,
    applied to ``h``, ``H`` and ``D`` alike, leaves ``K z`` and ``P⁺`` unchanged, §6.4 item 4),
    so here ``Q`` spans the complement of ``D``'s left null vector, found without an eigen
    solver (:func:`_left_null_vector`, :func:`_complement_basis`).

    Returns ``(Qᵀ h, Q)``; ``Q`` is held constant (``stop_gradient``), so differentiating the
    projected residual gives ``Qᵀ H`` and ``Qᵀ D``.  ``rows=4`` returns ``(h, I)``.
    """
    if rows == 4:
        return h, jnp.eye(4, dtype=h.dtype)
    if rows != 3:
        raise ValueError(f"rows must be 3 or 4, got {rows}")
    Q = row_basis(D)
    return Q.T @ h, Q


def trifocal_feature(
    positions: ArrayLike,
    rotations: ArrayLike,
    y: ArrayLike,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
    rows: int = 3,
    K: ArrayLike | None = None,
) -> Array:
    """The residual of one feature ``y (3, 2)``: ``(rows,)``.  See :func:`trifocal_residual`."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    y = jnp.asarray(y)
    if K is None:
        f = lambda yy: _nav_feature_rows(R, c, yy)  # noqa: E731
    else:
        Kj = jnp.asarray(K, dtype=R.dtype)
        f = lambda yy: _pixel_feature_rows(R, c, yy, Kj)  # noqa: E731
    h = f(y)
    if rows == 4:
        return h
    D = jax.jacfwd(f)(jax.lax.stop_gradient(y)).reshape(4, 6)
    return project_rows(h, D, rows)[0]


def trifocal_residual(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
    rows: int = 3,
    K: ArrayLike | None = None,
) -> Array:
    """Trifocal constraints of N features in the navigation frame (MATH.md §6.2-6.6).

    Args:
        positions: ``(3, 3)`` IMU positions in n at t1, t2, t3, m.
        rotations: ``(3, 3, 3)`` ``C_b^n`` at those times.
        points: ``(N, 3, 2)`` normalized image coordinates (feature, view, xy); pixels when
            ``K`` is given.
        R_cb: camera-to-body rotation ``C_c^b`` (default identity).
        lever_arm: optical centre in b, m (default zero).
        rows: 3 (default: per-feature SVD projection, MATH.md §6.6) or 4 (the paper's rows).
        K: 3×3 calibration; when given, the rows are formed with the pixel cameras ``K P_k``,
            pixel points and axis-parallel pixel lines (MATH.md §6.5): each of the four rows
            is ``det(K) f_a f_b`` times the normalized one.

    Returns:
        ``(N, rows)``; zero for noise-free data.
    """
    pts = jnp.asarray(points)
    return jax.vmap(lambda y: trifocal_feature(positions, rotations, y, R_cb, lever_arm, rows, K))(pts)


def trifocal_residual_indelman_form(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> Array:
    """The four rows of §6.2 in Indelman's variables (a test oracle), ``(N, 4)``:
    ``h_ab = (n_b × m_a)ᵀ (q1 × T12) − (m_aᵀ q1)(n_bᵀ T23)``, ``T12 = c2 − c1``, ``T23 = c3 − c2``."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)

    def one(y: Array) -> Array:
        xh = homogeneous(y)
        q1 = R[0] @ xh[0]
        m = jnp.einsum("ij,aj->ai", R[1], axis_lines(xh[1]))
        n = jnp.einsum("ij,bj->bi", R[2], axis_lines(xh[2]))
        T12, T23 = c[1] - c[0], c[2] - c[1]
        cross = jnp.cross(n[None, :, :], m[:, None, :])  # (a, b, 3): n_b × m_a
        return (cross @ jnp.cross(q1, T12) - jnp.outer(m @ q1, n @ T23)).reshape(4)

    return jax.vmap(one)(jnp.asarray(points))
