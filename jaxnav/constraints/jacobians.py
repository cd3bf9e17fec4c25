"""Analytic Jacobians of the residuals (MATH.md §11 for the trifocal rows, §7.2 for the
three-view rows, §8 for the epipolar row).  They exist to check the autodiff Jacobians
(:mod:`jaxnav.constraints.autodiff`), not to replace them.  All return ``(H1, H2, H3, D)``
with shapes ``(N, rows, 15)`` and ``(N, rows, 6)``, the trifocal ones for the four
unprojected rows (``rows=4``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.constraints.common import camera_frames, homogeneous, los_vectors
from jaxnav.constraints.trifocal import axis_lines
from jaxnav.types import IDX_P, IDX_PHI


def _assemble(g_c: Array, h_phi: Array) -> tuple[Array, Array, Array]:
    """Rows of H_k from position gradients ``g_c (rows, 3, 3)`` and attitude rows ``(rows, 3, 3)``."""
    rows = g_c.shape[0]
    H = jnp.zeros((rows, 3, 15), dtype=g_c.dtype)
    H = H.at[..., IDX_P].set(g_c).at[..., IDX_PHI].set(h_phi)
    return H[:, 0], H[:, 1], H[:, 2]


def _frames(
    positions: ArrayLike, rotations: ArrayLike, R_cb: ArrayLike | None, lever_arm: ArrayLike | None
) -> tuple[Array, Array, Array]:
    """Camera rotations ``R_k``, centres ``c_k`` and the rotated lever arms ``C_k ℓ^b`` ``(3, 3)``."""
    R, c = camera_frames(positions, rotations, R_cb, lever_arm)
    C = jnp.asarray(rotations)
    lever = jnp.zeros(3, dtype=C.dtype) if lever_arm is None else jnp.asarray(lever_arm, dtype=C.dtype)
    return R, c, C @ lever


def trifocal_jacobians_analytic(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array, Array]:
    """MATH.md §11.1-11.4 for the four rows ``h_ab`` of each feature."""
    R, c, Cl = _frames(positions, rotations, R_cb, lever_arm)

    def one(y: Array) -> tuple[Array, ...]:
        xh = homogeneous(y)
        d = R[0] @ xh[0]
        ms = jnp.einsum("ij,aj->ai", R[1], axis_lines(xh[1]))
        ns = jnp.einsum("ij,bj->bi", R[2], axis_lines(xh[2]))
        b12, b13 = c[0] - c[1], c[0] - c[2]
        Hs, Ds = [], []
        for a in range(2):
            for b in range(2):
                m, n = ms[a], ns[b]
                g_d = (n @ b13) * m - (m @ b12) * n
                g_m = (n @ b13) * d - (n @ d) * b12
                g_n = (m @ d) * b13 - (m @ b12) * d
                g_c = jnp.stack([(m @ d) * n - (n @ d) * m, (n @ d) * m, -(m @ d) * n])
                g_dir = jnp.stack([g_d, g_m, g_n])
                dirs = jnp.stack([d, m, n])
                h_phi = jnp.cross(dirs, g_dir) + jnp.cross(Cl, g_c)
                Hs.append((g_c, h_phi))
                Drow = jnp.zeros(6, dtype=d.dtype)
                Drow = Drow.at[0].set(g_d @ R[0][:, 0]).at[1].set(g_d @ R[0][:, 1])
                Drow = Drow.at[2 + a].set(-(g_m @ R[1][:, 2]))
                Drow = Drow.at[4 + b].set(-(g_n @ R[2][:, 2]))
                Ds.append(Drow)
        g_c = jnp.stack([h[0] for h in Hs])
        h_phi = jnp.stack([h[1] for h in Hs])
        return (*_assemble(g_c, h_phi), jnp.stack(Ds))

    H1, H2, H3, D = jax.vmap(one)(jnp.asarray(points))
    return H1, H2, H3, D


def _image_rows(g_q: Array, R: Array) -> Array:
    """``D`` rows from LOS gradients ``g_q (rows, 3, 3)``: ``∂q_k/∂(x_k, y_k) = R_k[:, :2]``."""
    return jnp.einsum("rki,kij->rkj", g_q, R[:, :, :2]).reshape(g_q.shape[0], 6)


def threeview_jacobians_analytic(
    positions: ArrayLike,
    rotations: ArrayLike,
    points: ArrayLike,
    *,
    R_cb: ArrayLike | None = None,
    lever_arm: ArrayLike | None = None,
) -> tuple[Array, Array, Array, Array]:
    """MATH.md §7.2 gradients, chained through ``∂q_k/∂φ_k = −[q_k]_×`` and the lever arm."""
    R, c, Cl = _frames(positions, rotations, R_cb, lever_arm)
    T12, T23 = c[1] - c[0], c[2] - c[1]
    T13 = T12 + T23

    def one(y: Array) -> tuple[Array, ...]:
        q = los_vectors(R, y)
        q1, q2, q3 = q[0], q[1], q[2]
        z = jnp.zeros(3, dtype=q.dtype)
        # r_tv
        tv_q = jnp.stack([
            (q2 @ T13) * q3 - (q2 @ q3) * T23 - (q3 @ T12) * q2,
            (q1 @ q3) * T13 - (q1 @ T23) * q3 - (q3 @ T12) * q1,
            (q2 @ T13) * q1 - (q1 @ T23) * q2 - (q1 @ q2) * T12,
        ])  # fmt: skip
        tv_T12 = (q1 @ q3) * q2 - (q1 @ q2) * q3
        tv_T23 = (q1 @ q3) * q2 - (q2 @ q3) * q1
        # r_23, r_12
        r23_q = jnp.stack([z, jnp.cross(q3, T23), jnp.cross(T23, q2)])
        r23_T12, r23_T23 = z, jnp.cross(q2, q3)
        r12_q = jnp.stack([jnp.cross(q2, T12), jnp.cross(T12, q1), z])
        r12_T12, r12_T23 = jnp.cross(q1, q2), z
        g_q = jnp.stack([tv_q, r23_q, r12_q])  # (3 rows, 3 views, 3)
        gT12 = jnp.stack([tv_T12, r23_T12, r12_T12])
        gT23 = jnp.stack([tv_T23, r23_T23, r12_T23])
        g_c = jnp.stack([-gT12, gT12 - gT23, gT23], axis=1)  # (rows, views, 3)
        h_phi = jnp.cross(q[None], g_q) + jnp.cross(Cl[None], g_c)
        return (*_assemble(g_c, h_phi), _image_rows(g_q, R))

    H1, H2, H3, D = jax.vmap(one)(jnp.asarray(points))
    return H1, H2, H3, D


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
    R, c, Cl = _frames(positions, rotations, R_cb, lever_arm)
    j, k = views[0] - 1, views[1] - 1
    base = c[k] - c[j]

    def one(y: Array) -> tuple[Array, ...]:
        q = los_vectors(R, y)
        g_q = jnp.zeros((1, 3, 3), dtype=q.dtype)
        g_q = g_q.at[0, j].set(jnp.cross(q[k], base)).at[0, k].set(jnp.cross(base, q[j]))
        gb = jnp.cross(q[j], q[k])
        g_c = jnp.zeros((1, 3, 3), dtype=q.dtype).at[0, k].set(gb).at[0, j].set(-gb)
        h_phi = jnp.cross(q[None], g_q) + jnp.cross(Cl[None], g_c)
        return (*_assemble(g_c, h_phi), _image_rows(g_q, R))

    H1, H2, H3, D = jax.vmap(one)(jnp.asarray(points))
    return H1, H2, H3, D
