"""EuRoC MAV readers: ASL folders, ground-truth files and the shared EuRoC copies.

EuRoC conventions (Burri et al. 2016; ``../shared/data/euroc_imu_groundtruth/README.md``):

* IMU ``mav0/imu0/data.csv``: ``t [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s²]`` in
  the IMU frame, which is the body frame b; specific force.
* Ground truth ``mav0/state_groundtruth_estimate0/data.csv``: ``t [ns], p xyz [m],
  q w,x,y,z (body to world), v xyz [m/s], b_w xyz [rad/s], b_a xyz [m/s²]``; world z up.
* OpenVINS ground-truth text: ``t [s] tx ty tz qx qy qz qw`` (scalar last).
* ``cam0/sensor.yaml``: ``T_BS`` (camera to body, so ``C_c^b`` and the lever arm ``ℓ^b``),
  pinhole intrinsics ``[fu, fv, cu, cv]`` and radial-tangential distortion.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from jaxnav.camera import PinholeCamera
from jaxnav.datasets._table import DataError, read_table
from jaxnav.datasets._table import ns_to_s as _ns_to_s
from jaxnav.datasets.paths import data_root
from jaxnav.gravity import normal_gravity
from jaxnav.types import GroundTruth, ImuNoise, Sequence

#: Local gravity for the EuRoC sequences (ETH Zurich, about 47.4° N, 430 m), MATH.md O16.
EUROC_GRAVITY = normal_gravity(47.37, 430.0)

#: Names of the sequences in ``../shared/data/euroc_imu_groundtruth`` and their files.
SHARED_EUROC = {
    "MH_01": ("MH01", "MH_01_easy.txt"),
    "MH_03": ("MH03", "MH_03_medium.txt"),
    "MH_04": ("MH04", "MH_04_difficult.csv"),
    "V1_01": ("V101", "V1_01_easy.csv"),
    "V1_02": ("V102", "V1_02_medium.csv"),
    "V1_03": ("V103", "V1_03_difficult.csv"),
    "V2_01": ("V201", "V2_01_easy.csv"),
    "V2_02": ("V202", "V2_02_medium.csv"),
}


def read_euroc_imu(path: str | Path, *, drop_bad_rows: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read an EuRoC IMU CSV; returns ``(t (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s²)``."""
    t, gyro, accel, _ = read_imu_csv(path, drop_bad_rows, "EuRoC IMU")
    return t, gyro, accel


def read_imu_csv(
    path: str | Path, drop_bad_rows: bool, what: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """EuRoC-format IMU CSV (``t [ns], w xyz, a xyz``) plus the list of dropped rows."""
    tab = read_table(path, columns=7, time_unit="ns", drop_bad_rows=drop_bad_rows, what=what)
    return _ns_to_s(tab.time), tab.values[:, 0:3], tab.values[:, 3:6], [f"dropped row {m}" for m in tab.dropped]


def read_euroc_groundtruth(path: str | Path, *, drop_bad_rows: bool = False) -> GroundTruth:
    """Read EuRoC ``state_groundtruth_estimate0/data.csv`` (17 columns, ns time)."""
    return _read_euroc_groundtruth(path, drop_bad_rows)[0]


def _read_euroc_groundtruth(path: str | Path, drop_bad_rows: bool) -> tuple[GroundTruth, list[str]]:
    tab = read_table(path, columns=17, time_unit="ns", drop_bad_rows=drop_bad_rows,
                     what="EuRoC ground truth")  # fmt: skip
    v = tab.values
    gt = GroundTruth(
        t=_ns_to_s(tab.time), p=v[:, 0:3], q_wxyz=unit_quaternions(v[:, 3:7], tab.path, tab.lines),
        v=v[:, 7:10], bg=v[:, 10:13], ba=v[:, 13:16], source=str(tab.path),
    )  # fmt: skip
    return gt, [f"dropped row {m}" for m in tab.dropped]


def read_openvins_groundtruth(path: str | Path, *, drop_bad_rows: bool = False) -> GroundTruth:
    """Read an OpenVINS/TUM ground-truth text file ``t[s] tx ty tz qx qy qz qw``."""
    tab = read_table(path, columns=8, time_unit="s", delimiter=None, drop_bad_rows=drop_bad_rows,
                     what="OpenVINS ground truth")  # fmt: skip
    v = tab.values
    q_xyzw = v[:, 3:7]
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    q_wxyz = unit_quaternions(q_wxyz, tab.path, tab.lines)
    return GroundTruth(t=tab.time, p=v[:, 0:3], q_wxyz=q_wxyz, source=str(tab.path))


def read_groundtruth(path: str | Path, *, drop_bad_rows: bool = False) -> GroundTruth:
    """Ground truth by file type: ``.csv`` is EuRoC's format, anything else OpenVINS text."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return read_euroc_groundtruth(path, drop_bad_rows=drop_bad_rows)
    return read_openvins_groundtruth(path, drop_bad_rows=drop_bad_rows)


def read_camera_times(path: str | Path, *, drop_bad_rows: bool = False) -> tuple[np.ndarray, list[str] | None]:
    """Camera frame times from ``cam0/data.csv`` (``t[ns],filename``) or a one-column list.

    Returns ``(t (M,) s, filenames or None)``.  Raises :class:`DataError` naming the file and
    line for a missing file, a non-integer time, a row with other than 1 or 2 columns (or a
    mix of both), time not increasing and an empty file; ``drop_bad_rows=True`` drops such
    rows instead (with a warning each).
    """
    t, names, _ = read_camera_csv(path, drop_bad_rows)
    return t, names


def read_camera_csv(path: str | Path, drop_bad_rows: bool) -> tuple[np.ndarray, list[str] | None, list[str]]:
    """ASL camera ``data.csv`` (``t [ns]`` and optionally an image file name per row): times in s
    ``(N,)``, the file names (``None`` for one column) and the dropped-row notes."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"camera times: file not found: {path}")
    times: list[int] = []
    names: list[str] = []
    dropped: list[str] = []
    ncols: int | None = None

    def bad(lineno: int, msg: str) -> None:
        full = f"{path}:{lineno}: {msg}"
        if not drop_bad_rows:
            raise DataError(f"camera times: {full} (pass drop_bad_rows=True to skip such rows)")
        dropped.append(full)
        warnings.warn(f"camera times: dropped row {full}", stacklevel=3)

    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) not in (1, 2) or (ncols is not None and len(parts) != ncols):
            want = "1 (t [ns]) or 2 (t [ns], filename)" if ncols is None else str(ncols)
            bad(lineno, f"expected {want} columns, found {len(parts)}")
            continue
        try:
            t = int(parts[0])
        except ValueError:
            bad(lineno, f"{parts[0]!r} is not an integer ns time")
            continue
        if times and t <= times[-1]:
            bad(lineno, f"time {t} does not increase (previous row: {times[-1]})")
            continue
        ncols = len(parts)
        times.append(t)
        if len(parts) > 1:
            names.append(parts[1])
    if not times:
        raise DataError(f"camera times: {path}: no rows")
    return _ns_to_s(np.asarray(times)), (names if ncols == 2 else None), [f"dropped row {m}" for m in dropped]


def load_calibration_yaml(path: Path) -> dict:
    """Top-level mapping of an ASL ``sensor.yaml`` (EuRoC, TUM-VI; an OpenCV ``%YAML`` header is
    skipped); :class:`DataError` naming the file if it is absent, not YAML or not a mapping."""
    if not path.is_file():
        raise DataError(f"calibration: file not found: {path}")
    text = path.read_text()
    lines = [ln for ln in text.splitlines() if not ln.startswith("%YAML")]  # OpenCV header
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as e:
        raise DataError(f"calibration: {path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise DataError(f"calibration: {path}: expected a mapping at top level")
    return data


def _field(data: dict, key: str, path: Path, length: int | None = None) -> Any:
    if key not in data:
        raise DataError(f"calibration: {path}: missing field {key!r}")
    val = data[key]
    if length is not None:
        arr = val.get("data") if isinstance(val, dict) else val
        if not isinstance(arr, list) or len(arr) != length:
            raise DataError(f"calibration: {path}: field {key!r} must hold {length} numbers")
    return val


def read_euroc_camera_yaml(path: str | Path) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
    """Read ``cam0/sensor.yaml``: ``(camera, C_c^b (3, 3), lever arm ℓ^b (3,) m)``."""
    path = Path(path)
    d = load_calibration_yaml(path)
    T = np.asarray(_field(d, "T_BS", path, 16)["data"], dtype=np.float64).reshape(4, 4)
    intr = [float(x) for x in _field(d, "intrinsics", path, 4)]
    res = [int(x) for x in _field(d, "resolution", path, 2)]
    model = d.get("camera_model", "pinhole")
    if model != "pinhole":
        raise DataError(f"calibration: {path}: camera_model {model!r} is not supported (pinhole)")
    dist_model = d.get("distortion_model", "radial-tangential")
    coeffs = [float(x) for x in d.get("distortion_coefficients", [0.0, 0.0, 0.0, 0.0])]
    if dist_model not in ("radial-tangential", "radtan") or len(coeffs) != 4:
        raise DataError(
            f"calibration: {path}: expected radial-tangential distortion with 4 coefficients, "
            f"got {dist_model!r} with {len(coeffs)}"
        )
    k1, k2, p1, p2 = coeffs
    cam = PinholeCamera(
        fx=intr[0], fy=intr[1], cx=intr[2], cy=intr[3], width=res[0], height=res[1], distortion=(k1, k2, p1, p2)
    )
    return cam, T[:3, :3].copy(), T[:3, 3].copy()


def read_euroc_imu_yaml(path: str | Path) -> ImuNoise:
    """Read ``imu0/sensor.yaml`` noise figures (Kalibr units, continuous time)."""
    path = Path(path)
    d = load_calibration_yaml(path)
    return ImuNoise(
        sigma_a=float(_field(d, "accelerometer_noise_density", path)),
        sigma_g=float(_field(d, "gyroscope_noise_density", path)),
        sigma_ba=float(_field(d, "accelerometer_random_walk", path)),
        sigma_bg=float(_field(d, "gyroscope_random_walk", path)),
    )


def read_euroc_asl(path: str | Path, *, name: str | None = None, drop_bad_rows: bool = False) -> Sequence:
    """Read an EuRoC ASL folder (the folder holding ``mav0``, or ``mav0`` itself).

    Needs ``imu0/data.csv``; reads, when present, ``state_groundtruth_estimate0/data.csv``,
    ``cam0/data.csv`` (frame times; the images in ``cam0/data/`` need not be there, so a
    folder without them is valid wherever only the frame times are needed),
    ``cam0/sensor.yaml`` and ``imu0/sensor.yaml``.  What is absent is said in
    ``Sequence.notes``.  A present but malformed file raises :class:`DataError` naming the
    file and line (wrong column count, NaN, time not increasing, missing calibration field);
    with ``drop_bad_rows=True`` bad table rows are dropped instead and each one is listed in
    ``Sequence.notes``.
    """
    root = Path(path)
    mav0 = root / "mav0" if (root / "mav0").is_dir() else root
    imu_csv = mav0 / "imu0" / "data.csv"
    if not imu_csv.is_file():
        raise DataError(f"EuRoC ASL folder {root}: expected {imu_csv} (mav0/imu0/data.csv)")
    t, gyro, accel, dropped = read_imu_csv(imu_csv, drop_bad_rows, "EuRoC IMU")
    seq = Sequence(name=name or root.name, t=t, gyro=gyro, accel=accel, gravity=EUROC_GRAVITY)
    seq.notes.extend(dropped)
    gt_csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if gt_csv.is_file():
        seq.truth, dropped = _read_euroc_groundtruth(gt_csv, drop_bad_rows)
        seq.notes.extend(dropped)
    else:
        seq.notes.append(f"no ground truth ({gt_csv} absent)")
    cam_csv = mav0 / "cam0" / "data.csv"
    if cam_csv.is_file():
        seq.cam_t, names, dropped = read_camera_csv(cam_csv, drop_bad_rows)
        seq.notes.extend(dropped)
        if names is not None:
            seq.image_files = [str(mav0 / "cam0" / "data" / n) for n in names]
            if not (mav0 / "cam0" / "data").is_dir():
                seq.notes.append(f"camera frame times only: image folder {mav0 / 'cam0' / 'data'} absent")
    else:
        seq.notes.append(f"no camera frame times ({cam_csv} absent)")
    cam_yaml = mav0 / "cam0" / "sensor.yaml"
    if cam_yaml.is_file():
        seq.camera, seq.R_cb, seq.lever_arm = read_euroc_camera_yaml(cam_yaml)
    else:
        seq.notes.append(f"no camera calibration ({cam_yaml} absent)")
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    if imu_yaml.is_file():
        seq.imu_noise = read_euroc_imu_yaml(imu_yaml)
    else:
        seq.notes.append(f"no IMU noise figures ({imu_yaml} absent)")
    return seq


def load_shared_euroc(sequence: str = "V1_01", *, root: str | Path | None = None,
                      groundtruth: str | None = None) -> Sequence:  # fmt: skip
    """Assemble a EuRoC sequence from the copies in the shared data folder.

    IMU and camera times come from ``euroc_imu_groundtruth/UZ-SLAMLab_ORB_SLAM3``, ground
    truth from ``rpng_open_vins/ov_data/euroc_mav`` (``groundtruth`` overrides the file
    name, e.g. ``"V1_01_easy_original.txt"``), calibration and IMU noise from the
    ``euroc_V1_01_easy_micro`` ``sensor.yaml`` files (EuRoC uses one calibration for all
    sequences).  MH_01's IMU is the reduced-precision copy of ``kalebburnham_IMU-Research``.
    """
    if sequence not in SHARED_EUROC:
        raise ValueError(f"unknown EuRoC sequence {sequence!r}; choose one of {sorted(SHARED_EUROC)}")
    base = data_root(root) / "euroc_imu_groundtruth"
    short, gt_name = SHARED_EUROC[sequence]
    orb = base / "UZ-SLAMLab_ORB_SLAM3" / "Examples" / "Monocular-Inertial"
    if sequence == "MH_01":
        imu_path = base / "kalebburnham_IMU-Research" / "mav0" / "imu0" / "data.csv"
    else:
        imu_path = orb / "EuRoC_IMU" / f"{short}.txt"
    t, gyro, accel = read_euroc_imu(imu_path)
    seq = Sequence(name=sequence, t=t, gyro=gyro, accel=accel, gravity=EUROC_GRAVITY)
    seq.truth = read_groundtruth(base / "rpng_open_vins" / "ov_data" / "euroc_mav" / (groundtruth or gt_name))
    seq.cam_t, _ = read_camera_times(orb / "EuRoC_TimeStamps" / f"{short}.txt")
    micro = data_root(root) / "euroc_V1_01_easy_micro" / "MicroEurocDataset" / "mav0"
    seq.camera, seq.R_cb, seq.lever_arm = read_euroc_camera_yaml(micro / "cam0" / "sensor.yaml")
    seq.imu_noise = read_euroc_imu_yaml(micro / "imu0" / "sensor.yaml")
    return seq


def unit_quaternions(q: np.ndarray, path: Path, lines: np.ndarray | None = None) -> np.ndarray:
    """Normalize ground-truth quaternions ``(N, 4)``; a norm off 1 by more than 1 % is a
    :class:`DataError` naming ``path`` and the line."""
    n = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(n - 1.0) > 1e-2)[0]
    if len(bad):
        where = f"line {lines[bad[0]]}" if lines is not None else f"data row {bad[0] + 1}"
        raise DataError(f"ground truth: {path}: quaternion of {where} has norm {n[bad[0]]:.4f}, expected 1")
    return q / n[:, None]
