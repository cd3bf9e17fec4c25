"""``jaxnav run``: the vision-aided filter on a real sequence (real IMU, real ground truth).

Data sources and features (``--features``):

* ``synthetic`` (default for euroc, tumvi, sfly): :mod:`jaxnav.sim.along`, synthetic
  observations of a landmark field along the ground truth at the camera times (1LoopDown: a
  50 Hz downward camera, as in the paper, since its images are not available; EuRoC/TUM-VI:
  cam0 with the dataset's intrinsics and ``T_BS`` looking at the walls of a box room).
* ``tracks`` (default for eqvio): EqVIO's real feature tracks on the EuRoC V1_01 images
  (:class:`jaxnav.datasets.FeatureTracks`), triplets from :meth:`FeatureTracks.common`.
* ``images``: an EuRoC ASL folder's ``cam0`` images through :class:`jaxnav.vision.FrontEnd`
  (SIFT, ratio test, RANSAC, chaining; disk-cached).
* ``rendered`` (sfly): views of a textured ground plane rendered with
  :func:`jaxnav.vision.render_view` along the Vicon trajectory, through the same front end.

The filter (:func:`jaxnav.filter.run_filter`) takes keyframes every ``keyframe_every``
listed camera frames (default: the count closest to :data:`KEYFRAME_SPACING_S` at the
median interval of the listed frame times, so a folder with every second frame or with
dropped frames gets the same spacing); the real IMU between keyframes is split exactly at
the keyframe times and padded with ``dt = 0`` steps to a common length (:func:`imu_intervals`).  Every method runs
on the same inputs; :func:`run_pipeline` returns the per-method results and
:func:`write_outputs` writes ``report.json``, one TUM trajectory per method and the figures
(matched features, update time and position error per update, as the paper's Figures 5-7).

Choices (documented here because the datasets do not fix them):

* **Initial state**: ground truth at the first keyframe (position, attitude, velocity; biases
  from the ground truth where the dataset has them, EuRoC's ``state_groundtruth_estimate0``,
  else zero).  **Initial covariance** :func:`initial_covariance`: σ = 0.02 m, 0.05 m/s,
  0.5° roll/pitch, 1° yaw; biases 0.05 m/s² and 0.002 rad/s when the ground truth gives them,
  else 0.2 m/s² and 0.02 rad/s (1LoopDown's accelerometer reads 2 % high, about 0.2 m/s², and
  its gyro bias is about 0.014 rad/s, ``jaxnav.datasets.sfly``).
* **IMU noise**: the dataset's own figures (EuRoC ``imu0/sensor.yaml``, TUM-VI Kalibr YAML)
  when the sequence has them (EqVIO: EuRoC's ADIS16448 figures, the same IMU), else
  :func:`_default_imu_noise`, set for 1LoopDown's Pelican IMU, which has no data sheet
  here: accelerometer 0.25 m/s²/√Hz (the specific force measured against the Vicon
  trajectory's second derivative, ``C f + g − p̈``, scatters by 0.6 m/s² RMS over 0.2 s
  averages, i.e. about 0.27 m/s²/√Hz: vibration, the unknown lever arm and the Vicon's own
  errors; with 0.05 the χ² gate rejected every feature after a 2 s hover and the filter was
  lost), gyro 0.005 rad/s/√Hz, bias walks 0.02 m/s³/√Hz and 1e-4 rad/s²/√Hz; all times
  ``imu_noise_scale``.
* **Image noise**: ``pixel_sigma`` (1 px default) is both the synthetic noise and the
  filter's model; for real tracks 1.5 px by default.
* **Update time** (:func:`time_updates`): wall-clock time of one compiled triplet update of
  the filter (``jaxnav.filter.triplet_update``: residuals and autodiff Jacobians over the
  ``M`` feature slots, χ² gating, the iterated implicit-EKF update, Joseph form, injection),
  jitted on its own and called once per scheduled keyframe after a warm-up call, with
  ``block_until_ready``; it excludes the IMU propagation and includes Python dispatch.
  With static shapes its cost depends on the slot count ``M``, not on how many slots are
  valid.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxnav._cli_util import add_cache_argument, configure_jax, prepare_out
from jaxnav._cli_util import json_default as _json_default

if TYPE_CHECKING:
    from jaxnav.filter import FilterInputs, FilterNoise, FilterOutput
    from jaxnav.types import Sequence

METHODS = ("ins", "epipolar", "threeview", "trifocal")
KEYFRAME_SPACING_S = 0.2  # default keyframe spacing (the paper's 5 Hz), s
DATASETS = ("euroc", "tumvi", "sfly", "eqvio")
FEATURES = ("synthetic", "tracks", "images", "rendered")

#: 1LoopDown has no camera; the paper's was a 50 Hz downward camera.  This one is an MT9V034-
#: class 752 x 480 sensor (as on EuRoC) with f = 450 px (a 79° horizontal field of view).
SFLY_CAMERA_RATE_HZ = 50.0


def _default_imu_noise():  # noqa: ANN202
    from jaxnav.types import ImuNoise

    return ImuNoise(sigma_a=0.25, sigma_g=0.005, sigma_ba=0.02, sigma_bg=1e-4)


def _adis16448_noise():  # noqa: ANN202
    """EuRoC's ADIS16448 figures (``imu0/sensor.yaml``), for the EqVIO file (EuRoC V1_01's IMU),
    which carries no noise figures of its own."""
    from jaxnav.types import ImuNoise

    return ImuNoise(sigma_a=2.0e-3, sigma_g=1.6968e-4, sigma_ba=3.0e-3, sigma_bg=1.9393e-5)


class PipelineError(ValueError):
    """Unusable input for ``jaxnav run`` (the message says what and where)."""


def _no_calibration(seq: Sequence) -> str:
    """The error for a sequence without camera calibration, naming the file the reader looked
    for (its note, e.g. ``no camera calibration (<folder>/mav0/cam0/sensor.yaml absent)``)."""
    said = [n for n in seq.notes if "camera calibration" in n]
    where = said[0] if said else "no camera calibration"
    return f"{seq.name}: {where}; cam0 intrinsics and T_BS are needed"


# ---- IMU between keyframes ---------------------------------------------------------------


def clean_imu(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, *, gap_factor: float = 5.0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:  # fmt: skip
    """Drop IMU rows the filter cannot use and report gaps.

    Rows with a non-finite value, and rows whose time does not increase (duplicates, or a
    clock step back), are dropped, each counted in the notes; gaps longer than
    ``gap_factor`` median sample intervals are listed (the filter integrates across them,
    holding the sample before the gap).  Returns ``(t, gyro, accel, notes)``.
    """
    t = np.asarray(t, dtype=np.float64)
    gyro = np.asarray(gyro, dtype=np.float64)
    accel = np.asarray(accel, dtype=np.float64)
    notes: list[str] = []
    fin = np.isfinite(t) & np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    if not fin.all():
        notes.append(
            f"IMU: dropped {int((~fin).sum())} rows with NaN/inf values (first at sample {int(np.argmin(fin))})"
        )
        t, gyro, accel = t[fin], gyro[fin], accel[fin]
    keep = np.ones(len(t), bool)
    last = -math.inf
    for i, ti in enumerate(t):
        if ti <= last:
            keep[i] = False
        else:
            last = ti
    if not keep.all():
        notes.append(f"IMU: dropped {int((~keep).sum())} rows whose time does not increase (duplicates)")
        t, gyro, accel = t[keep], gyro[keep], accel[keep]
    if len(t) < 2:
        raise PipelineError("IMU: fewer than 2 usable samples")
    d = np.diff(t)
    med = float(np.median(d))
    big = np.nonzero(d > gap_factor * med)[0]
    if len(big):
        notes.append(
            f"IMU: {len(big)} gaps longer than {gap_factor:g} x {med * 1e3:.2f} ms (largest {d[big].max():.3f} s at "
            f"t = {t[big[np.argmax(d[big])]]:.3f} s); integrated holding the sample before each gap"
        )
    return t, gyro, accel, notes


@dataclass
class ImuIntervals:
    """IMU steps between keyframes, padded: ``dts (K−1, L)``, ``gyro/accel (K−1, L, 3)``,
    ``counts (K−1,)`` real steps per interval (the rest are ``dt = 0`` padding)."""

    dts: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    counts: np.ndarray


def imu_intervals(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, kf_t: np.ndarray, *,
                  pad_to: int | None = None, tol: float = 1e-9) -> ImuIntervals:  # fmt: skip
    """Split the IMU record at the keyframe times and pad every interval to ``L`` steps.

    Sample ``j`` holds over ``[t_j, t_{j+1})`` (the mechanization's convention, MATH.md §3.3).
    Interval ``k`` runs over ``[kf_t[k], kf_t[k+1])``: its steps start at ``kf_t[k]`` and at
    every IMU time strictly inside, and each step integrates the last sample at or before its
    start (zero-order hold).  So a keyframe time between two samples splits that sample's
    step in two, both holding the same measurement: the inserted sample at the keyframe time
    is the held one.  Times within ``tol`` of an IMU stamp count as that stamp.  Intervals
    are padded at the end with ``dt = 0`` steps (which change nothing) to ``L = pad_to`` or
    the longest interval.
    """
    t = np.asarray(t, dtype=np.float64)
    kf_t = np.asarray(kf_t, dtype=np.float64)
    if len(kf_t) < 2 or np.any(np.diff(kf_t) <= 0):
        raise PipelineError("keyframe times must be at least 2 and strictly increasing")
    if kf_t[0] < t[0] - tol or kf_t[-1] > t[-1] + tol:
        raise PipelineError(
            f"keyframes span {kf_t[0]:.6f}-{kf_t[-1]:.6f} s, outside the IMU record {t[0]:.6f}-{t[-1]:.6f} s"
        )
    steps = []
    for k in range(len(kf_t) - 1):
        a, b = kf_t[k], kf_t[k + 1]
        inner = t[(t > a + tol) & (t < b - tol)]
        grid = np.concatenate([[a], inner, [b]])
        starts = grid[:-1]
        held = np.searchsorted(t, starts + tol, side="right") - 1
        held = np.clip(held, 0, len(t) - 1)
        steps.append((np.diff(grid), held))
    L = max(len(s[0]) for s in steps)
    if pad_to is not None:
        if pad_to < L:
            raise PipelineError(f"pad_to={pad_to} is shorter than the longest keyframe interval ({L} IMU steps)")
        L = pad_to
    n = len(steps)
    dts = np.zeros((n, L))
    g = np.zeros((n, L, 3))
    f = np.zeros((n, L, 3))
    counts = np.zeros(n, np.int64)
    for k, (d, held) in enumerate(steps):
        m = len(d)
        dts[k, :m] = d
        g[k, :m] = gyro[held]
        f[k, :m] = accel[held]
        # padding repeats the last sample (any finite value: dt = 0 makes it inert)
        g[k, m:] = gyro[held[-1]]
        f[k, m:] = accel[held[-1]]
        counts[k] = m
    return ImuIntervals(dts, g, f, counts)


# ---- initial state, covariance, noise, camera --------------------------------------------


def initial_covariance(*, truth_biases: bool) -> np.ndarray:
    """``P0 (15, 15)`` of a start from ground truth (see the module docstring)."""
    rp, yaw = math.radians(0.5), math.radians(1.0)
    sb = (0.05, 0.002) if truth_biases else (0.2, 0.02)
    sig = [0.02] * 3 + [0.05] * 3 + [rp, rp, yaw] + [sb[0]] * 3 + [sb[1]] * 3
    return np.diag(np.square(sig))


def initial_state(truth, t0: float):  # noqa: ANN001, ANN201
    """:class:`~jaxnav.types.NavState` from the ground truth at ``t0`` (biases zero where absent)."""
    import jax.numpy as jnp

    from jaxnav.sim.along import interpolate_truth
    from jaxnav.types import NavState

    at = interpolate_truth(truth, np.array([t0]))
    if not at.valid[0]:
        raise PipelineError(f"no ground truth at the first keyframe t = {t0:.6f} s")
    z = np.zeros(3)
    ba = at.ba[0] if at.ba is not None else z
    bg = at.bg[0] if at.bg is not None else z
    return NavState(jnp.asarray(at.p[0]), jnp.asarray(at.v[0]), jnp.asarray(at.C[0]), jnp.asarray(ba),
                    jnp.asarray(bg))  # fmt: skip


def filter_camera_from(camera, R_cb: np.ndarray, lever_arm: np.ndarray):  # noqa: ANN001, ANN201
    """The filter's :class:`~jaxnav.filter.Camera` from a :class:`~jaxnav.camera.PinholeCamera`."""
    import jax.numpy as jnp

    from jaxnav.filter import Camera

    f = lambda x: jnp.asarray(float(x))  # noqa: E731
    return Camera(f(camera.fx), f(camera.fy), f(camera.cx), f(camera.cy), jnp.asarray(np.asarray(R_cb, float)),
                  jnp.asarray(np.asarray(lever_arm, float)))  # fmt: skip


def sequence_noise(seq, *, scale: float = 1.0):  # noqa: ANN001, ANN201
    """The sequence's IMU noise figures (or :func:`_default_imu_noise`), densities times ``scale``."""
    from jaxnav.types import ImuNoise

    n = seq.imu_noise if seq.imu_noise is not None else _default_imu_noise()
    return ImuNoise(float(n.sigma_a) * scale, float(n.sigma_g) * scale, float(n.sigma_ba) * scale,
                    float(n.sigma_bg) * scale, n.tau_a, n.tau_g)  # fmt: skip


def filter_inputs_from_sequence(seq, kf_times: np.ndarray, schedule, camera, P0: np.ndarray | None = None, *,  # noqa: ANN001
                                nav0=None, pad_to: int | None = None):  # noqa: ANN001, ANN201  # fmt: skip
    """:class:`~jaxnav.filter.FilterInputs` of a real sequence.

    Args:
        seq: the :class:`~jaxnav.types.Sequence` (IMU; ground truth for the initial state).
        kf_times: ``(K,)`` keyframe times, s, inside the IMU record.
        schedule: the :class:`~jaxnav.filter.FilterSchedule` (``K`` keyframes).
        camera: the filter's :class:`~jaxnav.filter.Camera`.
        P0: ``(15, 15)``; default :func:`initial_covariance` (bias σ by whether the ground
            truth has biases).
        nav0: initial estimate; default :func:`initial_state` at ``kf_times[0]``.
        pad_to: IMU steps per interval ``L`` (default: the longest interval).

    Returns:
        ``(inputs, intervals, notes)``: the inputs, the :class:`ImuIntervals` and what
        :func:`clean_imu` dropped or found.
    """
    import jax.numpy as jnp

    from jaxnav.filter import FilterInputs

    t, gyro, accel, notes = clean_imu(seq.t, seq.gyro, seq.accel)
    iv = imu_intervals(t, gyro, accel, kf_times, pad_to=pad_to)
    if nav0 is None:
        if seq.truth is None:
            raise PipelineError(f"{seq.name}: no ground truth to start the filter from")
        nav0 = initial_state(seq.truth, float(kf_times[0]))
    if P0 is None:
        P0 = initial_covariance(truth_biases=seq.truth is not None and seq.truth.ba is not None)
    n = iv.dts.size
    inputs = FilterInputs(
        nav0, jnp.asarray(P0), jnp.asarray(iv.dts.reshape(n)), jnp.asarray(iv.gyro.reshape(n, 3)),
        jnp.asarray(iv.accel.reshape(n, 3)), jnp.array([0.0, 0.0, -float(seq.gravity)]), camera, schedule,
    )  # fmt: skip
    return inputs, iv, notes


# ---- keyframes and features ----------------------------------------------------------------


def camera_times(seq, dataset: str) -> np.ndarray:  # noqa: ANN001
    """Camera frame times: the sequence's own, or (sfly) a 50 Hz camera on the IMU clock."""
    if dataset == "sfly" or seq.cam_t is None:
        if dataset != "sfly":
            raise PipelineError(f"{seq.name}: no camera frame times (cam0/data.csv)")
        t0 = float(seq.t[0])
        return t0 + np.arange(0.0, float(seq.t[-1]) - t0, 1.0 / SFLY_CAMERA_RATE_HZ)
    return np.asarray(seq.cam_t, dtype=np.float64)


def select_keyframes(cam_t: np.ndarray, seq, *, every: int, start: float = 0.0, duration: float | None = None,  # noqa: ANN001
                     num: int | None = None) -> np.ndarray:  # fmt: skip
    """Every ``every``-th camera time inside the IMU and ground-truth spans, from
    ``start`` s after the later of their beginnings, for ``duration`` s; at most ``num``
    (a fixed keyframe count gives equal shapes, so one compiled filter serves several
    sequences)."""
    lo = float(seq.t[0])
    hi = float(seq.t[-1])
    if seq.truth is not None:
        lo, hi = max(lo, float(seq.truth.t[0])), min(hi, float(seq.truth.t[-1]))
    lo += start
    if duration is not None:
        hi = min(hi, lo + duration)
    ct = cam_t[(cam_t >= lo) & (cam_t <= hi)]
    kf = ct[::every]
    if num is not None:
        if len(kf) < num:
            raise PipelineError(
                f"{seq.name}: {len(kf)} keyframes in {lo:.3f}-{hi:.3f} s, fewer than the {num} asked for"
            )
        kf = kf[:num]
    if len(kf) < 3:
        raise PipelineError(
            f"{seq.name}: only {len(kf)} keyframes in {lo:.3f}-{hi:.3f} s (need 3); check --start/--duration"
        )
    return kf


def motion_onset(truth, *, threshold: float = 0.15, window: float = 0.5) -> float:  # noqa: ANN001
    """Time (s, dataset clock) at which the ground-truth speed, averaged over ``window`` s,
    first exceeds ``threshold`` m/s; the first truth time if it never does.

    Why: while the vehicle stands still the triplets have no baseline (nothing to update
    with) and the INS velocity error grows unchecked, so the first update after a long
    static start meets a predicted baseline dominated by drift and fails (TUM-VI room1 from
    its start: 7 m error after the first update; from the motion onset: 0.1 m).
    """
    t = np.asarray(truth.t, dtype=np.float64)
    v = np.asarray(truth.v) if truth.v is not None else np.gradient(np.asarray(truth.p), t, axis=0)
    speed = np.linalg.norm(v, axis=1)
    dt = float(np.median(np.diff(t)))
    n = max(int(round(window / dt)), 1)
    avg = np.convolve(speed, np.ones(n) / n, mode="same")
    ok = np.isfinite(avg) & (avg > threshold)
    return float(t[int(np.argmax(ok))]) if ok.any() else float(t[0])


@dataclass
class Prepared:
    """Everything a run needs (one sequence, one feature source)."""

    name: str
    dataset: str
    features: str
    seq: Sequence
    kf_t: np.ndarray
    inputs: FilterInputs
    noise: FilterNoise
    truth_p: np.ndarray  # (K, 3) ground truth at the keyframes
    truth_valid: np.ndarray  # (K,)
    intervals: ImuIntervals
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def _blackout_mask(kf_t: np.ndarray, windows: list[tuple[float, float]] | None) -> np.ndarray | None:
    """Keyframes inside any ``(t0, t1)`` window (s after the first keyframe)."""
    if not windows:
        return None
    rel = kf_t - kf_t[0]
    m = np.zeros(len(kf_t), bool)
    for a, b in windows:
        m |= (rel >= a) & (rel <= b)
    return m


def default_keyframe_every(cam_t: np.ndarray) -> int:
    """Listed camera frames per keyframe for a spacing of :data:`KEYFRAME_SPACING_S`: the
    nearest integer to the spacing over the median interval of the frame times ``cam_t``
    (s, ``(F,)``), at least 1 (10 for a 50 Hz camera, 4 at 20 Hz, 2 at 10 Hz)."""
    dt = np.diff(np.asarray(cam_t, dtype=float))
    dt = dt[dt > 0]
    if dt.size == 0:
        return 1
    return max(1, round(KEYFRAME_SPACING_S / float(np.median(dt))))


def prepare(
    dataset: str, seq, *, features: str = "synthetic", tracks=None, start: float | None = 0.0,  # noqa: ANN001
    duration: float | None = None, keyframe_every: int | None = None, max_features: int = 48,
    pixel_sigma: float | None = None, seed: int = 0, updates: str = "sequential", imu_noise_scale: float = 1.0,
    blackout: list[tuple[float, float]] | None = None, pad_to: int | None = None, min_triplets: int = 8,
    num_keyframes: int | None = None, min_baseline: float = 0.02, descriptor: str = "sift",
    loop_min_age: float = 10.0, cache_dir: str | Path | None = None, progress=None,  # noqa: ANN001
) -> Prepared:  # fmt: skip
    """Keyframes, features, schedule and filter inputs of one sequence (see the module docstring).

    ``start``: seconds after the later of the IMU and truth beginnings; ``None``: 0.25 s
    before :func:`motion_onset`.

    ``blackout``: windows ``(t0, t1)`` in s after the first keyframe where no features are
    available (fault injection: those updates are skipped).

    ``descriptor``: ``"sift"`` or ``"icimgp"`` for ``features="images"``/``"rendered"``.
    ``updates``: ``"both"`` also schedules loop triplets: for synthetic features by
    landmark id, for images by revisit of the true camera centre (:func:`centre_loop_finder`),
    at least ``loop_min_age`` s apart.
    """
    from jaxnav.filter import FilterNoise
    from jaxnav.sim.along import interpolate_truth

    if dataset not in DATASETS:
        raise PipelineError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if features not in FEATURES:
        raise PipelineError(f"unknown features {features!r}; choose one of {', '.join(FEATURES)}")
    if seq.truth is None:
        raise PipelineError(f"{seq.name}: no ground truth (needed for the initial state and the errors)")
    say = progress or (lambda msg: None)
    notes = list(seq.notes)
    if features == "tracks":
        if tracks is None:
            raise PipelineError("--features tracks needs feature tracks (dataset eqvio)")
        cam_t = np.asarray(tracks.t)
    else:
        cam_t = camera_times(seq, dataset)
    every = keyframe_every or default_keyframe_every(cam_t)
    if start is None:
        t_begin = max(float(seq.t[0]), float(seq.truth.t[0]))
        start = max(0.0, motion_onset(seq.truth) - 0.25 - t_begin)
        notes.append(
            f"start: {start:.2f} s after the beginning (0.25 s before the motion onset, truth speed > 0.15 m/s)"
        )
    kf_t = select_keyframes(cam_t, seq, every=every, start=start, duration=duration, num=num_keyframes)
    K = len(kf_t)
    bl = _blackout_mask(kf_t, blackout)
    at = interpolate_truth(seq.truth, kf_t)
    sigma = pixel_sigma if pixel_sigma is not None else (1.5 if features in ("tracks", "images") else 1.0)
    extra: dict = {
        "keyframe_every": every,
        "keyframe_spacing_s": float(np.median(np.diff(kf_t))) if K > 1 else None,
        "camera_frames_in_window": int(((cam_t >= kf_t[0]) & (cam_t <= kf_t[-1])).sum()),
    }
    say(
        f"{K} keyframes over {kf_t[-1] - kf_t[0]:.1f} s (every {every} camera frames, "
        f"{extra['keyframe_spacing_s'] or 0.0:.3f} s apart), features: {features}"
    )

    if features == "synthetic":
        from jaxnav.sim.along import downward_R_cb, synthetic_along

        if dataset == "sfly":
            from jaxnav.camera import PinholeCamera

            cam = PinholeCamera(fx=450.0, fy=450.0, cx=375.5, cy=239.5, width=752, height=480)
            R_cb = downward_R_cb(seq.accel)
            lever = np.zeros(3)
            layout = "ground"
            notes.append("sfly: synthetic 50 Hz downward camera (752x480, f = 450 px, optical axis = body down from "
                         "the mean specific force, no lever arm) over a floor field at z = 0")  # fmt: skip
        else:
            if seq.camera is None or seq.R_cb is None or seq.lever_arm is None:
                raise PipelineError(_no_calibration(seq))
            from dataclasses import replace

            cam = replace(seq.camera, distortion=(0.0, 0.0, 0.0, 0.0))
            R_cb, lever, layout = seq.R_cb, seq.lever_arm, "room"
            notes.append(f"{dataset}: synthetic cam0 observations (real intrinsics, undistorted pixels, T_BS) of "
                         "points on the walls, floor and ceiling of a box room around the flight volume")  # fmt: skip
        along = synthetic_along(seq.truth, kf_t, cam, R_cb, lever, layout=layout, max_features=max_features,
                                pixel_sigma=sigma, seed=seed, min_triplets=min_triplets, updates=updates,
                                blackout=bl, min_baseline=min_baseline)  # fmt: skip
        schedule, info = along.schedule, along.info
        extra["landmarks"] = int(len(along.landmarks))
    else:
        from jaxnav.sim.along import build_schedule, to_filter_schedule

        if features == "tracks":
            cam, R_cb, lever = tracks.camera, tracks.R_cb, tracks.lever_arm
            if cam is None or R_cb is None or lever is None:
                raise PipelineError(f"{tracks.source}: no camera intrinsics/extrinsics in the tracks file")
            pos = np.array([tracks.nearest_frame(float(x)) for x in kf_t])
            K_ = cam.K

            def triplet(i1: int, i2: int, k: int) -> np.ndarray:
                ids, xy = tracks.common(int(pos[i1]), int(pos[i2]), int(pos[k]))
                return xy @ K_[:2, :2].T + K_[:2, 2]

        elif features == "images":
            triplet, cam, R_cb, lever = _image_triplets(seq, kf_t, max_features, cache_dir, say, descriptor)
        else:  # rendered
            triplet, cam, R_cb, lever = _rendered_triplets(seq, dataset, kf_t, max_features, cache_dir, say,
                                                           descriptor)  # fmt: skip
        centres = at.p + np.einsum("kij,j->ki", at.C, np.asarray(lever))
        loop = None
        if updates != "sequential":
            if features == "tracks":
                raise PipelineError("--updates both needs synthetic, images or rendered features")
            loop = centre_loop_finder(centres, at.C @ np.asarray(R_cb), kf_t, min_age=loop_min_age)
        arrays, info = build_schedule(K, max_features, triplet, min_triplets=min_triplets, centres=centres,
                                      min_baseline=min_baseline, blackout=bl, loop=loop)  # fmt: skip
        schedule = to_filter_schedule(arrays)
    camera = filter_camera_from(cam, R_cb, lever)
    inputs, iv, imu_notes = filter_inputs_from_sequence(seq, kf_t, schedule, camera, pad_to=pad_to)
    notes += imu_notes
    import jax.numpy as jnp

    noise = FilterNoise(sequence_noise(seq, scale=imu_noise_scale), jnp.asarray(float(sigma)))
    if seq.imu_noise is None:
        notes.append("IMU noise: no sensor figures in the dataset; jaxnav.pipeline defaults used")
    extra.update({
        "pixel_sigma_px": float(sigma), "max_features": int(max_features), "updates": updates,
        "descriptor": descriptor if features in ("images", "rendered") else None,
        "imu_steps_per_interval_max": int(iv.dts.shape[1]), "imu_steps_per_interval_min": int(iv.counts.min()),
        "scheduled_sequential": int(np.asarray(schedule.do_seq).sum()),
        "scheduled_loop": int(np.asarray(schedule.do_loop).sum()), "skipped_triplets": dict(info.skipped),
        "zero_feature_keyframes": int(bl.sum()) if bl is not None else 0,
    })  # fmt: skip
    return Prepared(seq.name, dataset, features, seq, kf_t, inputs, noise, at.p, at.valid, iv, notes, extra)


def centre_loop_finder(
    centres: np.ndarray, R_nc: np.ndarray, kf_t: np.ndarray, *, min_age: float = 10.0, interval: float = 2.0,
    max_angle_deg: float = 30.0, max_offset: float = 0.35,
) -> Callable[[int], tuple[int, int] | None]:  # fmt: skip
    """Loop pairs for image features by revisit of the true camera pose (an oracle for place
    recognition, as landmark ids are for synthetic features; MATH.md §10): for keyframe ``k``,
    the consecutive pairs ``(i, i+1)`` at least ``min_age`` s older whose optical axes are
    within ``max_angle_deg`` of keyframe ``k``'s and whose centres are within ``max_offset``
    times keyframe ``k``'s height (``|z|``, the depth of a ground scene below a downward
    camera) of its centre horizontally, so that the three views overlap.  Among those, the
    pair farthest from keyframe ``k`` (a third view on top of the first two is
    near-degenerate).  At most one loop every ``interval`` s; call with increasing ``k``.

    Args:
        centres: ``(K, 3)`` camera centres (n, m).  R_nc: ``(K, 3, 3)`` camera-to-navigation
            rotations (``C_b^n C_c^b``).  kf_t: ``(K,)`` keyframe times (s).
    """
    K = len(kf_t)
    axis = R_nc[:, :, 2]  # optical axes in n
    height = np.maximum(np.abs(centres[:, 2]), 0.1)
    cos_max = math.cos(math.radians(max_angle_deg))
    state = {"last": -math.inf}

    def find(k: int) -> tuple[int, int] | None:
        if kf_t[k] - state["last"] < interval - 1e-9:
            return None
        best, best_d = None, -1.0
        for i in range(K - 1):
            if kf_t[k] - kf_t[i + 1] < min_age:
                break
            d = max(np.linalg.norm((centres[j] - centres[k])[:2]) / height[k] for j in (i, i + 1))
            if d > max_offset or min(axis[j] @ axis[k] for j in (i, i + 1)) < cos_max:
                continue
            if d > best_d:
                best, best_d = i, d
        if best is None:
            return None
        state["last"] = float(kf_t[k])
        return (best, best + 1)

    return find


def _image_triplets(seq, kf_t, max_features, cache_dir, say, descriptor="sift"):  # noqa: ANN001, ANN202
    """Triplet function over an EuRoC ASL folder's cam0 images (:class:`jaxnav.vision.FrontEnd`)."""
    from jaxnav.vision import Frame, FrontEnd, FrontEndConfig

    if not seq.image_files or seq.cam_t is None:
        raise PipelineError(f"{seq.name}: --features images needs an ASL folder with cam0/data.csv and images")
    if seq.camera is None or seq.R_cb is None or seq.lever_arm is None:
        raise PipelineError(_no_calibration(seq))
    cam_t = np.asarray(seq.cam_t)
    frames = []
    for x in kf_t:
        j = int(np.argmin(np.abs(cam_t - x)))
        path = Path(seq.image_files[j])
        if not path.is_file():
            raise PipelineError(f"{seq.name}: image {path} is missing")
        frames.append(Frame(frame_id=path.stem, path=path, time=float(cam_t[j])))
    fe = FrontEnd(
        config=FrontEndConfig(descriptor=descriptor), camera=seq.camera, dataset=seq.name, cache_dir=cache_dir
    )
    say(f"front end on {len(frames)} keyframe images (cached in {fe.cache.root if fe.cache else 'memory'})")
    from dataclasses import replace

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        uv, mask, _ = fe.triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        return uv[mask]

    return triplet, replace(seq.camera, distortion=(0.0, 0.0, 0.0, 0.0)), seq.R_cb, seq.lever_arm


def _rendered_triplets(seq, dataset, kf_t, max_features, cache_dir, say, descriptor="sift"):  # noqa: ANN001, ANN202
    """Triplet function over rendered downward views of a textured floor along the truth."""
    from jaxnav.camera import PinholeCamera
    from jaxnav.sim.along import downward_R_cb, interpolate_truth
    from jaxnav.vision import Frame, FrontEnd, FrontEndConfig, grace_hopper_texture, render_view

    if dataset != "sfly":
        raise PipelineError("--features rendered is for sfly (a downward camera over a textured floor)")
    cam = PinholeCamera(fx=450.0, fy=450.0, cx=375.5, cy=239.5, width=752, height=480)
    R_cb = downward_R_cb(seq.accel)
    lever = np.zeros(3)
    at = interpolate_truth(seq.truth, kf_t)
    tex = grace_hopper_texture()
    # texture pixel size near the ground sampling distance at the mean height (no aliasing)
    m_per_px = float(np.mean(at.p[:, 2])) / cam.fx * 1.5
    frames = []
    for k in range(len(kf_t)):
        img = render_view(tex, m_per_px, cam, at.C[k] @ R_cb, at.p[k], noise_sigma=2.0, rng=np.random.default_rng(k))
        frames.append(Frame(frame_id=f"{seq.name}-{kf_t[k]:.4f}", image=img, time=float(kf_t[k])))
    fe = FrontEnd(
        config=FrontEndConfig(descriptor=descriptor), camera=cam, dataset=f"{seq.name}-rendered", cache_dir=cache_dir
    )
    say(f"rendered {len(frames)} views; front end (cached)")

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        uv, mask, _ = fe.triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        return uv[mask]

    return triplet, cam, R_cb, lever


# ---- running ---------------------------------------------------------------------------------


@dataclass
class MethodResult:
    """One method on one sequence."""

    method: str
    out: FilterOutput
    p: np.ndarray  # (K, 3)
    C: np.ndarray  # (K, 3, 3)
    pos_err: np.ndarray  # (K,) m, NaN where no truth
    features: np.ndarray  # (K,) features handed to the sequential/loop updates that ran
    used: np.ndarray  # (K,) features that passed the gate
    ran: np.ndarray  # (K,) an update ran
    update_ms: np.ndarray  # (n_updates,) per-update wall time, ms
    update_k: np.ndarray  # keyframes of update_ms
    run_s: float
    finite: bool


def _config(method: str, updates: str = "sequential", **kw: object):  # noqa: ANN202
    from jaxnav.filter import FilterConfig

    return FilterConfig(method=method, updates=updates, **kw)  # type: ignore[arg-type]


_UPDATE_FNS: dict = {}


def _update_fn(cfg):  # noqa: ANN001, ANN202
    import jax

    from jaxnav.filter import triplet_update

    if cfg not in _UPDATE_FNS:
        _UPDATE_FNS[cfg] = jax.jit(lambda *a: triplet_update(cfg, *a))
    return _UPDATE_FNS[cfg]


def time_updates(prep: Prepared, cfg, out, *, max_updates: int | None = None) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Wall time (ms) of each scheduled sequential update, alone (module docstring).

    The update (:func:`jaxnav.filter.triplet_update`, the filter's own) is evaluated at the
    filter's prior state at that keyframe (``nav_prior``) with the stored keyframe poses and a
    joint prior built from the keyframe covariances, so its inputs are realistic; its cost
    does not depend on the values.  Returns ``(ms (U,), keyframes (U,))``.
    """
    import jax
    import jax.numpy as jnp

    if cfg.method == "ins":
        return np.zeros(0), np.zeros(0, np.int64)
    sched = prep.inputs.schedule
    ks = np.nonzero(np.asarray(sched.do_seq))[0]
    if max_updates is not None:
        ks = ks[:max_updates]
    if len(ks) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    f = _update_fn(cfg)
    P = jnp.asarray(out.P)
    pose = np.array([0, 1, 2, 6, 7, 8])

    def args(k: int) -> tuple:
        i1, i2 = (int(x) for x in np.asarray(sched.seq_idx[k]))
        joint = jax.scipy.linalg.block_diag(P[k - 1], P[i2][pose][:, pose], P[i1][pose][:, pose])
        nav = jax.tree.map(lambda a: a[k], out.nav_prior)
        return (prep.inputs.camera, jnp.asarray(prep.noise.pixel_sigma), nav, joint,
                jnp.asarray(out.nav.p)[jnp.array([i1, i2])], jnp.asarray(out.nav.C)[jnp.array([i1, i2])],
                sched.seq_uv[k], sched.seq_mask[k])  # fmt: skip

    jax.block_until_ready(f(*args(int(ks[0]))))  # compile and warm up
    jax.block_until_ready(f(*args(int(ks[0]))))
    ms = []
    for k in ks:
        a = args(int(k))
        jax.block_until_ready(a)
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.asarray(ms), ks


def run_method(
    prep: Prepared, method: str, *, timing: bool = True, max_timed: int | None = None, config: dict | None = None
) -> MethodResult:
    """Run one method on prepared inputs (and time its updates, see :func:`time_updates`);
    ``config``: further :class:`~jaxnav.filter.FilterConfig` fields (e.g. the linearization)."""
    import jax

    from jaxnav.filter import run_filter

    cfg = _config(method, prep.extra.get("updates", "sequential"), **(config or {}))
    t0 = time.perf_counter()
    out = jax.block_until_ready(run_filter(prep.inputs, cfg, prep.noise))
    run_s = time.perf_counter() - t0
    p = np.asarray(out.nav.p)
    C = np.asarray(out.nav.C)
    err = np.linalg.norm(p - prep.truth_p, axis=1)
    err = np.where(prep.truth_valid, err, np.nan)
    dof = np.asarray(out.dof)
    ran = np.asarray((dof > 0).any(axis=1))
    sched = prep.inputs.schedule
    handed = np.asarray(sched.seq_mask).sum(1) * np.asarray(sched.do_seq) + np.asarray(sched.loop_mask).sum(
        1
    ) * np.asarray(sched.do_loop)
    feats = np.where(ran, handed, 0) if method != "ins" else np.zeros(len(p), np.int64)
    used = np.asarray(out.used).sum(axis=1)
    ms, ks = time_updates(prep, cfg, out, max_updates=max_timed) if timing else (np.zeros(0), np.zeros(0, np.int64))
    finite = bool(np.all(np.asarray(out.finite))) and bool(np.all(np.isfinite(p)))
    return MethodResult(method, out, p, C, err, feats, used, ran, ms, ks, run_s, finite)


def summarize(prep: Prepared, r: MethodResult) -> dict:
    """The per-method entry of ``report.json``."""
    from jaxnav.metrics import ate

    v = prep.truth_valid & np.all(np.isfinite(r.p), axis=1)
    entry: dict = {"all_finite": r.finite, "keyframes_with_truth": int(v.sum())}
    if v.sum() >= 3 and r.finite:
        entry["ate_rmse_m"] = ate(r.p[v], prep.truth_p[v], align="none").rmse
        entry["ate_rmse_se3_m"] = ate(r.p[v], prep.truth_p[v], align="se3").rmse
        last = int(np.nonzero(v)[0][-1])
        entry["final_position_error_m"] = float(r.pos_err[last])
    else:
        entry.update(ate_rmse_m=None, ate_rmse_se3_m=None, final_position_error_m=None)
    n_upd = int(r.ran.sum())
    entry["updates"] = n_upd
    entry["features_per_update_mean"] = float(r.features[r.ran].mean()) if n_upd else 0.0
    entry["features_used_per_update_mean"] = float(r.used[r.ran].mean()) if n_upd else 0.0
    if len(r.update_ms):
        entry["update_time_ms_median"] = float(np.median(r.update_ms))
        entry["update_time_ms_max"] = float(np.max(r.update_ms))
    else:
        entry["update_time_ms_median"] = entry["update_time_ms_max"] = None
    entry["filter_run_s"] = r.run_s
    resp = np.asarray(r.out.response)[np.asarray(r.out.dof) > 0]
    entry["joint_test_responses"] = {"inflated": int(np.sum(resp == 1)), "skipped": int(np.sum(resp == 2))}
    return entry


def run_pipeline(prep: Prepared, methods: tuple[str, ...] = METHODS, *, timing: bool = True,
                 progress=None) -> dict[str, MethodResult]:  # noqa: ANN001  # fmt: skip
    """Every method on the same inputs."""
    say = progress or (lambda msg: None)
    res = {}
    for m in methods:
        if m not in METHODS:
            raise PipelineError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
        t0 = time.perf_counter()
        res[m] = run_method(prep, m, timing=timing)
        e = summarize(prep, res[m])
        ate_s = "n/a" if e["ate_rmse_m"] is None else f"{e['ate_rmse_m']:.3f} m"
        say(f"{m}: ATE {ate_s}, {e['updates']} updates ({time.perf_counter() - t0:.1f} s)")
    return res


# ---- outputs ---------------------------------------------------------------------------------


def report_dict(prep: Prepared, results: dict[str, MethodResult]) -> dict:
    """The content of ``report.json``."""
    from jaxnav.types import ImuNoise

    n: ImuNoise = prep.noise.imu
    return {
        "dataset": prep.dataset,
        "sequence": prep.name,
        "features": prep.features,
        "keyframes": int(len(prep.kf_t)),
        "t_start_s": float(prep.kf_t[0]),
        "t_end_s": float(prep.kf_t[-1]),
        "duration_s": float(prep.kf_t[-1] - prep.kf_t[0]),
        "imu_noise": {
            "sigma_a": float(n.sigma_a),
            "sigma_g": float(n.sigma_g),
            "sigma_ba": float(n.sigma_ba),
            "sigma_bg": float(n.sigma_bg),
        },  # fmt: skip
        "initial_sigma": np.sqrt(np.diag(np.asarray(prep.inputs.P0))).tolist(),
        **prep.extra,
        "update_time_definition": "wall time of one separately jitted triplet update (jaxnav.filter.triplet_update) "
        "per scheduled keyframe after a warm-up call, block_until_ready; excludes IMU propagation",
        "methods": {m: summarize(prep, r) for m, r in results.items()},
        "notes": prep.notes,
    }


def write_outputs(out: Path, prep: Prepared, results: dict[str, MethodResult]) -> dict:
    """``report.json``, ``trajectory_<method>.tum``, ``truth.tum`` and the figures in ``out``."""
    from jaxnav.metrics import write_tum
    from jaxnav.sim.along import quat_xyzw_from_dcm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = report_dict(prep, results)
    for m, r in results.items():
        if r.finite:
            write_tum(out / f"trajectory_{m}.tum", prep.kf_t, r.p, quat_xyzw_from_dcm(r.C))
    from jaxnav.sim.along import interpolate_truth

    assert prep.seq.truth is not None
    at = interpolate_truth(prep.seq.truth, prep.kf_t)
    v = at.valid
    write_tum(out / "truth.tum", prep.kf_t[v], at.p[v], quat_xyzw_from_dcm(at.C[v]))
    plot_figures(out, prep, results)
    with open(out / "report.json", "w") as fh:
        json.dump(rep, fh, indent=2, default=_json_default)
    return rep


def plot_figures(out: Path, prep: Prepared, results: dict[str, MethodResult]) -> list[Path]:
    """Figures like the paper's 5-7: matched features per update, time per update, and the
    position error against time for INS only, three-view and trifocal (and epipolar)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = prep.kf_t - prep.kf_t[0]
    col = {"ins": "C0", "epipolar": "C1", "threeview": "C2", "trifocal": "C3"}
    paths = []
    aided = [m for m in ("threeview", "trifocal", "epipolar") if m in results]
    fig, ax = plt.subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        ax.plot(t[r.ran], r.features[r.ran], ".", ms=4, color=col[m], label=f"{m}: handed in")
        ax.plot(t[r.ran], r.used[r.ran], "-", lw=0.8, color=col[m], label=f"{m}: passed the gate")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("features per update")
    ax.set_title(f"{prep.name}: matched features per update ({prep.features})")
    ax.grid(alpha=0.3)
    if aided:
        ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / "features_per_update.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for m in aided:
        r = results[m]
        if len(r.update_ms):
            ax.plot(t[r.update_k], r.update_ms, ".", ms=4, color=col[m], label=m)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("update time [ms]")
    ax.set_title(f"{prep.name}: computation time per update (one jitted update, CPU)")
    ax.grid(alpha=0.3)
    if any(len(results[m].update_ms) for m in aided):
        ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "update_time.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for name in ("ins", "epipolar", "threeview", "trifocal"):
        if name in results and results[name].finite:
            ax.semilogy(t, np.maximum(results[name].pos_err, 1e-4), lw=1.2, color=col[name], label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m]")
    ax.set_title(f"{prep.name}: position error (no alignment)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "position_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


# ---- loading and the command line ------------------------------------------------------------


def load_dataset(dataset: str, path: str, *, drop_bad_rows: bool = False, groundtruth: str | None = None):  # noqa: ANN201
    """``(Sequence, FeatureTracks or None)`` of ``jaxnav run <dataset> PATH``.

    ``PATH`` is a folder or file of the dataset, or the word ``shared`` (the shared copy;
    euroc/tumvi also take a shared sequence name such as ``V1_01`` or ``room1``).  Every
    reader error becomes a :class:`PipelineError`.
    """
    from jaxnav.datasets import DataError

    try:
        return _load(dataset, path, drop_bad_rows, groundtruth)
    except (DataError, FileNotFoundError, OSError) as e:
        raise PipelineError(str(e)) from None


def _load(dataset: str, path: str, drop_bad_rows: bool, groundtruth: str | None):  # noqa: ANN202
    from jaxnav import datasets as ds

    p = Path(path)
    if dataset == "euroc":
        if path in ds.SHARED_EUROC or path == "shared":
            return ds.load_shared_euroc("V1_01" if path == "shared" else path), None
        if not p.exists():
            raise PipelineError(f"EuRoC: {p} does not exist (give an ASL folder holding mav0/, or a shared name "
                                f"{', '.join(sorted(ds.SHARED_EUROC))})")  # fmt: skip
        seq = ds.read_euroc_asl(p, drop_bad_rows=drop_bad_rows)
    elif dataset == "tumvi":
        if path in ds.SHARED_TUMVI or path == "shared":
            return ds.load_shared_tumvi("room1" if path == "shared" else path), None
        if not p.exists():
            raise PipelineError(f"TUM-VI: {p} does not exist (an export folder holding mav0/, or room1..room6)")
        seq = ds.read_tumvi(p, drop_bad_rows=drop_bad_rows)
    elif dataset == "sfly":
        folder = None if path in ("shared", "1LoopDown") else p
        if folder is not None and not folder.is_dir():
            raise PipelineError(
                f"sFly: {folder} is not a folder (it must hold imu_1loopDown.txt and vicon_1loopDown.txt)"
            )
        seq = ds.read_sfly(folder, drop_bad_rows=drop_bad_rows, truth_frame="imu")
    elif dataset == "eqvio":
        if path == "shared":
            seq, tracks = ds.load_shared_eqvio()
        else:
            if not p.is_file():
                raise PipelineError(f"EqVIO: {p} is not a file (the eqvio_processed CSV)")
            seq, tracks = ds.read_eqvio(p, drop_bad_rows=drop_bad_rows)
            gt = Path(groundtruth) if groundtruth else None
            if gt is None and p.resolve() == (ds.data_root() / ds.eqvio.SHARED_EQVIO).resolve():
                gt = ds.data_root() / ds.eqvio.SHARED_EQVIO_TRUTH
            if gt is not None:
                seq.truth = ds.read_groundtruth(gt)
        if seq.imu_noise is None:
            seq.imu_noise = _adis16448_noise()
            seq.notes.append("IMU noise: EuRoC ADIS16448 figures (imu0/sensor.yaml values; the EqVIO file has none)")
        return seq, tracks
    else:
        raise PipelineError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if groundtruth:
        seq.truth = ds.read_groundtruth(groundtruth, drop_bad_rows=drop_bad_rows)
    return seq, None


def add_run_parser(subparsers) -> argparse.ArgumentParser:  # noqa: ANN001
    """Add ``run`` to a ``jaxnav`` sub-command parser set."""
    r = subparsers.add_parser("run", help="run every method on a real sequence (real IMU and ground truth)")
    r.add_argument("dataset", choices=DATASETS, help="euroc, tumvi, sfly or eqvio")
    r.add_argument("path", help="dataset folder or file, or 'shared' (euroc/tumvi: also V1_01, room1, ...)")
    r.add_argument(
        "--method", default="all", help="all (default) or a comma list of ins, epipolar, threeview, trifocal"
    )
    r.add_argument(
        "--features",
        default=None,
        choices=FEATURES,
        help="synthetic (default; tracks for eqvio), tracks, images (EuRoC ASL images), rendered (sfly)",
    )
    r.add_argument(
        "--start",
        default="auto",
        help="seconds to skip after the start of IMU and truth, or auto (default: 0.25 s before the motion onset)",
    )
    r.add_argument("--duration", type=float, default=None, help="seconds to process (default: all)")
    r.add_argument(
        "--keyframe-every",
        type=int,
        default=None,
        help="listed camera frames per keyframe (default: 0.2 s apart at the median interval of the frame times, "
        "e.g. 10 at 50 Hz, 4 at 20 Hz, 2 at 10 Hz)",
    )
    r.add_argument("--max-features", type=int, default=48, help="feature slots per update (default 48)")
    r.add_argument("--pixel-sigma", type=float, default=None, help="image noise, px (1; 1.5 for real features)")
    r.add_argument(
        "--updates",
        default="sequential",
        choices=("sequential", "both"),
        help="sequential triplets, or also loop triplets where the sequence revisits a place",
    )
    r.add_argument(
        "--descriptor",
        default="sift",
        choices=("sift", "icimgp"),
        help="descriptor for --features images/rendered (icimgp: the reconstruction in jaxnav.vision.icimgp)",
    )
    r.add_argument("--loop-min-age", type=float, default=10.0, help="a loop pair is at least this many s older")
    r.add_argument("--imu-noise-scale", type=float, default=1.0, help="multiply the IMU noise densities")
    r.add_argument("--groundtruth", default=None, help="ground-truth file overriding the dataset's")
    r.add_argument("--drop-bad-rows", action="store_true", help="drop malformed data rows instead of stopping")
    r.add_argument("--no-timing", action="store_true", help="skip the per-update timing")
    r.add_argument("--seed", type=int, default=0, help="seed of the synthetic landmarks and pixel noise")
    r.add_argument("--out", default=None, help="output folder (default runs/run-<dataset>-<time>)")
    r.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    add_cache_argument(r)
    r.set_defaults(func=cmd_run)
    return r


def cmd_run(args: argparse.Namespace) -> int:
    """``jaxnav run``: load, prepare, run every method, write report, trajectories, figures."""
    from datetime import datetime

    cache = configure_jax(args)
    methods = METHODS if args.method == "all" else tuple(m.strip() for m in args.method.split(","))
    for m in methods:
        if m not in METHODS:
            raise SystemExit(f"jaxnav: --method {m!r}: choose 'all' or a comma list of {', '.join(METHODS)}")
    if args.duration is not None and args.duration <= 0:
        raise SystemExit("jaxnav: --duration must be positive")
    if args.keyframe_every is not None and args.keyframe_every < 1:
        raise SystemExit("jaxnav: --keyframe-every must be at least 1")
    if args.max_features < 1:
        raise SystemExit("jaxnav: --max-features must be at least 1")
    features = args.features or ("tracks" if args.dataset == "eqvio" else "synthetic")
    if str(args.start) == "auto":
        start = None
    else:
        try:
            start = float(args.start)
        except ValueError:
            raise SystemExit(f"jaxnav: --start {args.start!r}: give seconds or 'auto'") from None
        if start < 0:
            raise SystemExit("jaxnav: --start must not be negative")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[jaxnav] {msg} ({time.perf_counter() - t0:.1f} s)", flush=True)

    try:
        seq, tracks = load_dataset(args.dataset, args.path, drop_bad_rows=args.drop_bad_rows,
                                   groundtruth=args.groundtruth)  # fmt: skip
        say(f"read {args.dataset} {seq.name}: {len(seq)} IMU samples over {seq.duration:.1f} s")
        out = Path(args.out) if args.out else Path("runs") / f"run-{args.dataset}-{datetime.now():%Y%m%d-%H%M%S}"
        prepare_out(out, args.force)
        prep = prepare(
            args.dataset, seq, features=features, tracks=tracks, start=start, duration=args.duration,
            keyframe_every=args.keyframe_every, max_features=args.max_features, pixel_sigma=args.pixel_sigma,
            seed=args.seed, updates=args.updates, imu_noise_scale=args.imu_noise_scale, progress=say,
            descriptor=args.descriptor, loop_min_age=args.loop_min_age,
        )  # fmt: skip
    except (ValueError, OSError) as e:  # PipelineError, the readers' DataError, a missing file
        raise SystemExit(f"jaxnav: {e}") from None
    for n in prep.notes:
        if n.startswith("IMU:") or "dropped" in n:
            print(f"[jaxnav] note: {n}", flush=True)
    sk = prep.extra.get("skipped_triplets", {})
    if sk:
        print(f"[jaxnav] triplets not scheduled: {sk}", flush=True)
    prep.extra["compile_cache_dir"] = cache
    results = run_pipeline(prep, methods, timing=not args.no_timing, progress=say)
    bad = [m for m, r in results.items() if not r.finite]
    rep = write_outputs(out, prep, results)
    for m, entry in rep["methods"].items():
        resp = entry.get("joint_test_responses", {})
        if any(resp.values()):
            n_inf, n_skip = resp.get("inflated", 0), resp.get("skipped", 0)
            print(f"[jaxnav] {m}: {n_inf} update(s) failed the joint NIS test and had their image noise inflated, "
                  f"{n_skip} were skipped (FilterConfig.on_inconsistent)", flush=True)  # fmt: skip
    rows = [("method", "ATE [m]", "ATE SE3 [m]", "final [m]", "features", "update ms")]
    for m, entry in rep["methods"].items():
        f = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
        rows.append((m, f(entry["ate_rmse_m"]), f(entry["ate_rmse_se3_m"]), f(entry["final_position_error_m"]),
                     f(entry["features_per_update_mean"], 1), f(entry["update_time_ms_median"], 2)))  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print()
    for k, r in enumerate(rows):
        print("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            print("  ".join("-" * w for w in widths))
    print(f"\n[jaxnav] wrote {out}/report.json, trajectory_*.tum and figures ({time.perf_counter() - t0:.1f} s)")
    if bad:
        print(f"[jaxnav] warning: non-finite output for {', '.join(bad)} (no trajectory written)", file=sys.stderr)
        return 1
    return 0


__all__ = [
    "DATASETS",
    "FEATURES",
    "METHODS",
    "ImuIntervals",
    "MethodResult",
    "PipelineError",
    "Prepared",
    "add_run_parser",
    "camera_times",
    "clean_imu",
    "cmd_run",
    "filter_camera_from",
    "filter_inputs_from_sequence",
    "imu_intervals",
    "initial_covariance",
    "initial_state",
    "load_dataset",
    "motion_onset",
    "plot_figures",
    "prepare",
    "report_dict",
    "run_method",
    "run_pipeline",
    "select_keyframes",
    "sequence_noise",
    "summarize",
    "time_updates",
    "write_outputs",
]
