"""Reader for the sFly / ETH MAV benchmark sequence 1LoopDown (Lee et al., ICARCV 2010), and its IMU-Vicon alignment.

The two text files (``imu_1loopDown.txt``, ``vicon_1loopDown.txt``) share one 200 Hz time
base.  Columns, from the files' own headers:

* IMU: ``t [s], acc x y z [m/s²] (body), rate x y z [rad/s] (body), roll pitch yaw [rad]``
  (the header says degrees; the values are radians).  At rest the accelerometer reads about
  ``(0, 0, −10)``: the body z axis points down (specific force, FRD-like IMU frame).
* Vicon: ``t [s], x y z [m] (inertial), roll pitch yaw [rad] (inertial), body rates [rad/s]``;
  the height z is positive (1.1-1.8 m).

**What the data say about the alignment** (estimated here from the whole flight; the files
state none of it; numbers from :func:`sfly_alignment` on the shared copy):

1. *Rotation IMU -> Vicon body.*  The gyro matches the body rate obtained by differentiating
   the Vicon attitude (roll, pitch, yaw read as z-y-x Euler angles, ``C = Rz Ry Rx``) with a
   rotation about 1.1° from the identity: least squares (Kabsch, with a constant gyro bias)
   gives ``R_imu_to_vicon_body = Exp((0.54, −0.32, 0.96)°)``, residual 0.133 rad/s RMS over
   5-sample averages (the differentiated Vicon attitude is noisy; 0.25 rad/s unsmoothed,
   0.09 rad/s over 9 samples, the rotation staying 1.0-1.3° from the identity), gyro bias
   about ``(0.000, −0.014, −0.014)`` rad/s.  So the Vicon attitude is that of the IMU's own
   z-down frame, to about a degree; the Vicon's own body-rate columns agree with its
   differentiated attitude (correlation 0.99 in x and y).
2. *Time offset.*  Cross-correlating the angular-rate magnitudes puts the peak at
   ``time_offset_s = −0.0052 s`` (−4.3 to −5.3 ms for 1-15 sample averages; about one 5 ms
   sample): the Vicon sample stamped ``t − 5 ms`` shows the motion of the IMU sample stamped
   ``t``.
3. *Handedness.*  With the accelerometer as recorded, the Vicon positions are the **mirror
   image** of the frame the Vicon attitude refers to: their second derivative regresses on
   ``C f`` with *negative* slopes on all three axes (about −0.4 horizontally, where noise and
   drag attenuate it, −0.92 vertically; a proper frame gives ``+C f + g``), and the
   attitude frame has z down (level flight has ``C ≈ Rz(yaw)`` with the body z down) while the
   heights are positive.  No rotation fixes that; one axis must be negated.  The reader's
   ``truth_frame="imu"`` output therefore uses the navigation frame n with
   ``p^n = (x, −y, z)`` (z up, gravity ``(0, 0, −g)``) and
   ``C_b^n = diag(−1, 1, −1) C_vicon R_imu_to_vicon_body``: with it, the IMU as recorded, the
   attitude and the positions obey ``d²p^n/dt² = C_b^n f + g^n`` (checked in the tests).
4. *Yaw artefact.*  The Vicon yaw wraps through ±π once (t ≈ 18.8-19.2 s after the start);
   the dataset's resampling smoothed across the wrap, so about 0.4 s of yaw values ring and
   pass through 0 (body rates of up to 190 rad/s when differentiated).  The body-rate columns
   are clean there.  The window is found by comparing the two (with 0.25 s guards: samples
   3716-3890, t = 18.58-19.45 s) and is reported in the notes;
   :func:`sfly_alignment` ignores it, and the ``"imu"`` output replaces the attitude inside it
   by integrating the Vicon body rates (end mismatch spread linearly).
5. *Lever arm* between the IMU and the Vicon body origin: unknown, taken as zero.

The accelerometer reads about 2 % high (mean ``|f|`` 10.01 m/s²); nothing is rescaled.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxnav.datasets._table import DataError, Table, read_table
from jaxnav.datasets.paths import data_root
from jaxnav.rotations import dcm_to_quat_wxyz, euler_zyx_to_dcm, quat_wxyz_to_dcm, so3_exp, so3_log
from jaxnav.types import GroundTruth, Sequence

SHARED_SFLY = Path("sfly_mav_1LoopDown") / "inkyusa_SE3_TRJ_plot" / "data" / "sfly"

#: World mirror of the ``truth_frame="imu"`` output: ``p^n = M (−p_vicon) = (x, −y, z)``,
#: ``C_b^n = M C_vicon R_imu_to_vicon_body`` (a proper rotation by π about y).
SFLY_WORLD_FLIP = np.diag([-1.0, 1.0, -1.0])


class SflyAlignment(NamedTuple):
    """IMU-to-truth-body alignment from angular rates (see :func:`sfly_alignment`).

    Attributes:
        R_imu_to_vicon_body: ``C_b^v`` ``(3, 3)``: ``ω^v = C_b^v ω^b``.
        time_offset_s: ``δ`` s: the truth sample stamped ``t + δ`` shows the instant of the IMU
            sample stamped ``t`` (truth on the IMU clock: ``t_truth − δ``).
        residual_rms: RMS of ``|ω^v − (C_b^v ω^b + c)|`` over the samples used, rad/s.
    """

    R_imu_to_vicon_body: np.ndarray
    time_offset_s: float
    residual_rms: float


def _moving_average(x: np.ndarray, m: int) -> np.ndarray:
    if m <= 1:
        return x.copy()
    k = np.ones(m) / m
    return np.stack([np.convolve(x[:, j], k, mode="same") for j in range(x.shape[1])], axis=1)


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and offset c minimizing ``Σ |B_i − (R A_i + c)|²``."""
    ma, mb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mb - R @ ma


def body_rates_from_attitude(t: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body angular rate from consecutive attitudes: ``ω_{k+½} = Log(C_kᵀ C_{k+1}) / Δt``.

    Args:
        t: times ``(N,)`` s; C: body-to-world ``(N, 3, 3)``.

    Returns:
        ``(t_mid (N−1,) s, ω (N−1, 3) rad/s in the body frame)``, at the midpoints.
    """
    dC = np.einsum("nji,njk->nik", C[:-1], C[1:])
    return 0.5 * (t[:-1] + t[1:]), so3_log(dC) / np.diff(t)[:, None]


def sfly_alignment(
    seq: Sequence, *, max_lag_s: float = 0.1, smooth: int = 5, max_rate: float = 3.0, guard_s: float = 0.25
) -> SflyAlignment:
    """Rotation and time offset between the IMU and the truth body frame, from angular rates.

    Method: the truth body rate ``ω^v`` is differentiated from consecutive attitudes
    (:func:`body_rates_from_attitude`); samples with ``|ω^v| > max_rate`` (the 1LoopDown yaw
    artefact) and ``guard_s`` around them are ignored.  Both rate streams are averaged over
    ``smooth`` samples.  The time offset maximizes the correlation of ``|ω^b|`` with
    ``|ω^v(t + δ)|`` (magnitudes do not depend on the rotation) over ``|δ| ≤ max_lag_s`` on a
    1 ms grid, refined by a parabola through the peak.  Then ``ω^v(t + δ) ≈ R ω^b + c``
    (``c`` absorbs a constant gyro bias) is solved by Kabsch's SVD method over the whole
    flight.

    Works for any :class:`Sequence` with ground truth; on the ``truth_frame="imu"`` output of
    :func:`read_sfly` it returns about the identity and zero offset.
    """
    if seq.truth is None:
        raise ValueError("sfly_alignment: the sequence has no ground truth")
    gt = seq.truth
    C = quat_wxyz_to_dcm(gt.q_wxyz)
    tm, wv = body_rates_from_attitude(gt.t, C)
    bad = np.linalg.norm(wv, axis=1) > max_rate
    if np.any(bad):
        dt = float(np.median(np.diff(tm)))
        g = int(round(guard_s / dt))
        bad = np.convolve(bad.astype(float), np.ones(2 * g + 1), mode="same") > 0
    wv_s = _moving_average(wv, smooth)
    bad |= np.convolve(bad.astype(float), np.ones(smooth), mode="same") > 0
    h = smooth // 2
    bad[:h] = True
    bad[len(bad) - h :] = True
    wb_s = _moving_average(seq.gyro, smooth)
    ok_b = np.ones(len(seq.t), bool)
    ok_b[:h] = False
    ok_b[len(ok_b) - h :] = False

    def at(lag: float) -> tuple[np.ndarray, np.ndarray]:
        tq = seq.t + lag
        inside = (tq >= tm[0]) & (tq <= tm[-1])
        w = np.stack([np.interp(tq, tm, wv_s[:, j]) for j in range(3)], axis=1)
        valid = inside & ok_b & (np.interp(tq, tm, bad.astype(float)) == 0.0)
        return w, valid

    lags = np.arange(-max_lag_s, max_lag_s + 5e-10, 0.001)
    mag_b = np.linalg.norm(wb_s, axis=1)
    cc = np.full(len(lags), -np.inf)
    for i, lag in enumerate(lags):
        w, valid = at(float(lag))
        if valid.sum() > 10:
            cc[i] = np.corrcoef(mag_b[valid], np.linalg.norm(w[valid], axis=1))[0, 1]
    k = int(np.argmax(cc))
    lag = float(lags[k])
    if 0 < k < len(lags) - 1 and np.all(np.isfinite(cc[k - 1 : k + 2])):
        y0, y1, y2 = cc[k - 1 : k + 2]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            lag += 0.5 * float(y0 - y2) / float(den) * 0.001
    w, valid = at(lag)
    if valid.sum() < 10:
        raise ValueError("sfly_alignment: too few usable samples")
    R, c = _kabsch(wb_s[valid], w[valid])
    r = w[valid] - (wb_s[valid] @ R.T + c)
    return SflyAlignment(R, lag, float(np.sqrt(np.mean(np.sum(r * r, axis=1)))))


def _yaw_artefact(t: np.ndarray, C: np.ndarray, rates: np.ndarray, tol: float = 1.0,
                  guard_s: float = 0.25) -> list[tuple[int, int]]:  # fmt: skip
    """Sample windows ``[i0, i1]`` where the differentiated attitude disagrees with the rate columns."""
    _, w = body_rates_from_attitude(t, C)
    err = np.linalg.norm(w - 0.5 * (rates[:-1] + rates[1:]), axis=1) > tol
    if not np.any(err):
        return []
    g = int(round(guard_s / float(np.median(np.diff(t)))))
    mask = np.convolve(err.astype(float), np.ones(2 * g + 1), mode="same") > 0
    mask = np.append(mask, False) | np.insert(mask, 0, False)  # midpoints -> samples
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    return [(max(int(a) - 1, 0), min(int(b) + 1, len(t) - 1)) for a, b in zip(starts, ends, strict=True)]


def _repair(t: np.ndarray, C: np.ndarray, rates: np.ndarray, windows: list[tuple[int, int]]) -> np.ndarray:
    """Replace the attitude inside each window by integrating the body rates from its start."""
    C = C.copy()
    for i0, i1 in windows:
        seg = [C[i0]]
        for k in range(i0, i1):
            seg.append(seg[-1] @ so3_exp(0.5 * (rates[k] + rates[k + 1]) * (t[k + 1] - t[k])))
        end_err = so3_log(seg[-1].T @ C[i1])  # right-multiplied correction at the end
        n = i1 - i0
        for j in range(1, n):
            C[i0 + j] = seg[j] @ so3_exp(end_err * (j / n))
    return C


def read_sfly(folder: str | Path | None = None, *, drop_bad_rows: bool = False, truth_frame: str = "vicon") -> Sequence:
    """Read 1LoopDown from ``folder`` (default: the shared copy) into a :class:`Sequence`.

    Args:
        folder: the folder holding ``imu_1loopDown.txt`` and ``vicon_1loopDown.txt``.
        drop_bad_rows: drop malformed rows (each listed in ``Sequence.notes``) instead of
            raising :class:`DataError`; the two files must still share one time base.
        truth_frame: ``"vicon"``: the ground truth as recorded (Vicon positions, attitude from
            the Vicon roll/pitch/yaw as z-y-x Euler angles, Vicon clock).  ``"imu"``: ground
            truth for the IMU body, ready to start a filter from: attitude
            ``C_b^n = diag(−1, 1, −1) C_vicon R_imu_to_vicon_body`` (yaw artefact repaired),
            position ``p^n = (x, −y, z)`` of the Vicon body origin (lever arm unknown, zero),
            velocity by central differences, times moved onto the IMU clock
            (``t − time_offset_s``); n is z up with gravity ``(0, 0, −g)``.  See the module
            docstring for why the mirror is needed.

    The IMU (gyro, accelerometer) is returned as recorded in both cases.  ``Sequence.notes``
    carry the estimated alignment, the yaw-artefact window and the frame conventions.
    """
    if truth_frame not in ("vicon", "imu"):
        raise ValueError(f"read_sfly: truth_frame must be 'vicon' or 'imu', got {truth_frame!r}")
    folder = Path(folder) if folder is not None else data_root() / SHARED_SFLY
    imu = read_table(folder / "imu_1loopDown.txt", columns=10, delimiter=None,
                     drop_bad_rows=drop_bad_rows, what="sFly IMU")  # fmt: skip
    vic = read_table(folder / "vicon_1loopDown.txt", columns=10, delimiter=None,
                     drop_bad_rows=drop_bad_rows, what="sFly Vicon")  # fmt: skip
    _same_time_base(imu, vic)
    rpy = vic.values[:, 3:6]
    rates = vic.values[:, 6:9]
    C = euler_zyx_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    raw = GroundTruth(t=vic.time, p=vic.values[:, 0:3], q_wxyz=dcm_to_quat_wxyz(C), source=str(vic.path))
    seq = Sequence(name="1LoopDown", t=imu.time, gyro=imu.values[:, 3:6], accel=imu.values[:, 0:3], truth=raw)
    seq.notes.extend(f"dropped row {m}" for m in imu.dropped + vic.dropped)
    al = sfly_alignment(seq)
    angle = np.degrees(so3_log(al.R_imu_to_vicon_body))
    windows = _yaw_artefact(vic.time, C, rates)
    seq.notes.append(
        "sFly 1LoopDown: IMU body frame z down (accelerometer about (0, 0, -10) at rest); "
        f"estimated R_imu_to_vicon_body = Exp({np.round(angle, 2).tolist()} deg) "
        f"({np.linalg.norm(angle):.2f} deg from identity), time offset {al.time_offset_s * 1e3:+.1f} ms "
        f"(Vicon stamp t{al.time_offset_s * 1e3:+.1f} ms shows IMU instant t), gyro fit residual "
        f"{al.residual_rms:.3f} rad/s RMS"
    )
    seq.notes.append(
        "Vicon positions (z = height, up) are the mirror image of the frame of the Vicon attitude "
        "(z down): truth_frame='imu' gives a consistent frame n with p^n = (x, -y, z)"
    )
    for i0, i1 in windows:
        seq.notes.append(
            f"Vicon yaw artefact (resampling across the +-pi wrap): samples {i0}-{i1}, "
            f"t = {vic.time[i0] - vic.time[0]:.3f}-{vic.time[i1] - vic.time[0]:.3f} s after the start"
            + (
                "; attitude there integrated from the Vicon body rates"
                if truth_frame == "imu"
                else "; left as recorded"
            )
        )
    if truth_frame == "vicon":
        seq.notes.append("ground truth as recorded: Vicon body (= IMU axes within the rotation above), Vicon clock")
        return seq
    Cr = _repair(vic.time, C, rates, windows)
    M = SFLY_WORLD_FLIP
    C_bn = M @ Cr @ al.R_imu_to_vicon_body
    p = -vic.values[:, 0:3] @ M.T
    t_gt = vic.time - al.time_offset_s
    seq.truth = GroundTruth(t=t_gt, p=p, q_wxyz=dcm_to_quat_wxyz(C_bn), v=np.gradient(p, t_gt, axis=0),
                            source=str(vic.path))  # fmt: skip
    seq.notes.append(
        "ground truth for the IMU body: C_b^n = diag(-1,1,-1) C_vicon R_imu_to_vicon_body, p^n = (x, -y, z) of the "
        "Vicon body origin (IMU lever arm unknown, zero), v by central differences, times on the IMU clock; "
        "n is z up, gravity (0, 0, -g)"
    )
    return seq


def _same_time_base(imu: Table, vic: Table) -> None:
    if imu.time.shape != vic.time.shape or not np.allclose(imu.time, vic.time, atol=1e-6, rtol=0):
        raise DataError(
            f"sFly: {imu.path} ({len(imu.time)} rows) and {vic.path} ({len(vic.time)} rows) must share one time base"
        )
