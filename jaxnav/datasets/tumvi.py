"""TUM-VI readers (Schubert et al., IROS 2018): IMU, mocap ground truth, frame times, Kalibr calibration.

Formats (``../shared/data/tumvi_room_imu_groundtruth/README.md``; the files' own headers):

* IMU ``mav0/imu0/data.csv`` (EuRoC format): ``t [ns], w_RS_S xyz [rad/s], a_RS_S xyz [m/s²]``,
  specific force and angular rate in the IMU frame S, which is the body frame b.  About
  200 Hz (dt 4.99-5.04 ms; median 5.016 ms).  Bosch BMI160.
* Ground truth ``mav0/mocap0/data.csv`` (``dataset-roomN_512_16.csv`` in the OpenVINS copy):
  ``t [ns], p_RS_R xyz [m], q_RS_R w x y z``: the pose of the IMU S in the mocap world R
  (z up), quaternion **scalar first**, rotating body to world (``C_b^n``).  120 Hz OptiTrack,
  already on the IMU clock.  **It has gaps** (occlusions) up to 3.15 s; the reader reports
  every gap longer than ``max_gap`` in ``Sequence.notes`` (:func:`find_gaps`).
* Camera frame times: ``mav0/cam0/data.csv`` (``t [ns], filename``) or the one-column
  ORB-SLAM3 ``TUM_TimeStamps/dataset-roomN_512.txt``; 20 Hz.
* Calibration, Kalibr ``camchain`` YAML (``kalibr_imucam_chain.yaml``): per camera
  ``T_cam_imu`` (IMU to camera: ``R_ItoC`` and ``p_IinC``), ``intrinsics [fu, fv, cu, cv]``
  px, ``distortion_model: equidistant`` (Kannala-Brandt fisheye) with ``k1..k4`` and
  ``resolution [512, 512]``.  ``T_cam_imu`` is inverted here into jaxnav's camera-to-body
  rotation ``C_c^b = R_ItoCᵀ`` and lever arm ``ℓ^b = −R_ItoCᵀ p_IinC`` (MATH.md §1.2).
* IMU noise, Kalibr ``imu_chain`` YAML (``kalibr_imu_chain.yaml``, key ``imu0``): continuous
  densities, accel 0.0028 m/s²/√Hz, accel walk 0.00086 m/s³/√Hz, gyro 0.00016 rad/s/√Hz,
  gyro walk 2.2e-05 rad/s²/√Hz.

The cameras are fisheyes: :class:`~jaxnav.camera.PinholeCamera` has no equidistant model, so
``Sequence.camera`` holds only the pinhole part (``K``, no distortion) for synthetic
measurements at the real frame times; the full model is in :func:`read_kalibr_camchain`'s
:class:`KalibrCamera` and the notes say so.  There are no images in the shared copy.

Gravity: local normal gravity at TUM Garching (48.26° N, 480 m; an assumption, the files do
not say), about 9.808 m/s².
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.datasets._table import DataError, read_table
from jaxnav.datasets._table import ns_to_s as _ns_to_s
from jaxnav.datasets.euroc import load_calibration_yaml, read_camera_csv, read_imu_csv, unit_quaternions
from jaxnav.datasets.paths import data_root
from jaxnav.gravity import normal_gravity
from jaxnav.types import GroundTruth, ImuNoise, Sequence

#: Local gravity assumed for TUM-VI (TUM Garching, 48.26° N, 480 m), m/s².
TUMVI_GRAVITY = normal_gravity(48.26, 480.0)

#: Room sequences in ``../shared/data/tumvi_room_imu_groundtruth``.
SHARED_TUMVI = ("room1", "room2", "room3", "room4", "room5", "room6")


@dataclass(frozen=True)
class KalibrCamera:
    """One camera of a Kalibr ``camchain`` YAML.

    Attributes:
        camera_model: e.g. ``"pinhole"``.
        intrinsics: ``(fu, fv, cu, cv)`` px.
        distortion_model: ``"equidistant"`` (Kannala-Brandt) or ``"radtan"``.
        distortion: the coefficients (``k1..k4`` for equidistant, ``k1 k2 p1 p2`` for radtan).
        resolution: ``(width, height)`` px.
        T_cam_imu: ``(4, 4)`` homogeneous IMU-to-camera transform (``R_ItoC``, ``p_IinC`` m).
    """

    camera_model: str
    intrinsics: tuple[float, float, float, float]
    distortion_model: str
    distortion: tuple[float, ...]
    resolution: tuple[int, int]
    T_cam_imu: np.ndarray

    @property
    def R_cb(self) -> np.ndarray:
        """Camera-to-body rotation ``C_c^b = R_ItoCᵀ`` ``(3, 3)``."""
        return self.T_cam_imu[:3, :3].T.copy()

    @property
    def lever_arm(self) -> np.ndarray:
        """Optical centre in the body frame ``ℓ^b = −R_ItoCᵀ p_IinC`` ``(3,)`` m."""
        return -self.T_cam_imu[:3, :3].T @ self.T_cam_imu[:3, 3]

    def pinhole(self) -> PinholeCamera:
        """The pinhole part (``K`` and size) without distortion; radtan coefficients are kept."""
        fx, fy, cx, cy = self.intrinsics
        dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        if self.distortion_model in ("radtan", "radial-tangential") and len(self.distortion) == 4:
            d = self.distortion
            dist = (d[0], d[1], d[2], d[3])
        return PinholeCamera(fx=fx, fy=fy, cx=cx, cy=cy, width=self.resolution[0], height=self.resolution[1],
                             distortion=dist)  # fmt: skip


def read_kalibr_camchain(path: str | Path, cam: str = "cam0") -> KalibrCamera:
    """Read camera ``cam`` of a Kalibr ``camchain`` YAML; :class:`DataError` names missing fields."""
    path = Path(path)
    d = load_calibration_yaml(path)
    if cam not in d or not isinstance(d[cam], dict):
        raise DataError(f"calibration: {path}: missing camera {cam!r} (found {sorted(d)})")
    c = d[cam]

    def need(key: str, n: int | None = None) -> list:
        if key not in c:
            raise DataError(f"calibration: {path}: {cam}: missing field {key!r}")
        v = c[key]
        if n is not None and (not isinstance(v, list) or len(v) != n):
            raise DataError(f"calibration: {path}: {cam}: field {key!r} must be a list of {n}")
        return v

    rows = need("T_cam_imu", 4)
    try:
        T = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"calibration: {path}: {cam}: T_cam_imu must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DataError(f"calibration: {path}: {cam}: T_cam_imu must be 4x4 with last row 0 0 0 1")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise DataError(f"calibration: {path}: {cam}: T_cam_imu rotation is not orthonormal")
    intr = [float(x) for x in need("intrinsics", 4)]
    res = [int(x) for x in need("resolution", 2)]
    dist = tuple(float(x) for x in need("distortion_coeffs"))
    model = str(need("distortion_model"))
    if model == "equidistant" and len(dist) != 4:
        raise DataError(f"calibration: {path}: {cam}: equidistant distortion needs 4 coefficients, got {len(dist)}")
    return KalibrCamera(
        camera_model=str(c.get("camera_model", "pinhole")), intrinsics=(intr[0], intr[1], intr[2], intr[3]),
        distortion_model=model, distortion=dist, resolution=(res[0], res[1]), T_cam_imu=T,
    )  # fmt: skip


def read_kalibr_imu(path: str | Path, imu: str = "imu0") -> ImuNoise:
    """IMU noise densities from a Kalibr ``imu_chain`` YAML (``imu0:`` block; Kalibr units)."""
    path = Path(path)
    d = load_calibration_yaml(path)
    block = d.get(imu, d)  # also accept the flat Kalibr imu.yaml
    if not isinstance(block, dict):
        raise DataError(f"calibration: {path}: {imu!r} is not a mapping")
    keys = ("accelerometer_noise_density", "gyroscope_noise_density", "accelerometer_random_walk",
            "gyroscope_random_walk")  # fmt: skip
    for k in keys:
        if k not in block:
            raise DataError(f"calibration: {path}: missing field {k!r}")
    return ImuNoise(
        sigma_a=float(block[keys[0]]), sigma_g=float(block[keys[1]]),
        sigma_ba=float(block[keys[2]]), sigma_bg=float(block[keys[3]]),
    )  # fmt: skip


def read_tumvi_groundtruth(path: str | Path, *, drop_bad_rows: bool = False) -> GroundTruth:
    """Read TUM-VI mocap ground truth: ``t [ns], p xyz [m], q w x y z`` (8 columns, IMU pose in R)."""
    return _read_gt(path, drop_bad_rows)[0]


def _read_gt(path: str | Path, drop_bad_rows: bool) -> tuple[GroundTruth, list[str]]:
    tab = read_table(path, columns=8, time_unit="ns", drop_bad_rows=drop_bad_rows, what="TUM-VI ground truth")
    v = tab.values
    gt = GroundTruth(t=_ns_to_s(tab.time), p=v[:, 0:3], q_wxyz=unit_quaternions(v[:, 3:7], tab.path, tab.lines),
                     source=str(tab.path))  # fmt: skip
    return gt, [f"dropped row {m}" for m in tab.dropped]


def find_gaps(t: np.ndarray, max_gap: float = 0.05) -> np.ndarray:
    """Intervals where consecutive stamps ``t (N,)`` s are more than ``max_gap`` s apart: ``(G, 2)`` s.

    A 1 µs tolerance keeps a gap of exactly ``max_gap`` (six missed 120 Hz samples are 50 ms)
    out regardless of float rounding of nanosecond stamps.
    """
    t = np.asarray(t, dtype=np.float64)
    i = np.nonzero(np.diff(t) > max_gap + 1e-6)[0]
    return np.stack([t[i], t[i + 1]], axis=1) if len(i) else np.zeros((0, 2))


def read_tumvi(
    imu: str | Path,
    *,
    groundtruth: str | Path | None = None,
    cam_times: str | Path | None = None,
    camchain: str | Path | None = None,
    imu_config: str | Path | None = None,
    name: str | None = None,
    drop_bad_rows: bool = False,
    max_gap: float = 0.05,
) -> Sequence:
    """Read a TUM-VI sequence into a :class:`Sequence`.

    Args:
        imu: the IMU CSV, or a TUM-VI export folder (holding ``mav0/``, or ``mav0`` itself),
            in which case ``mav0/imu0/data.csv`` is required and ``mav0/mocap0/data.csv``,
            ``mav0/cam0/data.csv``, ``dso/camchain.yaml`` and ``dso/imu_config.yaml`` are
            used when present (explicit arguments win).
        groundtruth: mocap ground-truth CSV (optional).
        cam_times: camera frame times, ``cam0/data.csv`` or a one-column list (optional).
        camchain: Kalibr camchain YAML for ``cam0`` (optional).
        imu_config: Kalibr IMU YAML with the noise densities (optional).
        name: sequence name (default: from the file or folder name).
        drop_bad_rows: drop malformed table rows (each listed in ``Sequence.notes``) instead
            of raising :class:`DataError`.
        max_gap: ground-truth gaps longer than this (s) are listed in the notes.
    """
    imu = Path(imu)
    if imu.is_dir():
        mav0 = imu / "mav0" if (imu / "mav0").is_dir() else imu
        top = mav0.parent

        def opt(given: str | Path | None, cand: Path) -> Path | None:
            return Path(given) if given is not None else (cand if cand.is_file() else None)

        groundtruth = opt(groundtruth, mav0 / "mocap0" / "data.csv")
        cam_times = opt(cam_times, mav0 / "cam0" / "data.csv")
        camchain = opt(camchain, top / "dso" / "camchain.yaml")
        imu_config = opt(imu_config, top / "dso" / "imu_config.yaml")
        name = name or (top.name if mav0.name == "mav0" else mav0.name)
        imu_csv = mav0 / "imu0" / "data.csv"
        if not imu_csv.is_file():
            raise DataError(f"TUM-VI folder {imu}: expected {imu_csv} (mav0/imu0/data.csv)")
    else:
        imu_csv = imu
        name = name or imu.stem
    t, gyro, accel, dropped = read_imu_csv(imu_csv, drop_bad_rows, "TUM-VI IMU")
    seq = Sequence(name=name, t=t, gyro=gyro, accel=accel, gravity=TUMVI_GRAVITY)
    seq.notes.extend(dropped)
    seq.notes.append(f"gravity {TUMVI_GRAVITY:.4f} m/s² assumed (normal gravity at TUM Garching, 48.26° N, 480 m)")
    if groundtruth is not None:
        seq.truth, dropped = _read_gt(groundtruth, drop_bad_rows)
        seq.notes.extend(dropped)
        gaps = find_gaps(seq.truth.t, max_gap)
        if len(gaps):
            lengths = gaps[:, 1] - gaps[:, 0]
            seq.notes.append(
                f"ground truth has {len(gaps)} gaps > {max_gap * 1e3:.0f} ms (total {lengths.sum():.2f} s, "
                f"largest {lengths.max():.2f} s at t = {gaps[np.argmax(lengths), 0]:.3f} s); interpolate only "
                "across short gaps"
            )
    else:
        seq.notes.append("no ground truth")
    if cam_times is not None:
        seq.cam_t, _, dropped = read_camera_csv(cam_times, drop_bad_rows)
        seq.notes.extend(dropped)
    if camchain is not None:
        kc = read_kalibr_camchain(camchain, "cam0")
        seq.camera, seq.R_cb, seq.lever_arm = kc.pinhole(), kc.R_cb, kc.lever_arm
        if kc.distortion_model not in ("radtan", "radial-tangential"):
            seq.notes.append(
                f"cam0 is a {kc.distortion_model} (fisheye) camera with coefficients {list(kc.distortion)}; "
                "Sequence.camera holds only its pinhole part (K, no distortion): use it for synthetic "
                "measurements, and read_kalibr_camchain() for the full model"
            )
    if imu_config is not None:
        seq.imu_noise = read_kalibr_imu(imu_config)
    return seq


def load_shared_tumvi(name: str = "room1", *, root: str | Path | None = None) -> Sequence:
    """Assemble a TUM-VI room sequence (``"room1"`` .. ``"room6"``, 512_16) from the shared copies.

    IMU and frame times from ``UZ-SLAMLab_ORB_SLAM3/Examples/Monocular-Inertial``
    (``TUM_IMU``, ``TUM_TimeStamps``), ground truth and Kalibr calibration from
    ``rpng_open_vins`` (``ov_data/tum_vi``, ``config/tum_vi``).
    """
    if name not in SHARED_TUMVI:
        raise ValueError(f"unknown TUM-VI sequence {name!r}; choose one of {list(SHARED_TUMVI)}")
    base = data_root(root) / "tumvi_room_imu_groundtruth"
    orb = base / "UZ-SLAMLab_ORB_SLAM3" / "Examples" / "Monocular-Inertial"
    ov = base / "rpng_open_vins"
    return read_tumvi(
        orb / "TUM_IMU" / f"dataset-{name}_512.txt",
        groundtruth=ov / "ov_data" / "tum_vi" / f"dataset-{name}_512_16.csv",
        cam_times=orb / "TUM_TimeStamps" / f"dataset-{name}_512.txt",
        camchain=ov / "config" / "tum_vi" / "kalibr_imucam_chain.yaml",
        imu_config=ov / "config" / "tum_vi" / "kalibr_imu_chain.yaml",
        name=name,
    )
