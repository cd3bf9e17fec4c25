"""Readers: the shared real files (row counts, spans) and every malformed case."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxnav.datasets import (
    DataError,
    load_shared_euroc,
    read_camera_times,
    read_euroc_asl,
    read_euroc_camera_yaml,
    read_euroc_imu,
    read_openvins_groundtruth,
    read_sfly,
)
from tests.conftest import require_data

# (IMU rows, IMU span s, GT rows, GT span s, cam frames): the data README's table
SHARED = {
    "MH_01": (36820, 184.10, 36382, 181.90, 3682),
    "MH_03": (27008, 135.03, 26302, 131.51, 2700),
    "MH_04": (20320, 101.60, 19753, 98.76, 2033),
    "V1_01": (29120, 145.60, 2895, 144.70, 2912),
    "V1_02": (17100, 85.49, 16702, 83.50, 1710),
    "V1_03": (21500, 107.49, 20932, 104.65, 2149),
    "V2_01": (22800, 113.99, 22401, 112.00, 2280),
    "V2_02": (23490, 117.45, 23091, 115.45, 2348),
}

IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
)


@pytest.mark.parametrize("name", sorted(SHARED))
def test_shared_euroc_sequences(name):
    require_data("euroc_imu_groundtruth")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        seq = load_shared_euroc(name)
    n_imu, span_imu, n_gt, span_gt, n_cam = SHARED[name]
    assert len(seq) == n_imu
    assert abs(seq.duration - span_imu) < 0.011  # README rounds to 0.01 s
    assert seq.truth is not None and len(seq.truth) == n_gt
    assert abs((seq.truth.t[-1] - seq.truth.t[0]) - span_gt) < 0.011
    assert seq.cam_t is not None and len(seq.cam_t) == n_cam
    assert np.all(np.diff(seq.t) > 0) and np.all(np.isfinite(seq.accel))
    np.testing.assert_allclose(np.linalg.norm(seq.truth.q_wxyz, axis=1), 1.0, atol=1e-12)
    dt = np.median(np.diff(seq.t))
    assert abs(dt - 0.005) < 1e-6
    # MH_01 is the spreadsheet copy with 7 trailing non-numeric lines: skipped with a warning
    trailing = [r for r in rec if "trailing non-numeric" in str(r.message)]
    assert (len(trailing) == 1) == (name == "MH_01")
    if name == "MH_01":
        assert "skipped 7 trailing" in str(trailing[0].message)


def test_euroc_asl_folder_with_calibration():
    root = require_data("euroc_V1_01_easy_micro/MicroEurocDataset")
    seq = read_euroc_asl(root)
    assert len(seq) == 29120 and seq.cam_t is not None and len(seq.cam_t) == 95
    assert seq.camera is not None and seq.camera.fx == 458.654 and seq.camera.width == 752
    assert seq.camera.distortion[0] == -0.28340811
    assert seq.R_cb is not None and np.allclose(seq.R_cb @ seq.R_cb.T, np.eye(3), atol=1e-6)
    assert seq.lever_arm is not None and abs(seq.lever_arm[0] + 0.0216401454975) < 1e-12
    assert seq.imu_noise is not None and seq.imu_noise.sigma_g == 1.6968e-04
    assert seq.image_files is not None and Path(seq.image_files[0]).is_file()
    assert seq.truth is None and any("no ground truth" in n for n in seq.notes)


def test_asl_folder_without_images_is_valid(tmp_path):
    src = require_data("euroc_V1_01_easy_micro/MicroEurocDataset/mav0")
    dst = tmp_path / "mav0"
    for sub in ("imu0", "cam0"):
        (dst / sub).mkdir(parents=True)
        for f in ("data.csv", "sensor.yaml"):
            shutil.copy(src / sub / f, dst / sub / f)
    seq = read_euroc_asl(tmp_path)
    assert seq.cam_t is not None and len(seq.cam_t) == 95
    assert seq.image_files is not None and not Path(seq.image_files[0]).exists()


def test_sfly_1loopdown():
    require_data("sfly_mav_1LoopDown")
    seq = read_sfly()
    assert len(seq) == 6402 and abs(seq.duration - 32.005) < 1e-3
    assert seq.truth is not None and len(seq.truth) == 6402
    assert abs(np.mean(seq.accel[:, 2]) + 10.007) < 0.01  # body z down
    assert 1.0 < seq.truth.p[:, 2].min() < seq.truth.p[:, 2].max() < 2.0  # Vicon z up
    assert any("R_imu_to_vicon_body" in n for n in seq.notes)


def test_openvins_groundtruth_text():
    d = require_data("euroc_imu_groundtruth/rpng_open_vins/ov_data/euroc_mav")
    gt = read_openvins_groundtruth(d / "V1_01_easy_original.txt")
    assert len(gt) == 28712 and gt.v is None
    # xyzw on disk -> wxyz in memory: first row qw = 0.060514
    assert abs(gt.q_wxyz[0, 0] - 0.060514) < 1e-3


# ---- malformed input --------------------------------------------------------------------


def _imu_file(tmp_path: Path, rows: list[str], name: str = "imu.csv") -> Path:
    p = tmp_path / name
    p.write_text(IMU_HEADER + "".join(r + "\n" for r in rows))
    return p


GOOD = [f"{1000000000 + 5000000 * i},0.1,0.2,0.3,0.0,0.0,9.81" for i in range(5)]


def test_nan_row_names_file_and_line(tmp_path):
    rows = list(GOOD)
    rows[2] = "1010000000,nan,0.2,0.3,0.0,0.0,9.81"
    p = _imu_file(tmp_path, rows)
    with pytest.raises(DataError, match=rf"{p}:4: NaN"):
        read_euroc_imu(p)


def test_non_monotonic_time_names_line(tmp_path):
    rows = list(GOOD)
    rows[3] = rows[1]
    p = _imu_file(tmp_path, rows)
    with pytest.raises(DataError, match=rf"{p}:5: time .* does not increase"):
        read_euroc_imu(p)


def test_missing_column_names_line(tmp_path):
    rows = list(GOOD)
    rows[1] = "1005000000,0.1,0.2,0.3,0.0,0.0"
    p = _imu_file(tmp_path, rows)
    with pytest.raises(DataError, match=rf"{p}:3: expected 7 columns, found 6"):
        read_euroc_imu(p)


def test_empty_file(tmp_path):
    p = _imu_file(tmp_path, [])
    with pytest.raises(DataError, match="no data rows"):
        read_euroc_imu(p)
    with pytest.raises(DataError, match="file not found"):
        read_euroc_imu(tmp_path / "missing.csv")


def test_drop_bad_rows_reports_each(tmp_path):
    rows = list(GOOD)
    rows[1] = "1005000000,nan,0.2,0.3,0.0,0.0,9.81"
    rows[3] = "1015000000,0.1,0.2"
    p = _imu_file(tmp_path, rows)
    with pytest.warns(UserWarning) as rec:
        t, gyro, _ = read_euroc_imu(p, drop_bad_rows=True)
    assert len(t) == 3
    msgs = [str(r.message) for r in rec]
    assert any(f"{p}:3" in m for m in msgs) and any(f"{p}:5" in m for m in msgs)


def test_garbage_in_the_middle_is_an_error_not_a_trailer(tmp_path):
    rows = list(GOOD)
    rows.insert(2, "hello,world")
    p = _imu_file(tmp_path, rows)
    with pytest.raises(DataError, match=rf"{p}:4: cannot parse"):
        read_euroc_imu(p)


def test_trailing_garbage_is_skipped_with_warning(tmp_path):
    p = _imu_file(tmp_path, [*GOOD, ",,,,,,", "Step: 0.005 = 1/200,,,,,,"])
    with pytest.warns(UserWarning, match="skipped 2 trailing"):
        t, _, _ = read_euroc_imu(p)
    assert len(t) == 5


def test_missing_calibration_field(tmp_path):
    p = tmp_path / "sensor.yaml"
    p.write_text("%YAML:1.0\nT_BS:\n  data: [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]\nresolution: [752, 480]\n")
    with pytest.raises(DataError, match=rf"{p}: missing field 'intrinsics'"):
        read_euroc_camera_yaml(p)
    p.write_text("intrinsics: [1, 2, 3]\n")
    with pytest.raises(DataError, match="missing field 'T_BS'"):
        read_euroc_camera_yaml(p)


def test_camera_times_errors(tmp_path):
    p = tmp_path / "data.csv"
    p.write_text("#timestamp [ns],filename\n100,a.png\n90,b.png\n")
    with pytest.raises(DataError, match=rf"{p}:3: time 90 does not increase"):
        read_camera_times(p)
    with pytest.raises(DataError, match="missing folder|expected"):
        read_euroc_asl(tmp_path)
