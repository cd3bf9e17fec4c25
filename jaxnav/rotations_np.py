"""Float64 NumPy twins of :mod:`jaxnav.rotations`, for readers, metrics, the simulator and tests.

The one NumPy SO(3) implementation of the package (public: ``jaxnav.rotations_np``).

The JAX versions compute in float32 unless the caller turned on JAX's 64-bit mode, and
importing jaxnav never does that; file readers and trajectory metrics must not lose
precision silently, so they use these.  Same conventions as :mod:`jaxnav.rotations`
(MATH.md §1.2): ``C_b^n`` maps body to navigation coordinates, Hamilton quaternions that
rotate like their DCM, component order in the name (``wxyz`` scalar first, ``xyzw`` scalar
last), aerospace z-y-x Euler angles ``C = Rz(yaw) Ry(pitch) Rx(roll)``.  Each function is
tested against its JAX twin (``tests/test_readers_real.py``, ``tests/test_rotations.py``).
"""

from __future__ import annotations

import numpy as np


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` ``(x, y, z, w) -> (w, x, y, z)`` (twin of ``rotations.quat_xyzw_to_wxyz``)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` ``(w, x, y, z) -> (x, y, z, w)`` (twin of ``rotations.quat_wxyz_to_xyzw``)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def dcm_to_quat_xyzw(c: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrix to scalar-last (TUM order) unit quaternions ``(..., 4)``."""
    return quat_wxyz_to_xyzw(dcm_to_quat_wxyz(c))


def quat_wxyz_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of ``(..., 4)`` scalar-first quaternions (``C(a ⊗ b) = C(a) C(b)``)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)  # fmt: skip


def quat_wxyz_to_dcm(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(..., 4)`` ``(w, x, y, z)`` (normalized here) to ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def dcm_to_quat_wxyz(c: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrix to unit quaternion ``(..., 4)`` ``(w, x, y, z)``, ``w >= 0``.

    Shepperd's method: the largest of ``(1 + tr, 1 + 2 C_ii - tr)`` is the pivot.
    """
    c = np.asarray(c, dtype=np.float64)
    shape = c.shape[:-2]
    m = c.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    piv = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(piv, axis=1)
    q = np.empty((m.shape[0], 4))
    for branch in range(4):
        sel = k == branch
        if not np.any(sel):
            continue
        a = m[sel]
        if branch == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                               (a[:, 1, 0] - a[:, 0, 1]) / s], axis=1)  # fmt: skip
        else:
            i = branch - 1
            j, kk = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + a[:, i, i] - a[:, j, j] - a[:, kk, kk])
            out = np.empty((a.shape[0], 4))
            out[:, 0] = (a[:, kk, j] - a[:, j, kk]) / s
            out[:, 1 + i] = 0.25 * s
            out[:, 1 + j] = (a[:, i, j] + a[:, j, i]) / s
            out[:, 1 + kk] = (a[:, i, kk] + a[:, kk, i]) / s
            q[sel] = out
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*shape, 4)


def skew(a: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` cross-product matrix: ``skew(a) @ b = a × b``."""
    a = np.asarray(a, dtype=np.float64)
    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues ``Exp(φ)``: ``(..., 3)`` rad -> ``(..., 3, 3)``."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)
    half = 0.5 * th
    # quaternion (cos θ/2, sin(θ/2)/θ φ), with the series for small θ
    small = th < 1e-8
    coef = np.where(small, 0.5 - th * th / 48.0, np.sin(half) / np.where(small, 1.0, th))
    q = np.concatenate([np.cos(half)[..., None], coef[..., None] * phi], axis=-1)
    return quat_wxyz_to_dcm(q)


def so3_log(c: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`: ``(..., 3, 3) -> (..., 3)`` rad, angle in ``[0, π]``."""
    q = dcm_to_quat_wxyz(c)
    w, v = q[..., 0], q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    small = n < 1e-12
    coef = np.where(small, 2.0 / np.where(small, w, 1.0), 2.0 * np.arctan2(n, w) / np.where(small, 1.0, n))
    return coef[..., None] * v


def euler_zyx_to_dcm(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``C = Rz(yaw) Ry(pitch) Rx(roll)``, angles in rad (broadcast) ``-> (..., 3, 3)``."""
    roll, pitch, yaw = (np.asarray(a, dtype=np.float64) for a in (roll, pitch, yaw))
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        axis=-2,
    )


def rot_axis(axis: int, angle: float) -> np.ndarray:
    """Rotation by ``angle`` rad about the coordinate axis ``axis`` (0 = x, 1 = y, 2 = z), ``(3, 3)``."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def rot_z(yaw: float) -> np.ndarray:
    """Rotation by ``yaw`` rad about z, ``(3, 3)``."""
    return rot_axis(2, yaw)


__all__ = [
    "dcm_to_quat_wxyz",
    "dcm_to_quat_xyzw",
    "euler_zyx_to_dcm",
    "quat_wxyz_multiply",
    "quat_wxyz_to_dcm",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rot_axis",
    "rot_z",
    "skew",
    "so3_exp",
    "so3_log",
]
