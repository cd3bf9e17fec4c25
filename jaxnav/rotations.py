"""Rotations on SO(3), written once for NumPy and JAX (MATH.md §1.2): skew, Exp/Log with safe
branches, the right Jacobian, and quaternion/DCM/Euler conversions.

Conventions (MATH.md §1.2):

* A DCM ``C_b^n`` maps body coordinates to navigation coordinates, ``a^n = C_b^n a^b``.
* Quaternions are Hamilton quaternions that rotate the same way as the DCM they stand for
  (``v^n = q ⊗ v^b ⊗ q*``).  The component order is **always in the name**: ``*_wxyz``
  (scalar first, EuRoC CSV order) or ``*_xyzw`` (scalar last, OpenVINS/TUM/ROS order).
* Euler angles are the aerospace z-y-x sequence: ``C_b^n = Rz(yaw) Ry(pitch) Rx(roll)``,
  angles in radians.

**Array namespace.**  Each function computes in the namespace of its inputs, in the way of
the array API standard: JAX (``jax.numpy``) when any argument is a JAX array or tracer, so
that it is pure JAX under ``jit``/``vmap``/``grad``; otherwise NumPy in float64.  The NumPy
path is what readers, metrics and the simulator use: importing jaxnav never turns on JAX's
64-bit mode, and file readers and trajectory metrics must not lose precision to float32
silently.  One formula serves both, so the two cannot drift apart.

Every function works on leading batch dimensions where noted and has finite values *and*
gradients at the identity and near a rotation by π (the "safe-where" trick: the branch that
is not taken is fed harmless inputs, so its gradient cannot be NaN).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

#: what these functions return: a NumPy float64 array for NumPy or Python inputs, a JAX array
#: when any input is one (see the module docstring)
RotArray = Any


def _xp(*args: Any) -> ModuleType:
    """The namespace to compute in: ``jax.numpy`` when any argument is a JAX array (tracers
    included), else ``numpy``."""
    return jnp if any(isinstance(a, jax.Array) for a in args) else np


def _asarray(a: ArrayLike, xp: ModuleType) -> RotArray:
    """``a`` as an array of ``xp`` (float64 on the NumPy path; JAX keeps its own dtype rules)."""
    return np.asarray(a, dtype=np.float64) if xp is np else jnp.asarray(a)


def _small_threshold(dtype: Any) -> float:
    """θ² below which the Taylor branches are used (dtype aware)."""
    return float(np.finfo(dtype).eps) ** 0.5


def skew(a: ArrayLike) -> RotArray:
    """Skew-symmetric matrix ``[a]_×`` with ``[a]_× b = a × b``; ``(..., 3) -> (..., 3, 3)``."""
    xp = _xp(a)
    a = _asarray(a, xp)
    z = xp.zeros_like(a[..., 0])
    return xp.stack(
        [
            xp.stack([z, -a[..., 2], a[..., 1]], axis=-1),
            xp.stack([a[..., 2], z, -a[..., 0]], axis=-1),
            xp.stack([-a[..., 1], a[..., 0], z], axis=-1),
        ],
        axis=-2,
    )


def vee(m: ArrayLike) -> RotArray:
    """Inverse of :func:`skew` on the antisymmetric part; ``(..., 3, 3) -> (..., 3)``."""
    xp = _xp(m)
    m = _asarray(m, xp)
    return 0.5 * xp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def so3_exp(phi: ArrayLike) -> RotArray:
    """Rodrigues' formula ``Exp(φ)`` (MATH.md §1.2); ``(..., 3) rad -> (..., 3, 3)``.

    .. math:: \\mathrm{Exp}(\\phi) = I + \\frac{\\sin\\theta}{\\theta}[\\phi]_\\times
              + \\frac{1-\\cos\\theta}{\\theta^2}[\\phi]_\\times^2

    ``1 - cos θ`` is evaluated as ``2 sin²(θ/2)`` (no cancellation); for θ² below
    ``sqrt(eps)`` the coefficients come from their Taylor series.
    """
    xp = _xp(phi)
    phi = _asarray(phi, xp)
    theta2 = xp.sum(phi * phi, axis=-1)
    small = theta2 < _small_threshold(phi.dtype)
    theta2_safe = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(theta2_safe)
    a_big = xp.sin(theta) / theta
    b_big = 2.0 * xp.sin(0.5 * theta) ** 2 / theta2_safe
    a_small = 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0
    b_small = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
    a = xp.where(small, a_small, a_big)[..., None, None]
    b = xp.where(small, b_small, b_big)[..., None, None]
    k = skew(phi)
    eye = xp.eye(3, dtype=phi.dtype)
    kk = phi[..., :, None] * phi[..., None, :] - theta2[..., None, None] * eye  # [φ]×² = φφᵀ − θ² I
    return eye + a * k + b * kk


def so3_right_jacobian(phi: ArrayLike) -> RotArray:
    """Right Jacobian ``J_r(φ)`` of SO(3): ``Exp(φ+δ) ≈ Exp(φ) Exp(J_r(φ) δ)``; ``(3,) -> (3,3)``."""
    xp = _xp(phi)
    phi = _asarray(phi, xp)
    theta2 = xp.sum(phi * phi, axis=-1)
    small = theta2 < _small_threshold(phi.dtype)
    theta2_safe = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(theta2_safe)
    b_big = 2.0 * xp.sin(0.5 * theta) ** 2 / theta2_safe
    c_big = (theta - xp.sin(theta)) / (theta2_safe * theta)
    b = xp.where(small, 0.5 - theta2 / 24.0, b_big)[..., None, None]
    c = xp.where(small, 1.0 / 6.0 - theta2 / 120.0, c_big)[..., None, None]
    k = skew(phi)
    return xp.eye(3, dtype=phi.dtype) - b * k + c * (k @ k)


def dcm_to_quat_wxyz(c: ArrayLike) -> RotArray:
    """Rotation matrix to unit quaternion ``(w, x, y, z)`` with ``w >= 0`` (Shepperd's method).

    ``(..., 3, 3) -> (..., 4)``.  The branch with the largest pivot is selected; the other
    branches see clamped arguments, so values and gradients stay finite everywhere.
    """
    xp = _xp(c)
    c = _asarray(c, xp)
    tiny = np.finfo(c.dtype).tiny ** 0.5
    tr = c[..., 0, 0] + c[..., 1, 1] + c[..., 2, 2]
    piv = xp.stack([tr, c[..., 0, 0], c[..., 1, 1], c[..., 2, 2]], axis=-1)
    idx = xp.argmax(piv, axis=-1)

    def _q(w, x, y, z):
        return xp.stack([w, x, y, z], axis=-1)

    s0 = 2.0 * xp.sqrt(xp.maximum(1.0 + tr, tiny))
    q0 = _q(
        0.25 * s0,
        (c[..., 2, 1] - c[..., 1, 2]) / s0,
        (c[..., 0, 2] - c[..., 2, 0]) / s0,
        (c[..., 1, 0] - c[..., 0, 1]) / s0,
    )
    s1 = 2.0 * xp.sqrt(xp.maximum(1.0 + c[..., 0, 0] - c[..., 1, 1] - c[..., 2, 2], tiny))
    q1 = _q(
        (c[..., 2, 1] - c[..., 1, 2]) / s1,
        0.25 * s1,
        (c[..., 0, 1] + c[..., 1, 0]) / s1,
        (c[..., 0, 2] + c[..., 2, 0]) / s1,
    )
    s2 = 2.0 * xp.sqrt(xp.maximum(1.0 - c[..., 0, 0] + c[..., 1, 1] - c[..., 2, 2], tiny))
    q2 = _q(
        (c[..., 0, 2] - c[..., 2, 0]) / s2,
        (c[..., 0, 1] + c[..., 1, 0]) / s2,
        0.25 * s2,
        (c[..., 1, 2] + c[..., 2, 1]) / s2,
    )
    s3 = 2.0 * xp.sqrt(xp.maximum(1.0 - c[..., 0, 0] - c[..., 1, 1] + c[..., 2, 2], tiny))
    q3 = _q(
        (c[..., 1, 0] - c[..., 0, 1]) / s3,
        (c[..., 0, 2] + c[..., 2, 0]) / s3,
        (c[..., 1, 2] + c[..., 2, 1]) / s3,
        0.25 * s3,
    )
    qs = xp.stack([q0, q1, q2, q3], axis=-2)
    q = xp.take_along_axis(qs, idx[..., None, None], axis=-2)[..., 0, :]
    q = q * xp.where(q[..., :1] < 0, -1.0, 1.0)
    return q / xp.linalg.norm(q, axis=-1, keepdims=True)


def quat_wxyz_to_dcm(q: ArrayLike) -> RotArray:
    """Unit quaternion ``(w, x, y, z)`` (normalized here) to rotation matrix; ``(..., 4) -> (..., 3, 3)``."""
    xp = _xp(q)
    qa = _asarray(q, xp)
    qa = qa / xp.linalg.norm(qa, axis=-1, keepdims=True)
    w, x, y, z = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_xyzw_to_wxyz(q: ArrayLike) -> RotArray:
    """Reorder ``(..., 4)`` ``(x, y, z, w) -> (w, x, y, z)``."""
    xp = _xp(q)
    q = _asarray(q, xp)
    return xp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_wxyz_to_xyzw(q: ArrayLike) -> RotArray:
    """Reorder ``(..., 4)`` ``(w, x, y, z) -> (x, y, z, w)``."""
    xp = _xp(q)
    q = _asarray(q, xp)
    return xp.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_dcm(q: ArrayLike) -> RotArray:
    """Unit quaternion ``(x, y, z, w)`` to rotation matrix."""
    return quat_wxyz_to_dcm(quat_xyzw_to_wxyz(q))


def dcm_to_quat_xyzw(c: ArrayLike) -> RotArray:
    """Rotation matrix to unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (TUM order)."""
    return quat_wxyz_to_xyzw(dcm_to_quat_wxyz(c))


def quat_wxyz_multiply(a: ArrayLike, b: ArrayLike) -> RotArray:
    """Hamilton product ``a ⊗ b`` of ``(w, x, y, z)`` quaternions; ``dcm(a ⊗ b) = dcm(a) dcm(b)``."""
    xp = _xp(a, b)
    a, b = _asarray(a, xp), _asarray(b, xp)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def so3_log(c: ArrayLike) -> RotArray:
    """Inverse of :func:`so3_exp` on SO(3); ``(..., 3, 3) -> (..., 3)`` rad, angle in ``[0, π]``.

    Computed through the quaternion (``θ = 2 atan2(|v|, w)``, ``w >= 0``), which is well
    conditioned at 0 and at π, unlike ``arccos((tr C - 1)/2)``.
    """
    q = dcm_to_quat_wxyz(c)
    xp = _xp(q)
    w = q[..., 0]
    v = q[..., 1:]
    n2 = xp.sum(v * v, axis=-1)
    small = n2 < _small_threshold(q.dtype)
    n_safe = xp.sqrt(xp.where(small, 1.0, n2))
    w_safe = xp.where(small, w, 1.0)
    big = 2.0 * xp.arctan2(n_safe, w) / n_safe
    # 2 atan(n/w)/n = (2/w)(1 - n²/(3 w²) + ...) for small n (then w ≈ 1)
    small_coef = (2.0 / w_safe) * (1.0 - n2 / (3.0 * w_safe * w_safe))
    coef = xp.where(small, small_coef, big)
    return coef[..., None] * v


def euler_zyx_to_dcm(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> RotArray:
    """``C_b^n = Rz(yaw) Ry(pitch) Rx(roll)``, angles in rad; broadcasting scalars ``-> (..., 3, 3)``."""
    xp = _xp(roll, pitch, yaw)
    roll, pitch, yaw = _asarray(roll, xp), _asarray(pitch, xp), _asarray(yaw, xp)
    roll, pitch, yaw = xp.broadcast_arrays(roll, pitch, yaw)
    cr, sr = xp.cos(roll), xp.sin(roll)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    return xp.stack(
        [
            xp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            xp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            xp.stack([-sp, cp * sr, cp * cr], -1),
        ],
        axis=-2,
    )


def dcm_to_euler_zyx(c: ArrayLike) -> RotArray:
    """Inverse of :func:`euler_zyx_to_dcm`: ``(..., 3, 3) -> (..., 3)`` = (roll, pitch, yaw) rad.

    Pitch is clipped to ``[-π/2, π/2]``; at gimbal lock (|pitch| = π/2) roll is set from the
    combined angle as usual and the split between roll and yaw is arbitrary.
    """
    xp = _xp(c)
    c = _asarray(c, xp)
    pitch = xp.arcsin(xp.clip(-c[..., 2, 0], -1.0, 1.0))
    roll = xp.arctan2(c[..., 2, 1], c[..., 2, 2])
    yaw = xp.arctan2(c[..., 1, 0], c[..., 0, 0])
    return xp.stack([roll, pitch, yaw], axis=-1)


def orthonormalize(c: ArrayLike) -> RotArray:
    """Nearest rotation matrix (polar decomposition through the SVD), ``(..., 3, 3)``."""
    xp = _xp(c)
    u, _, vt = xp.linalg.svd(_asarray(c, xp))
    d = xp.sign(xp.linalg.det(u @ vt))
    one = xp.ones_like(d)
    return (u * xp.stack([one, one, d], axis=-1)[..., None, :]) @ vt  # last column of u times det


def rot_axis(axis: int, angle: ArrayLike) -> RotArray:
    """Rotation by ``angle`` rad about the coordinate axis ``axis`` (0 = x, 1 = y, 2 = z), ``(3, 3)``."""
    xp = _xp(angle)
    a = _asarray(angle, xp)
    c, s, one, zero = xp.cos(a), xp.sin(a), xp.ones_like(a), xp.zeros_like(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = [[one if r == k else zero for k in range(3)] for r in range(3)]
    m[i][i], m[i][j], m[j][i], m[j][j] = c, -s, s, c
    return xp.stack([xp.stack(row, axis=-1) for row in m], axis=-2)


def rot_z(yaw: ArrayLike) -> RotArray:
    """Rotation by ``yaw`` rad about z, ``(3, 3)``."""
    return rot_axis(2, yaw)


def quat_wxyz_slerp(q0: ArrayLike, q1: ArrayLike, s: ArrayLike) -> RotArray:
    """Spherical linear interpolation of unit quaternions ``(..., 4)`` (scalar first) at
    fractions ``s (...)`` in [0, 1]; the shorter arc is taken (``q`` and ``−q`` are one
    rotation).  Below an arc of 1e-8 rad the weights are the linear ones (then exact to rounding)."""
    xp = _xp(q0, q1, s)
    q0, q1, s = _asarray(q0, xp), _asarray(q1, xp), _asarray(s, xp)
    d = xp.sum(q0 * q1, axis=-1)
    q1 = q1 * xp.where(d < 0, -1.0, 1.0)[..., None]
    d = xp.abs(d)
    theta = xp.arccos(xp.clip(d, -1.0, 1.0))
    small = theta < 1e-8
    st = xp.where(small, 1.0, xp.sin(theta))
    w0 = xp.where(small, 1.0 - s, xp.sin((1.0 - s) * theta) / st)
    w1 = xp.where(small, s, xp.sin(s * theta) / st)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / xp.linalg.norm(q, axis=-1, keepdims=True)
