"""Real-data input of ``jaxnav run``: reading a dataset (:func:`load_dataset`), the error
for unusable input (:class:`PipelineError`), and the IMU between keyframes (cleaning, and
splitting exactly at the keyframe times: :func:`clean_imu`, :func:`imu_intervals`); the first
room of :func:`jaxnav.episodes.real.prepare`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxnav.choices import DATASETS

if TYPE_CHECKING:
    from jaxnav.types import Sequence


class PipelineError(ValueError):
    """Unusable input for ``jaxnav run`` (the message says what and where)."""


def no_calibration_message(seq: Sequence) -> str:
    """The error for a sequence without camera calibration, naming the file the reader looked
    for (its note, e.g. ``no camera calibration (<folder>/mav0/cam0/sensor.yaml absent)``)."""
    said = [n for n in seq.notes if "camera calibration" in n]
    where = said[0] if said else "no camera calibration"
    return f"{seq.name}: {where}; cam0 intrinsics and T_BS are needed"


def _adis16448_noise():  # noqa: ANN202
    """EuRoC's ADIS16448 figures (``imu0/sensor.yaml``), for the EqVIO file (EuRoC V1_01's IMU),
    which carries no noise figures of its own."""
    from jaxnav.types import ImuNoise

    return ImuNoise(sigma_a=2.0e-3, sigma_g=1.6968e-4, sigma_ba=3.0e-3, sigma_bg=1.9393e-5)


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
