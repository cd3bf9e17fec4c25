"""Error metrics and consistency statistics: RMSE, NEES and χ² bands; trajectory metrics
(timestamp association, Umeyama alignment, ATE, RPE) and the TUM trajectory writer (its reader:
:func:`jaxnav.datasets.read_tum`)."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxnav import rotations


def rmse(x: ArrayLike, axis: int | tuple[int, ...] | None = None) -> Array:
    """Root mean square of vector norms: ``sqrt(mean(|x|²))`` over ``axis`` of ``(..., d)``."""
    x = jnp.asarray(x)
    return jnp.sqrt(jnp.mean(jnp.sum(x * x, axis=-1), axis=axis))


def nees(err: ArrayLike, P: ArrayLike) -> Array:
    """Normalized estimation error squared ``eᵀ P⁻¹ e``; ``err (..., n)``, ``P (..., n, n)``.

    Solved with a Cholesky factor (``P`` must be symmetric positive definite).
    """
    err = jnp.asarray(err)
    L = jnp.linalg.cholesky(jnp.asarray(P))
    y = jnp.linalg.solve(L, err[..., None])[..., 0]
    return jnp.sum(y * y, axis=-1)


# ---------------------------------------------------------------------------------------
# Trajectory metrics (NumPy, float64): association, Umeyama alignment, ATE, RPE, TUM files
# ---------------------------------------------------------------------------------------
#
# Conventions: positions ``p (N, 3)`` m in a world frame; attitudes ``C (N, 3, 3)`` = ``C_b^w``
# (body to world, MATH.md §1.2).  TUM trajectory files store ``t tx ty tz qx qy qz qw`` with the
# quaternion **scalar last** (``xyzw``); in memory jaxnav keeps ``wxyz`` (``GroundTruth.q_wxyz``).
# Reorder with ``jaxnav.rotations.quat_wxyz_to_xyzw`` / ``quat_xyzw_to_wxyz``; on NumPy inputs
# they compute in NumPy float64, so no float32 rounding creeps in when JAX's 64-bit mode is off.


class Alignment(NamedTuple):
    """Similarity ``dst ≈ s R src + t`` found by :func:`umeyama`.

    Attributes:
        R: rotation ``(3, 3)``.
        t: translation ``(3,)``, in the units of ``dst``.
        s: scale (1 for ``"se3"`` and ``"posyaw"``).
    """

    R: np.ndarray
    t: np.ndarray
    s: float

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``s R x + t`` for points ``x (..., 3)``."""
        return self.s * np.asarray(x, dtype=np.float64) @ self.R.T + self.t


def associate(
    t_est: np.ndarray, t_ref: np.ndarray, tol: float = 0.01, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Match time stamps one to one: each estimate to its nearest reference within ``tol``.

    Args:
        t_est: estimate times ``(N,)`` s, strictly increasing.
        t_ref: reference times ``(M,)`` s, strictly increasing.
        tol: largest accepted ``|t_est + offset - t_ref|``, s.
        offset: added to ``t_est`` before matching (a known clock offset), s.

    Returns:
        ``(i_est (K,), i_ref (K,))`` int64 index pairs, sorted by ``i_est``; stamps without a
        partner within ``tol`` are dropped.  Each stamp is used at most once: all pairs
        within ``tol`` are accepted greedily in order of increasing ``|Δt|`` (as the TUM
        benchmark's ``associate.py`` does), so when two estimates want the same reference
        the closer pair wins and the other takes its next candidate, if any.
    """
    te = np.asarray(t_est, dtype=np.float64) + offset
    tr = np.asarray(t_ref, dtype=np.float64)
    for name, x in (("t_est", te), ("t_ref", tr)):
        if x.ndim != 1:
            raise ValueError(f"associate: {name} must be 1-D, got shape {x.shape}")
        if np.any(np.diff(x) <= 0):
            raise ValueError(f"associate: {name} must be strictly increasing")
    if tol < 0:
        raise ValueError(f"associate: tol must be >= 0, got {tol}")
    lo = np.searchsorted(tr, te - tol, side="left")
    hi = np.searchsorted(tr, te + tol, side="right")
    count = hi - lo  # candidates t_ref[lo[i]:hi[i]] of estimate i
    ie = np.repeat(np.arange(te.size), count)
    rank = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)  # 0, 1, .. within a group
    ir = np.repeat(lo, count) + rank
    d = np.abs(tr[ir] - te[ie])
    ok = d <= tol
    ie, ir, d = ie[ok], ir[ok], d[ok]
    used_e = np.zeros(te.size, bool)
    used_r = np.zeros(tr.size, bool)
    out_e: list[int] = []
    out_r: list[int] = []
    for k in np.lexsort((ie, d)):
        a, b = int(ie[k]), int(ir[k])
        if not used_e[a] and not used_r[b]:
            used_e[a] = used_r[b] = True
            out_e.append(a)
            out_r.append(b)
    order = np.argsort(out_e)
    return np.asarray(out_e, np.int64)[order], np.asarray(out_r, np.int64)[order]


def umeyama(src: np.ndarray, dst: np.ndarray, mode: str = "se3") -> Alignment:
    """Least-squares transform taking points ``src`` onto ``dst`` (Umeyama 1991).

    Minimizes ``Σ |dst_i − (s R src_i + t)|²`` over

    * ``"se3"``: rotation and translation (``s = 1``);
    * ``"sim3"``: rotation, translation and scale (Umeyama's closed form,
      ``s = tr(D S) / σ²_src``);
    * ``"posyaw"``: rotation about the z axis only (the gravity axis of a VIO world frame,
      whose roll and pitch are observable) plus translation, ``s = 1``.

    Args:
        src: ``(N, 3)`` points, e.g. estimated positions.
        dst: ``(N, 3)`` points, e.g. reference positions (same order).
        mode: ``"se3"``, ``"sim3"`` or ``"posyaw"``.

    Returns:
        :class:`Alignment` ``(R (3, 3), t (3,), s)`` with ``dst ≈ s R src + t``.
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama: src and dst must both be (N, 3), got {x.shape} and {y.shape}")
    n_min = {"se3": 3, "sim3": 3, "posyaw": 2}.get(mode)
    if n_min is None:
        raise ValueError(f"umeyama: mode must be 'se3', 'sim3' or 'posyaw', got {mode!r}")
    if x.shape[0] < n_min:
        raise ValueError(f"umeyama: mode {mode!r} needs at least {n_min} points, got {x.shape[0]}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    if mode == "posyaw":
        a = np.sum(xc[:, 0] * yc[:, 0] + xc[:, 1] * yc[:, 1])
        b = np.sum(xc[:, 0] * yc[:, 1] - xc[:, 1] * yc[:, 0])
        yaw = float(np.arctan2(b, a))
        R = rotations.rot_z(yaw)
        return Alignment(R, my - R @ mx, 1.0)
    sigma = yc.T @ xc / x.shape[0]  # cross-covariance Σ_dst,src
    U, D, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = 1.0
    if mode == "sim3":
        var_x = np.mean(np.sum(xc * xc, axis=1))
        if var_x <= 0:
            raise ValueError("umeyama: src points are all equal, scale undefined")
        s = float(np.sum(D * np.diag(S)) / var_x)
    return Alignment(R, my - s * R @ mx, s)


class AteResult(NamedTuple):
    """Absolute trajectory error (position part).

    Attributes:
        rmse: ``sqrt(mean |e_i|²)``, m.
        errors: per-pose error norms ``(N,)``, m.
        alignment: the transform applied to the estimate (identity for ``align="none"``).
        aligned: the aligned estimate ``(N, 3)``, m.
    """

    rmse: float
    errors: np.ndarray
    alignment: Alignment
    aligned: np.ndarray


def ate(est_p: np.ndarray, ref_p: np.ndarray, align: str = "se3") -> AteResult:
    """Absolute trajectory error of associated positions after an optional alignment.

    Args:
        est_p: estimated positions ``(N, 3)`` m (already associated with ``ref_p``, e.g. by
            :func:`associate`).
        ref_p: reference positions ``(N, 3)`` m.
        align: ``"none"``, or a :func:`umeyama` mode (``"se3"``, ``"sim3"``, ``"posyaw"``)
            fitted from ``est_p`` onto ``ref_p``.

    Returns:
        :class:`AteResult`; ``errors[i] = |s R est_p[i] + t − ref_p[i]|``.
    """
    x = np.asarray(est_p, dtype=np.float64)
    y = np.asarray(ref_p, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"ate: est_p and ref_p must both be (N, 3), got {x.shape} and {y.shape}")
    if align == "none":
        al = Alignment(np.eye(3), np.zeros(3), 1.0)
    else:
        al = umeyama(x, y, mode=align)
    xa = al.apply(x)
    e = np.linalg.norm(xa - y, axis=1)
    return AteResult(float(np.sqrt(np.mean(e * e))), e, al, xa)


class RpeResult(NamedTuple):
    """Relative pose error over a fixed index offset.

    Attributes:
        trans: translation error norms ``(K,)``, m.
        rot: rotation error angles ``(K,)``, rad.
        trans_rmse: RMSE of ``trans``, m.
        rot_rmse: RMSE of ``rot``, rad.
        pairs: ``(K, 2)`` index pairs ``(i, i + delta)`` compared.
    """

    trans: np.ndarray
    rot: np.ndarray
    trans_rmse: float
    rot_rmse: float
    pairs: np.ndarray


def rpe(est_p: np.ndarray, est_C: np.ndarray, ref_p: np.ndarray, ref_C: np.ndarray, delta: int = 1) -> RpeResult:
    """Relative pose error between pose pairs ``delta`` samples apart (Sturm et al. 2012).

    With poses ``T_i = (C_i, p_i)`` (body to world) the relative motion is
    ``Δ_i = T_i⁻¹ T_{i+δ}``, i.e. ``ΔC = C_iᵀ C_{i+δ}``, ``Δp = C_iᵀ (p_{i+δ} − p_i)``
    (expressed in the body frame at ``i``), and the error is ``E_i = Δ_ref⁻¹ Δ_est``.
    RPE needs no global alignment: it is invariant to a rigid change of either world frame.

    Args:
        est_p, ref_p: positions ``(N, 3)`` m, associated sample by sample.
        est_C, ref_C: attitudes ``C_b^w`` ``(N, 3, 3)``.
        delta: index offset ``δ ≥ 1`` (samples, not seconds).

    Returns:
        :class:`RpeResult`: ``trans = |trans(E_i)|`` m, ``rot = |Log(rot(E_i))|`` rad.
    """
    xp, yp = np.asarray(est_p, dtype=np.float64), np.asarray(ref_p, dtype=np.float64)
    xC, yC = np.asarray(est_C, dtype=np.float64), np.asarray(ref_C, dtype=np.float64)
    n = xp.shape[0]
    if xp.shape != (n, 3) or yp.shape != (n, 3) or xC.shape != (n, 3, 3) or yC.shape != (n, 3, 3):
        raise ValueError("rpe: expected est_p, ref_p (N, 3) and est_C, ref_C (N, 3, 3) of one N")
    if delta < 1 or delta >= n:
        raise ValueError(f"rpe: delta must be in [1, N-1] = [1, {n - 1}], got {delta}")
    i = np.arange(n - delta)
    j = i + delta

    def rel(p: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Ci = np.swapaxes(C[i], 1, 2)
        return Ci @ C[j], np.einsum("nab,nb->na", Ci, p[j] - p[i])

    dCx, dpx = rel(xp, xC)
    dCy, dpy = rel(yp, yC)
    dCyT = np.swapaxes(dCy, 1, 2)
    E_C = dCyT @ dCx
    E_p = np.einsum("nab,nb->na", dCyT, dpx - dpy)
    tr = np.linalg.norm(E_p, axis=1)
    rot = np.linalg.norm(rotations.so3_log(E_C), axis=1)
    return RpeResult(tr, rot, float(np.sqrt(np.mean(tr**2))), float(np.sqrt(np.mean(rot**2))), np.stack([i, j], 1))


def write_tum(path: str | Path, t: np.ndarray, p: np.ndarray, q_xyzw: np.ndarray) -> None:
    """Write a TUM trajectory file: one line ``t tx ty tz qx qy qz qw`` per pose, space separated.

    Args:
        path: output file (overwritten).
        t: times ``(N,)`` s.
        p: positions ``(N, 3)`` m.
        q_xyzw: body-to-world quaternions ``(N, 4)`` **scalar last** (TUM order).  From
            jaxnav's scalar-first ``q_wxyz`` use ``jaxnav.rotations.quat_wxyz_to_xyzw``; from
            a DCM ``jaxnav.rotations.dcm_to_quat_xyzw``.

    Values are written with 17 significant digits, so :func:`jaxnav.datasets.read_tum` returns the same
    float64 numbers.
    """
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = t.shape[0]
    if t.shape != (n,) or p.shape != (n, 3) or q.shape != (n, 4):
        raise ValueError(f"write_tum: expected t (N,), p (N, 3), q_xyzw (N, 4); got {t.shape}, {p.shape}, {q.shape}")
    data = np.concatenate([t[:, None], p, q], axis=1)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        np.savetxt(fh, data, fmt="%.17g", delimiter=" ")
