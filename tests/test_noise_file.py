"""The noise file (:mod:`jaxnav.noise_file`): what ``jaxnav tune`` writes and every command
reads; lossless round trip, and a clear error naming the file and field for each bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from jaxnav.noise_file import (
    FORMAT,
    IMU_DENSITIES,
    IMU_TIMES,
    NoiseFileError,
    feature_source,
    from_physical,
    parse,
    read_noise_file,
    write_noise_file,
)
from jaxnav.tune import NoiseParams

GOOD = {
    "format": FORMAT,
    "imu": {
        "accel_noise_density_m_s2_per_sqrt_hz": 2e-3,
        "gyro_noise_density_rad_s_per_sqrt_hz": 1.7e-4,
        "accel_bias_random_walk_m_s3_per_sqrt_hz": 3e-3,
        "gyro_bias_random_walk_rad_s2_per_sqrt_hz": 1.9e-5,
        "rate_hz": 200.0,
    },
    "pixel_sigma_px": {"klt": 0.3, "synthetic": 1.0},
    "initial_sigma_scale": 1.5,
    "provenance": {"loss": "nll"},
}


def _write(tmp_path: Path, data: object, name: str = "noise.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_round_trip_through_the_file_and_the_tuner(tmp_path):
    """write → read gives the same model; its FilterNoise carries the file's values; the tuner's
    physical values (jaxnav.tune.NoiseParams.physical) make the same file."""
    m = parse(GOOD, "x.json")
    p = write_noise_file(tmp_path / "n.json", m)
    back = read_noise_file(p)
    assert back.imu == m.imu and back.pixel_sigma_px == m.pixel_sigma_px and back.rate_hz == 200.0
    assert back.initial_sigma_scale == 1.5 and back.provenance == {"loss": "nll"} and back.source == str(p)
    assert math.isinf(back.imu["accel_bias_correlation_time_s"])  # absent: a random walk
    fn = back.filter_noise("klt")
    assert float(fn.pixel_sigma) == 0.3 and float(fn.P0_scale) == 1.5
    assert float(fn.imu.sigma_g) == pytest.approx(1.7e-4) and math.isinf(float(fn.imu.tau_g))
    q = NoiseParams.from_noise(fn)
    again = from_physical(q.physical(), {"klt": 0.3, "synthetic": 1.0}, rate_hz=200.0)
    for k, v in m.imu.items():
        assert again.imu[k] == pytest.approx(v, rel=1e-12), k
    assert again.initial_sigma_scale == pytest.approx(1.5)
    with pytest.raises(NoiseFileError, match="exists; not overwritten"):
        write_noise_file(p, m)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(sigma=1.0), "unknown field 'sigma'"),
        (lambda d: d["imu"].update(accel_noise=1.0), r"imu.accel_noise: unknown field .*named with their units"),
        (lambda d: d["imu"].pop(IMU_DENSITIES[1]), f"imu.{IMU_DENSITIES[1]}: missing"),
        (lambda d: d["imu"].update({IMU_DENSITIES[0]: 0.0}), "expected a positive finite number, got 0.0"),
        (lambda d: d["imu"].update({IMU_DENSITIES[2]: -1e-3}), "positive finite number, got -0.001"),
        (lambda d: d["imu"].update({IMU_DENSITIES[3]: "1e-5"}), "positive finite number, got '1e-5'"),
        (lambda d: d["imu"].update({IMU_TIMES[1]: 0}), f"imu.{IMU_TIMES[1]}: expected a positive"),
        (lambda d: d.update(pixel_sigma_px={"harris": 1.0}), "pixel_sigma_px.harris: unknown feature source"),
        (lambda d: d.update(pixel_sigma_px=-2), "pixel_sigma_px: expected a positive finite number"),
        (lambda d: d.pop("pixel_sigma_px"), "pixel_sigma_px: missing"),
        (lambda d: d.update(format="jaxnav-noise/0"), "format: expected 'jaxnav-noise/1'"),
        (lambda d: d.update(imu=[1, 2]), "imu: expected an object"),
    ],
)  # fmt: skip
def test_bad_fields_name_the_file_and_the_field(tmp_path, change, message):
    d = json.loads(json.dumps(GOOD))
    change(d)
    p = _write(tmp_path, d)
    with pytest.raises(NoiseFileError, match=message) as e:
        read_noise_file(p)
    assert str(p) in str(e.value)


def test_unreadable_files_and_non_finite_values(tmp_path):
    """A missing file, broken JSON (with its line) and a NaN (JSON's NaN extension) are refused."""
    with pytest.raises(NoiseFileError, match="cannot read the noise file"):
        read_noise_file(tmp_path / "none.json")
    p = _write(tmp_path, '{\n  "imu": {,\n}', "broken.json")
    with pytest.raises(NoiseFileError, match=r"broken.json: line 2: not valid JSON"):
        read_noise_file(p)
    text = json.dumps(GOOD).replace("0.002", "NaN")
    with pytest.raises(NoiseFileError, match="accel_noise_density_m_s2_per_sqrt_hz: expected a positive finite number"):
        read_noise_file(_write(tmp_path, text, "nan.json"))


def test_pixel_sigma_per_source_and_the_imu_rate(tmp_path):
    """A run asks for its feature source's pixel σ (one number serves all); a file tuned at
    another IMU rate (more than 10 % off) is refused, naming both rates."""
    m = parse(GOOD, "n.json")
    assert m.pixel_sigma("synthetic") == 1.0
    with pytest.raises(NoiseFileError, match="no value for the feature source 'sift'.*--pixel-sigma"):
        m.pixel_sigma("sift")
    one = parse({**GOOD, "pixel_sigma_px": 0.7}, "n.json")
    assert one.pixel_sigma("sift") == one.pixel_sigma("tracks") == 0.7
    assert one.to_json()["pixel_sigma_px"] == 0.7
    m.check_rate(205.0)
    with pytest.raises(NoiseFileError, match=r"imu.rate_hz: a noise for a 200 Hz IMU, but the data runs at 100 Hz"):
        m.check_rate(100.0)
    assert feature_source("images", None) == "klt" and feature_source("rendered", None) == "sift"
    assert feature_source("images", "icimgp") == "icimgp" and feature_source("tracks", None) == "tracks"


def test_a_noise_file_of_another_imu_is_named_in_the_notes(tmp_path):
    """A noise file tuned on one dataset's IMU, applied to another dataset's flight, runs but
    says so (a warning and a note in the run's provenance): the EuRoC-tuned densities are
    12× below the sFly IMU's, and that filter diverges (issue 35 note)."""
    from jaxnav.episodes.load import load_dataset
    from jaxnav.episodes.real import prepare

    from .conftest import require_data

    require_data("euroc_imu_groundtruth")
    seq, tracks = load_dataset("euroc", "V1_02")
    path = write_noise_file(tmp_path / "tumvi.json", parse({**GOOD, "provenance": {"dataset": "tumvi"}}, "n.json"))
    model = read_noise_file(path)
    with pytest.warns(UserWarning, match=r"tuned on tumvi data, and V1_02 is euroc data from another IMU"):
        ep = prepare("euroc", seq, tracks=tracks, start=5.0, num_keyframes=6, noise_model=model)
    assert any("tuned on tumvi" in n for n in ep.notes)
    same = read_noise_file(write_noise_file(tmp_path / "euroc.json", parse({**GOOD, "provenance": {"dataset": "euroc"}},
                                                                             "n.json")))  # fmt: skip
    ep = prepare("euroc", seq, tracks=tracks, start=5.0, num_keyframes=6, noise_model=same)
    assert not any("tuned on" in n for n in ep.notes)
