"""Keyframes and per-source defaults of ``jaxnav run``: the camera times, which of them are
keyframes (:data:`KEYFRAME_SPACING_S` apart from the listed frame times), the motion onset
a run starts from, fault-injection blackouts, and the default slots and image noise per
feature source.  Used by :func:`jaxnav.episodes.real.prepare`."""

from __future__ import annotations

import numpy as np

from jaxnav.episodes.load import PipelineError

KEYFRAME_SPACING_S = 0.2  # default keyframe spacing (the paper's 5 Hz), s

#: 1LoopDown has no camera; the paper's was a 50 Hz downward camera.  This one is an MT9V034-
#: class 752 x 480 sensor (as on EuRoC) with f = 450 px (a 79° horizontal field of view).
SFLY_CAMERA_RATE_HZ = 50.0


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


def blackout_mask(kf_t: np.ndarray, windows: list[tuple[float, float]] | None) -> np.ndarray | None:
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


def default_max_features(features: str) -> int:
    """Feature slots per update when none are asked for: 150 for real images (the bucketed
    KLT or SIFT triplets of EuRoC number 300-450 per update, and the update's cost is linear
    in the slots), 48 for every other source."""
    return 150 if features == "images" else 48


def default_pixel_sigma(features: str, frontend: str | None = None) -> float:
    """Image noise σ (px) when none is given.

    * ``images`` with the KLT front end: 0.3 px, the noise of the 1-dof epipolar residual of
      the real MH_05 part 1 tracks (NIS/dof 1.02 at 0.3 px with the datasheet IMU; no truth
      used); the renders' known-truth KLT error is smaller (median 0.19-0.24 px of the 2-D
      error, ``tests/test_vision.py``).
    * ``images`` with descriptors, and real ``tracks``: 1.5 px.
    * ``synthetic`` and ``rendered``: 1 px (the simulated noise).
    """
    if features == "images":
        return 0.3 if frontend in (None, "klt") else 1.5
    return 1.5 if features == "tracks" else 1.0


__all__ = [
    "KEYFRAME_SPACING_S",
    "SFLY_CAMERA_RATE_HZ",
    "blackout_mask",
    "camera_times",
    "default_keyframe_every",
    "default_max_features",
    "default_pixel_sigma",
    "motion_onset",
    "select_keyframes",
]
