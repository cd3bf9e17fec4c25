"""Readers of the shared real data (TUM-VI, EqVIO tracks, sFly alignment, EuRoC folders) and their malformed cases.

Expected numbers come from the data folders' READMEs and the files' own headers; tests that
need the data skip without it and fail under ``CI=true`` (``tests.conftest.require_data``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from jaxnav import rotations
from jaxnav.datasets import (
    DataError,
    body_rates_from_attitude,
    find_gaps,
    load_shared_eqvio,
    load_shared_tumvi,
    read_eqvio,
    read_euroc_asl,
    read_euroc_camera_yaml,
    read_euroc_imu,
    read_kalibr_camchain,
    read_sfly,
    read_tumvi,
    sfly_alignment,
)
from jaxnav.datasets.eqvio import EQVIO_COLUMNS, SHARED_EQVIO
from jaxnav.datasets.sfly import SHARED_SFLY, SflyAlignment
from jaxnav.datasets.tumvi import TUMVI_GRAVITY
from jaxnav.types import GroundTruth, Sequence
from tests.conftest import require_data

TUMVI = "tumvi_room_imu_groundtruth"
TUMVI_OV = f"{TUMVI}/rpng_open_vins"

# README table: IMU rows, IMU span s, GT rows, GT span s, gaps > 50 ms, largest gap s,
# cam frames, cam frames inside the GT span, GT path m
TUMVI_README = {
    "room1": (28122, 141.05, 16541, 141.02, 9, 1.06, 2821, 2821, 146.8),
    "room2": (28732, 144.11, 15477, 144.07, 22, 2.49, 2882, 2881, 141.6),
    "room3": (28124, 141.05, 15200, 141.02, 31, 1.99, 2821, 2821, 135.5),
    "room4": (22212, 111.40, 13075, 111.37, 13, 0.48, 2228, 2227, 68.7),
    "room5": (28381, 142.34, 16999, 142.32, 3, 0.17, 2847, 2846, 131.6),
    "room6": (26281, 131.81, 15244, 130.83, 5, 3.15, 2636, 2617, 67.3),
}
# README: mean of R_WB * a (m/s²), z component, nearest GT sample, no bias removed
TUMVI_GRAVITY_Z = {"room1": 9.772, "room2": 9.781, "room3": 9.779, "room4": 9.781, "room5": 9.776, "room6": 9.794}

# TUM-VI.yaml (ORB-SLAM3), IMU.T_b_c1: camera to body, an independent copy of the calibration
T_B_C1 = np.array([
    [-0.9995250378696743, 0.0075019185074052044, -0.02989013031643309, 0.045574835649698026],
    [0.029615343885863205, -0.03439736061393144, -0.998969345370175, -0.071161801837997044],
    [-0.008522328211654736, -0.9993800792498829, 0.03415885127385616, -0.044681254117144367],
])  # fmt: skip


# ---- TUM-VI -------------------------------------------------------------------------------


@pytest.mark.parametrize("room", sorted(TUMVI_README))
def test_shared_tumvi_rooms(room):
    require_data(TUMVI)
    seq = load_shared_tumvi(room)
    n_imu, span_imu, n_gt, span_gt, n_gaps, big_gap, n_cam, n_cam_in, path_len = TUMVI_README[room]
    assert len(seq) == n_imu and abs(seq.duration - span_imu) < 0.011
    assert abs(np.median(np.diff(seq.t)) - 0.005016) < 1e-6
    assert 0.00499 - 1e-5 < np.diff(seq.t).min() and np.diff(seq.t).max() < 0.00504 + 1e-5
    gt = seq.truth
    assert gt is not None and len(gt) == n_gt and abs((gt.t[-1] - gt.t[0]) - span_gt) < 0.011
    np.testing.assert_allclose(np.linalg.norm(gt.q_wxyz, axis=1), 1.0, atol=1e-12)
    assert seq.cam_t is not None and len(seq.cam_t) == n_cam
    assert int(np.sum((seq.cam_t >= gt.t[0]) & (seq.cam_t <= gt.t[-1]))) == n_cam_in
    assert gt.t[0] >= seq.t[0] and gt.t[-1] <= seq.t[-1]  # README: GT span inside the IMU span
    gaps = find_gaps(gt.t, 0.05)
    lengths = gaps[:, 1] - gaps[:, 0]
    assert abs(lengths.max() - big_gap) < 0.006
    # the README counts gaps of exactly 50 ms (6 lost samples) by float rounding: bracket it
    assert len(find_gaps(gt.t, 0.055)) <= n_gaps <= len(find_gaps(gt.t, 0.045))
    assert any(f"{len(gaps)} gaps > 50 ms" in n for n in seq.notes)
    assert abs(np.linalg.norm(np.diff(gt.p, axis=0), axis=1).sum() - path_len) < 0.06
    # body-to-world quaternions, world z up: nearest-sample mean of C a is gravity on +z
    inside = (seq.t >= gt.t[0]) & (seq.t <= gt.t[-1])
    j = np.clip(np.searchsorted(gt.t, seq.t[inside]), 1, len(gt) - 1)
    j = np.where(np.abs(gt.t[j - 1] - seq.t[inside]) < np.abs(gt.t[j] - seq.t[inside]), j - 1, j)
    fa = np.einsum("nij,nj->ni", rotations.quat_wxyz_to_dcm(gt.q_wxyz[j]), seq.accel[inside]).mean(axis=0)
    assert abs(fa[2] - TUMVI_GRAVITY_Z[room]) < 0.005 and np.all(np.abs(fa[:2]) < 0.1)


def test_tumvi_calibration():
    require_data(TUMVI)
    seq = load_shared_tumvi("room1")
    cam = seq.camera
    assert cam is not None and (cam.width, cam.height) == (512, 512)
    assert cam.fx == 190.97847715128717 and cam.cy == 256.8974428996504 and cam.distortion == (0.0, 0.0, 0.0, 0.0)
    # camera-to-body from inverting Kalibr's T_cam_imu equals ORB-SLAM3's T_b_c1
    assert seq.R_cb is not None and seq.lever_arm is not None
    np.testing.assert_allclose(seq.R_cb, T_B_C1[:, :3], atol=1e-12)
    np.testing.assert_allclose(seq.lever_arm, T_B_C1[:, 3], atol=1e-9)
    assert seq.imu_noise is not None
    assert (seq.imu_noise.sigma_a, seq.imu_noise.sigma_ba) == (0.0028, 0.00086)
    assert (seq.imu_noise.sigma_g, seq.imu_noise.sigma_bg) == (0.00016, 2.2e-05)
    kc = read_kalibr_camchain(require_data(f"{TUMVI_OV}/config/tum_vi/kalibr_imucam_chain.yaml"), "cam1")
    assert kc.distortion_model == "equidistant" and kc.distortion[0] == 0.0034003170790442797
    assert any("equidistant" in n for n in seq.notes)
    assert abs(seq.gravity - TUMVI_GRAVITY) < 1e-12 and 9.80 < seq.gravity < 9.815


IMU_HDR = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_x,a_y,a_z\n"
GT_HDR = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n"
CAMCHAIN = """cam0:
  T_cam_imu:
    - [1.0, 0.0, 0.0, 0.1]
    - [0.0, 0.0, -1.0, 0.2]
    - [0.0, 1.0, 0.0, 0.3]
    - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [0.01, 0.002, -0.003, 0.0004]
  distortion_model: equidistant
  intrinsics: [190.0, 191.0, 254.0, 256.0]
  resolution: [512, 512]
"""


def _tumvi_folder(tmp_path: Path, *, gt_rows: list[str] | None = None) -> Path:
    root = tmp_path / "dataset-roomX_512_16"
    for sub in ("imu0", "mocap0", "cam0"):
        (root / "mav0" / sub).mkdir(parents=True)
    (root / "dso").mkdir()
    t0 = 1_520_530_308_000_000_000
    imu = [f"{t0 + 5_000_000 * i},0.1,0.0,0.0,0.0,0.0,9.8" for i in range(40)]
    (root / "mav0" / "imu0" / "data.csv").write_text(IMU_HDR + "\n".join(imu) + "\n")
    if gt_rows is None:
        gt_rows = [f"{t0 + 8_333_000 * i},{0.01 * i},0.0,1.0,1.0,0.0,0.0,0.0" for i in range(20)]
        gt_rows = gt_rows[:8] + gt_rows[15:]  # a 66.7 ms gap
    (root / "mav0" / "mocap0" / "data.csv").write_text(GT_HDR + "\n".join(gt_rows) + "\n")
    cams = [f"{t0 + 50_000_000 * i},{t0 + 50_000_000 * i}.png" for i in range(4)]
    (root / "mav0" / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(cams) + "\n")
    (root / "dso" / "camchain.yaml").write_text(CAMCHAIN)
    return root


def test_tumvi_export_folder(tmp_path):
    root = _tumvi_folder(tmp_path)
    seq = read_tumvi(root)
    assert seq.name == "dataset-roomX_512_16" and len(seq) == 40 and seq.truth is not None and len(seq.truth) == 13
    assert seq.cam_t is not None and len(seq.cam_t) == 4
    assert any("1 gaps > 50 ms" in n for n in seq.notes)
    # T_cam_imu = [R | p]: C_c^b = Rᵀ, ℓ^b = −Rᵀ p
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert seq.R_cb is not None and seq.lever_arm is not None
    np.testing.assert_allclose(seq.R_cb, R.T)
    np.testing.assert_allclose(seq.lever_arm, -R.T @ [0.1, 0.2, 0.3])
    assert seq.camera is not None and seq.camera.fy == 191.0
    assert read_tumvi(root / "mav0").name == "dataset-roomX_512_16"


@pytest.mark.parametrize(
    ("row", "match"),
    [
        ("{t},0.1,0.0,1.0,1.0,0.0,0.0", r"data.csv:5: expected 8 columns, found 7"),
        ("{t},nan,0.0,1.0,1.0,0.0,0.0,0.0", r"data.csv:5: NaN"),
        ("1520530308000000000,0.1,0.0,1.0,1.0,0.0,0.0,0.0", r"data.csv:5: time .* does not increase"),
        ("{t},0.1,0.0,1.0,2.0,0.0,0.0,0.0", r"data.csv: quaternion of line 5 has norm 2"),
    ],
)
def test_tumvi_malformed_groundtruth(tmp_path, row, match):
    t0 = 1_520_530_308_000_000_000
    rows = [f"{t0 + 8_333_000 * i},0.0,0.0,1.0,1.0,0.0,0.0,0.0" for i in range(6)]
    rows[3] = row.format(t=t0 + 8_333_000 * 3)
    root = _tumvi_folder(tmp_path, gt_rows=rows)
    with pytest.raises(DataError, match=match):
        read_tumvi(root)
    if "norm" not in match:  # row-level faults can be dropped, and each one is reported
        seq = read_tumvi(root, drop_bad_rows=True)
        assert seq.truth is not None and len(seq.truth) == 5
        assert any("dropped row" in n and "mocap0/data.csv:5" in n for n in seq.notes)


def test_tumvi_missing_parts(tmp_path):
    with pytest.raises(DataError, match=r"expected .*imu0/data.csv"):
        read_tumvi(tmp_path)
    root = _tumvi_folder(tmp_path)
    (root / "dso" / "camchain.yaml").write_text(CAMCHAIN.replace("  intrinsics: [190.0, 191.0, 254.0, 256.0]\n", ""))
    with pytest.raises(DataError, match=r"camchain.yaml: cam0: missing field 'intrinsics'"):
        read_tumvi(root)
    with pytest.raises(DataError, match=r"missing camera 'cam1'"):
        read_kalibr_camchain(root / "dso" / "camchain.yaml", "cam1")
    (root / "dso" / "camchain.yaml").unlink()
    (root / "mav0" / "mocap0" / "data.csv").unlink()
    seq = read_tumvi(root)
    assert seq.truth is None and seq.camera is None and any("no ground truth" in n for n in seq.notes)
    with pytest.raises(DataError, match="file not found"):
        read_tumvi(root / "nothing.csv")


# ---- EqVIO feature tracks -----------------------------------------------------------------


@pytest.fixture(scope="module")
def eqvio():
    require_data("gtsam_eqvio_V1_01_easy_30s")
    require_data("euroc_imu_groundtruth")
    return load_shared_eqvio()


def test_eqvio_counts_from_readme(eqvio):
    seq, tr = eqvio
    assert len(seq) == 6001 and abs(seq.t[0] - 1403715273.2621) < 1e-4 and abs(seq.t[-1] - 1403715303.2621) < 1e-4
    assert abs(np.median(np.diff(seq.t)) - 0.005) < 1e-6
    assert len(tr) == 601 and abs(np.median(np.diff(tr.t)) - 0.05) < 1e-6 and tr.n_observations == 13316
    assert len(tr.landmark_ids()) == 307
    per_frame = [len(i) for i in tr.ids]
    assert (min(per_frame), int(np.median(per_frame)), max(per_frame)) == (12, 24, 38)
    _, lengths = tr.track_lengths()
    assert (lengths.min(), int(np.median(lengths)), lengths.max()) == (1, 15, 280)
    assert int(np.sum(lengths >= 3)) == 249
    assert tr.meta["t0_abs"] == "1403715273.2621431" and tr.meta["measurement_space"] == "normalized"
    assert seq.cam_t is not None and np.array_equal(seq.cam_t, tr.t)
    assert seq.truth is not None and len(seq.truth) == 601  # README: GT at exactly these frame times
    assert np.abs(seq.truth.t - tr.t).max() < 1e-6


def test_eqvio_calibration_matches_euroc(eqvio):
    seq, tr = eqvio
    cam = tr.camera
    assert cam is not None and (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion == (0.0, 0.0, 0.0, 0.0)  # the coordinates are undistorted
    _, R_cb, lever = read_euroc_camera_yaml(
        require_data("euroc_V1_01_easy_micro/MicroEurocDataset/mav0/cam0/sensor.yaml")
    )
    assert seq.R_cb is not None and seq.lever_arm is not None
    assert np.linalg.norm(rotations.so3_log(R_cb.T @ seq.R_cb)) < 1e-9  # README: 3e-13
    np.testing.assert_allclose(seq.lever_arm, lever, atol=1e-12)
    ids, xy = tr.frame(10)
    np.testing.assert_allclose(np.asarray(cam.pixel_to_normalized(tr.pixels(10))), xy, atol=1e-12)


def test_eqvio_imu_is_euroc_v1_01(eqvio):
    seq, _ = eqvio
    d = require_data("euroc_imu_groundtruth/UZ-SLAMLab_ORB_SLAM3/Examples/Monocular-Inertial/EuRoC_IMU")
    t, gyro, accel = read_euroc_imu(d / "V101.txt")
    i = np.searchsorted(t, seq.t[0] - 1e-6)
    sl = slice(i, i + len(seq))
    assert np.abs(t[sl] - seq.t).max() < 1e-6
    np.testing.assert_allclose(seq.gyro, gyro[sl], atol=1e-12)
    np.testing.assert_allclose(seq.accel, accel[sl], atol=1e-12)


def _sampson_px(tr, truth, R_cb, lever, k1, k2):
    """Sampson distance (px) of the common tracks of two frames under the ground-truth relative pose."""
    C = rotations.quat_wxyz_to_dcm(truth.q_wxyz)
    R1, R2 = C[k1] @ R_cb, C[k2] @ R_cb
    c1, c2 = truth.p[k1] + C[k1] @ lever, truth.p[k2] + C[k2] @ lever
    R21, t21 = R2.T @ R1, R2.T @ (c1 - c2)
    E = np.asarray(rotations.skew(t21)) @ R21
    ids, xy = tr.common(k1, k2, k2)
    x1 = np.c_[xy[:, 0], np.ones(len(ids))]
    x2 = np.c_[xy[:, 1], np.ones(len(ids))]
    Ex1, Etx2 = x1 @ E.T, x2 @ E
    num = np.sum(x2 * Ex1, axis=1)
    return np.abs(num) / np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2) * tr.camera.fx


def test_eqvio_tracks_agree_with_ground_truth_epipolar(eqvio):
    # The frame times are GT times, so the GT pose index equals the frame position.  During the
    # motion (after 6 s) the tracks satisfy the GT epipolar geometry to under a pixel; with the
    # extrinsic rotation taken the wrong way round they do not.
    seq, tr = eqvio
    ks = range(150, 590, 5)
    ok = np.concatenate([_sampson_px(tr, seq.truth, seq.R_cb, seq.lever_arm, k, k + 5) for k in ks])
    wrong = np.concatenate([_sampson_px(tr, seq.truth, seq.R_cb.T, seq.lever_arm, k, k + 5) for k in ks])
    assert len(ok) > 1000
    assert np.median(ok) < 0.5 and np.median(wrong) > 5.0


def test_feature_tracks_common(eqvio):
    _, tr = eqvio
    ids, xy = tr.common(100, 105, 110)
    assert xy.shape == (len(ids), 3, 2) and len(ids) > 5
    for j, k in enumerate((100, 105, 110)):
        fid, fxy = tr.frame(k)
        for n, lid in enumerate(ids):
            np.testing.assert_array_equal(xy[n, j], fxy[list(fid).index(lid)])
    expected = set(tr.ids[100]) & set(tr.ids[105]) & set(tr.ids[110])
    assert set(ids.tolist()) == expected
    far = tr.common(0, 300, 600)
    assert far[1].shape[1:] == (3, 2) and len(far[0]) == len(set(tr.ids[0]) & set(tr.ids[300]) & set(tr.ids[600]))
    assert tr.nearest_frame(tr.t[7] + 0.01) == 7 and tr.nearest_frame(-1.0) == 0 and tr.nearest_frame(1e12) == 600


def _eqvio_row(**cells: object) -> str:
    return ",".join(str(cells.get(c, "")) for c in EQVIO_COLUMNS)


def _eqvio_file(tmp_path: Path, rows: list[str], header: str = ",".join(EQVIO_COLUMNS)) -> Path:
    p = tmp_path / "eqvio.csv"
    p.write_text(header + "\n" + "\n".join(rows) + "\n")
    return p


def _good_eqvio_rows() -> list[str]:
    rows = [_eqvio_row(row_type="meta", key="measurement_space", value="normalized")]
    for k in range(3):
        t = 100.0 + 0.05 * k
        rows += [_eqvio_row(row_type="vision_feature", t_abs=t, seq=11 * k, frame_idx=k, landmark_id=lid,
                            u_norm=0.1 * lid, v_norm=-0.1 * k) for lid in (1, 2, 3)]  # fmt: skip
        rows += [_eqvio_row(row_type="imu", t_abs=t + 0.005 * i, seq=11 * k + 1 + i, gx=0.1, gy=0.0, gz=0.0,
                            ax=0.0, ay=0.0, az=9.8) for i in range(10)]  # fmt: skip
    return rows


def test_eqvio_small_file(tmp_path):
    seq, tr = read_eqvio(_eqvio_file(tmp_path, _good_eqvio_rows()))
    assert len(seq) == 30 and len(tr) == 3 and tr.camera is None and seq.R_cb is None
    ids, xy = tr.common(0, 1, 2)
    assert ids.tolist() == [1, 2, 3] and xy.shape == (3, 3, 2) and xy[2, 1, 0] == pytest.approx(0.3)
    assert any("no T_ci_*" in n for n in seq.notes)


def _set(i: int, old: str, new: str, count: int = -1):
    def edit(rows: list[str]) -> None:
        rows[i] = rows[i].replace(old, new, count)

    return edit


@pytest.mark.parametrize(
    ("edit", "match", "droppable"),
    [
        (_set(1, "vision_feature,", "lidar,"), r"eqvio.csv:3: unknown row_type 'lidar'", False),
        (_set(5, ",0.1,0.0,0.0,", ",nan,0.0,0.0,"), r"eqvio.csv:7: NaN", True),
        (_set(5, ",0.1,0.0,0.0,", ",x,0.0,0.0,"), r"eqvio.csv:7: gx 'x' is not a number", True),
        (_set(6, "100.01,", "100.0,"), r"eqvio.csv:8: IMU time .* does not increase", True),
        (_set(2, "100.0,", "100.001,", 1), r"eqvio.csv:4: frame_idx/t_abs .* disagree", False),
        (_set(2, ",2,,", ",1,,"), r"eqvio.csv:4: landmark_id 1 appears twice", False),
        (_set(3, ",0.30000000000000004,", ",nan,"), r"eqvio.csv:5: NaN or infinite coordinates", True),
        (_set(0, "normalized", "pixel"), r"measurement_space 'pixel' is not supported", False),
        (_set(14, "100.05,", "100.0,"), r"eqvio.csv:16: frame time 100.0 does not increase", False),
    ],
)
def test_eqvio_malformed(tmp_path, edit, match, droppable):
    rows = _good_eqvio_rows()
    edit(rows)
    p = _eqvio_file(tmp_path, rows)
    with pytest.raises(DataError, match=match):
        read_eqvio(p)
    if droppable:
        seq, tr = read_eqvio(p, drop_bad_rows=True)
        line = match.split(":")[1]
        assert [n for n in seq.notes if n.startswith("dropped row")] == [
            n for n in seq.notes if n.startswith("dropped row") and f"eqvio.csv:{line}:" in n
        ]
        assert len(seq) + tr.n_observations == 29 + 9 and len(tr) == 3


def test_eqvio_wrong_cell_count(tmp_path):
    rows = _good_eqvio_rows()
    rows[1] += ",extra"
    with pytest.raises(DataError, match=r"eqvio.csv:3: expected 22 cells \(as in the header\), found 23"):
        read_eqvio(_eqvio_file(tmp_path, rows))


def test_eqvio_bad_header_and_extrinsic(tmp_path):
    with pytest.raises(DataError, match=r"eqvio.csv:1: header lacks column\(s\) \['u_norm'\]"):
        read_eqvio(_eqvio_file(tmp_path, _good_eqvio_rows(), header=",".join(EQVIO_COLUMNS).replace("u_norm", "u")))
    rows = _good_eqvio_rows()
    rows += [_eqvio_row(row_type="meta", key=k, value=v) for k, v in
             zip(("T_ci_tx", "T_ci_ty", "T_ci_tz", "T_ci_qw", "T_ci_qx", "T_ci_qy", "T_ci_qz"),
                 (0, 0, 0, 1.0, 0.5, 0, 0), strict=True)]  # fmt: skip
    with pytest.raises(DataError, match="T_ci quaternion has norm 1.118"):
        read_eqvio(_eqvio_file(tmp_path, rows))
    with pytest.raises(DataError, match="file not found"):
        read_eqvio(tmp_path / "missing.csv")
    with pytest.raises(DataError, match="no imu rows"):
        read_eqvio(_eqvio_file(tmp_path, [r for r in _good_eqvio_rows() if not r.startswith("imu")]))


def test_eqvio_shared_default_path():
    require_data(str(SHARED_EQVIO))
    seq, tr = read_eqvio()
    assert seq.truth is None and len(tr) == 601


# ---- sFly 1LoopDown alignment ---------------------------------------------------------------


def _smooth(x: np.ndarray, m: int = 61) -> np.ndarray:
    k = np.ones(m) / m
    return np.stack([np.convolve(x[:, j], k, mode="same") for j in range(x.shape[1])], axis=1)


def _gravity_slopes(seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Slopes and correlations of d²p/dt² (truth) regressed on C_b^n f (IMU), per axis."""
    gt = seq.truth
    assert gt is not None
    C = rotations.quat_wxyz_to_dcm(gt.q_wxyz)
    f = np.stack([np.interp(gt.t, seq.t, seq.accel[:, j]) for j in range(3)], axis=1)
    cf = _smooth(np.einsum("nij,nj->ni", C, f))[100:-100]
    v = np.gradient(gt.p, gt.t, axis=0)
    a = _smooth(np.gradient(v, gt.t, axis=0))[100:-100]
    keep = np.ones(len(a), bool)
    keep[3550:3850] = False  # the yaw artefact of the as-recorded attitude (indices shifted by 100)
    slopes = np.array([np.polyfit(cf[keep, j], a[keep, j], 1)[0] for j in range(3)])
    corr = np.array([np.corrcoef(cf[keep, j], a[keep, j])[0, 1] for j in range(3)])
    return slopes, corr


@pytest.fixture(scope="module")
def sfly():
    require_data("sfly_mav_1LoopDown")
    return read_sfly(), read_sfly(truth_frame="imu")


def test_sfly_alignment_on_the_flight(sfly):
    raw, imu = sfly
    al = sfly_alignment(raw)
    assert isinstance(al, SflyAlignment)
    R, dt, rms = al
    # README: gyro and Vicon body rate correlate positively on every axis (x 0.654, y 0.689,
    # z 0.926), so the frames share their axes: the rotation is small, the offset about a sample
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    assert np.degrees(np.linalg.norm(rotations.so3_log(R))) < 3.0
    assert abs(dt) <= 0.010 and rms < 0.2
    assert any("R_imu_to_vicon_body" in n for n in raw.notes) and any("yaw artefact" in n for n in raw.notes)
    # the 'imu' truth is already aligned: nothing left to find
    R2, dt2, rms2 = sfly_alignment(imu)
    assert np.degrees(np.linalg.norm(rotations.so3_log(R2))) < 0.5 and abs(dt2) < 0.001 and rms2 < 0.2


def test_sfly_imu_truth_obeys_the_mechanization(sfly):
    raw, imu = sfly
    assert imu.truth is not None and imu.truth.v is not None and raw.truth is not None
    np.testing.assert_array_equal(imu.gyro, raw.gyro)
    np.testing.assert_array_equal(imu.accel, raw.accel)
    # specific force rotated by the IMU-body truth: gravity reaction along +z of n (z up)
    C = rotations.quat_wxyz_to_dcm(imu.truth.q_wxyz)
    mean_cf = np.einsum("nij,nj->ni", C, imu.accel).mean(axis=0)
    assert 9.9 < mean_cf[2] < 10.1 and np.all(np.abs(mean_cf[:2]) < 0.3)
    assert 1.0 < imu.truth.p[:, 2].min() < imu.truth.p[:, 2].max() < 2.0
    # d²p/dt² = C f + g: positive slopes on every axis for the 'imu' truth, negative for the
    # recorded one (the mirror documented in jaxnav.datasets.sfly)
    s_imu, c_imu = _gravity_slopes(imu)
    s_raw, _ = _gravity_slopes(raw)
    assert np.all(s_imu > 0.2) and 0.8 < s_imu[2] < 1.2 and c_imu[2] > 0.9 and np.all(c_imu[:2] > 0.4)
    assert np.all(s_raw < -0.2)
    # the yaw artefact is repaired: no impossible body rates left
    _, w_imu = body_rates_from_attitude(imu.truth.t, C)
    _, w_raw = body_rates_from_attitude(raw.truth.t, rotations.quat_wxyz_to_dcm(raw.truth.q_wxyz))
    assert np.abs(w_imu).max() < 3.0 and np.abs(w_raw).max() > 50.0


def test_sfly_alignment_recovers_a_known_rotation_and_offset(sfly):
    # Gyro synthesized from the (repaired) real attitude, rotated by R0 and delayed by δ0, plus
    # a bias: the estimator must return R0 and δ0.
    _, imu = sfly
    gt = imu.truth
    assert gt is not None
    R0 = rotations.so3_exp(np.radians([20.0, -35.0, 50.0]))
    d0 = 0.0125
    tm, w = body_rates_from_attitude(gt.t, rotations.quat_wxyz_to_dcm(gt.q_wxyz))
    t = gt.t[5:-5] - d0
    w_at = np.stack([np.interp(t + d0, tm, w[:, j]) for j in range(3)], axis=1)
    gyro = w_at @ R0 + np.array([0.01, -0.02, 0.005])  # ω^b = R0ᵀ ω^v + b
    truth = GroundTruth(t=gt.t, p=gt.p, q_wxyz=gt.q_wxyz)
    seq = Sequence(name="synthetic", t=t, gyro=gyro, accel=np.zeros_like(gyro), truth=truth)
    R, dt, rms = sfly_alignment(seq)
    assert np.degrees(np.linalg.norm(rotations.so3_log(R.T @ R0))) < 0.05
    assert abs(dt - d0) < 5e-4 and rms < 0.02


def _sfly_copy(tmp_path: Path, n: int = 400) -> Path:
    src = require_data(str(SHARED_SFLY))
    for f in ("imu_1loopDown.txt", "vicon_1loopDown.txt"):
        lines = (src / f).read_text().splitlines()
        (tmp_path / f).write_text("\n".join(lines[: 4 + n]) + "\n")
    return tmp_path


def test_sfly_malformed(tmp_path):
    d = _sfly_copy(tmp_path)
    seq = read_sfly(d)
    assert len(seq) == 400
    vic = (d / "vicon_1loopDown.txt").read_text().splitlines()
    (d / "vicon_1loopDown.txt").write_text("\n".join(vic[:-3]) + "\n")
    with pytest.raises(DataError, match="must share one time base"):
        read_sfly(d)
    d = _sfly_copy(tmp_path)
    for f in ("imu_1loopDown.txt", "vicon_1loopDown.txt"):
        lines = (d / f).read_text().splitlines()
        lines[20] = lines[20].split()[0] + "  nan" * 9
        (d / f).write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"imu_1loopDown.txt:21: NaN"):
        read_sfly(d)
    with pytest.warns(UserWarning):
        seq = read_sfly(d, drop_bad_rows=True)
    assert len(seq) == 399
    dropped = [n for n in seq.notes if n.startswith("dropped row")]
    assert len(dropped) == 2 and "imu_1loopDown.txt:21" in dropped[0] and "vicon_1loopDown.txt:21" in dropped[1]
    with pytest.raises(ValueError, match="truth_frame"):
        read_sfly(d, truth_frame="body")
    (d / "imu_1loopDown.txt").unlink()
    with pytest.raises(DataError, match="file not found"):
        read_sfly(d)


# ---- EuRoC ASL folders ----------------------------------------------------------------------


def _asl(tmp_path: Path, with_gt: bool = True) -> Path:
    src = require_data("euroc_V1_01_easy_micro/MicroEurocDataset/mav0")
    dst = tmp_path / "V1_01_part" / "mav0"
    for sub in ("imu0", "cam0"):
        (dst / sub).mkdir(parents=True)
        shutil.copy(src / sub / "sensor.yaml", dst / sub / "sensor.yaml")
    imu = (src / "imu0" / "data.csv").read_text().splitlines()
    (dst / "imu0" / "data.csv").write_text("\n".join(imu[:301]) + "\n")  # header + 300 rows
    shutil.copy(src / "cam0" / "data.csv", dst / "cam0" / "data.csv")
    if with_gt:
        (dst / "state_groundtruth_estimate0").mkdir()
        t0 = int(imu[1].split(",")[0])
        rows = [f"{t0 + 5_000_000 * i},0.1,0.2,0.3,1,0,0,0" + ",0" * 9 for i in range(50)]
        (dst / "state_groundtruth_estimate0" / "data.csv").write_text("#t,p,q,v,bw,ba\n" + "\n".join(rows) + "\n")
    return dst.parent


def test_euroc_folder_times_only(tmp_path):
    root = _asl(tmp_path)
    seq = read_euroc_asl(root)
    assert len(seq) == 300 and seq.truth is not None and len(seq.truth) == 50
    assert seq.cam_t is not None and len(seq.cam_t) == 95  # EuRoC micro README: 95 frames
    assert seq.image_files is not None and not Path(seq.image_files[0]).exists()
    assert any("camera frame times only" in n for n in seq.notes)
    assert seq.camera is not None and seq.camera.fx == 458.654 and seq.camera.distortion[0] == -0.28340811
    (root / "mav0" / "cam0" / "sensor.yaml").unlink()
    (root / "mav0" / "imu0" / "sensor.yaml").unlink()
    seq = read_euroc_asl(root)
    assert seq.camera is None and seq.imu_noise is None
    assert any("no camera calibration" in n for n in seq.notes) and any("no IMU noise" in n for n in seq.notes)


@pytest.mark.parametrize(
    ("part", "line", "bad", "match"),
    [
        ("imu0/data.csv", 3, "{t},0.1,0.2", r"imu0/data.csv:3: expected 7 columns, found 3"),
        ("imu0/data.csv", 3, "{t},nan,0,0,0,0,9.8", r"imu0/data.csv:3: NaN"),
        ("imu0/data.csv", 3, "{t0},0,0,0,0,0,9.8", r"imu0/data.csv:3: time .* does not increase"),
        ("state_groundtruth_estimate0/data.csv", 3, "{t},0,0,0,1,0,0", r"estimate0/data.csv:3: expected 17 columns"),
        ("state_groundtruth_estimate0/data.csv", 3, "{t},nan" + ",0" * 15, r"estimate0/data.csv:3: NaN"),
        ("cam0/data.csv", 3, "{t0},a.png", r"cam0/data.csv:3: time .* does not increase"),
        ("cam0/data.csv", 3, "{t},a.png,extra", r"cam0/data.csv:3: expected 2 columns, found 3"),
        ("cam0/data.csv", 3, "1.5e18,a.png", r"cam0/data.csv:3: '1.5e18' is not an integer ns time"),
    ],
)
def test_euroc_folder_malformed(tmp_path, part, line, bad, match):
    root = _asl(tmp_path)
    f = root / "mav0" / part
    lines = f.read_text().splitlines()
    t_prev = int(lines[line - 2].split(",")[0])
    t0 = int(lines[1].split(",")[0])
    lines[line - 1] = bad.format(t=t_prev + 1, t0=t0)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=match):
        read_euroc_asl(root)
    with pytest.warns(UserWarning):
        seq = read_euroc_asl(root, drop_bad_rows=True)
    dropped = [n for n in seq.notes if n.startswith("dropped row")]
    assert len(dropped) == 1 and f"{part}:{line}:" in dropped[0]


def test_euroc_folder_missing_parts(tmp_path):
    with pytest.raises(DataError, match=r"expected .*mav0/imu0/data.csv"):
        read_euroc_asl(tmp_path)
    root = _asl(tmp_path, with_gt=False)
    (root / "mav0" / "cam0" / "data.csv").unlink()
    seq = read_euroc_asl(root)
    assert seq.truth is None and seq.cam_t is None
    assert any("no ground truth" in n for n in seq.notes) and any("no camera frame times" in n for n in seq.notes)
    (root / "mav0" / "cam0" / "sensor.yaml").write_text("T_BS:\n  data: [1, 0, 0]\nintrinsics: [1, 2, 3, 4]\n")
    with pytest.raises(DataError, match=r"cam0/sensor.yaml: field 'T_BS' must hold 16 numbers"):
        read_euroc_asl(root)
