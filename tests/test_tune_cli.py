"""Noise tuning as a user runs it (issue 32): ``jaxnav tune`` on a preset and on real flights,
the noise file it writes read back by ``jaxnav run``, and the tuning notebook.

These tests compile the suite's largest programs (``jax.grad`` through the whole filter), so
they share them: the preset command and the notebook's simulated tuning use the same shapes,
settings and filter configuration (one compiled optimizer step, loaded from the compilation
cache by the second), and they run in this one file, in order, on one pytest-xdist worker.
(Moved here: the preset command's test from ``test_cli.py``, the tuning notebook's from
``test_notebooks.py``; the real-EuRoC tuning check from ``test_tune.py``, which ran
``benchmarks/tune_euroc.py``, now runs ``jaxnav tune euroc`` with the same shapes.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxnav.noise_file import read_noise_file

from .conftest import compile_bound_env, require_data

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks"


def _run(args: list[str], cwd: Path, *, compile_bound: bool = True) -> subprocess.CompletedProcess:
    """``jaxnav <args>`` in a subprocess; ``compile_bound``: at the optimization level of
    :func:`tests.conftest.compile_bound_env` (the short tuning runs, whose cost is compiling
    ``jax.grad`` of the filter; the real-data run is long enough that optimized code pays)."""
    env = compile_bound_env() if compile_bound else dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "jaxnav.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)  # fmt: skip


_NB_STEPS = 8  # Adam steps of the notebook's simulated tuning (lr 0.15) in the test
_TUNING_SUMMARY = """
import json, numpy as np
from jaxnav.jax_setup import configure_jax
configure_jax()  # float64 and the shared compilation cache, as in conftest.py
from tests.test_notebooks import _run
ns = _run("noise_tuning.ipynb", {"JAXNAV_NB_RUNS": "1", "JAXNAV_NB_DURATION": "6", "JAXNAV_NB_STEPS": "@STEPS@",
                                 "JAXNAV_NB_HELD_OUT": "1", "JAXNAV_NB_EUROC_STEPS": "3",
                                 "JAXNAV_NB_EUROC_KEYFRAMES": "40"})
eu = ns["res_euroc"]
print("RESULT " + json.dumps({
    "skipped": ns["res"].skipped, "ratio_px": ns["ratio"]["pixel_sigma_px"],
    "nees_tuned": ns["rows"]["tuned"]["nees_mean"], "nees_initial": ns["rows"]["initial (5x)"]["nees_mean"],
    "eu_skipped": eu.skipped, "eu_loss": [float(eu.loss[0]), float(eu.loss[-1])],
    "eu_accel": [float(eu.final.log_accel_noise), float(ns["sheet"].log_accel_noise)],
    "eu_finite": bool(all(np.isfinite(v["tuned"][0]) for v in ns["euroc_rows"].values())),
}))
""".replace("@STEPS@", str(_NB_STEPS))


def test_tune_end_to_end(tmp_path):
    """``jaxnav tune mems-loop``: per-step progress, report keys in physical units with the true
    values, loss CSV/PNG, held-out metrics for the initial, tuned and true noise; the NLL falls
    from the 5x start (Adam moves every log-σ by about the learning rate per step)."""
    out = tmp_path / "tune"
    # the notebook's simulated tuning below has these settings: one compiled optimizer step for both
    r = _run(["tune", "mems-loop", "--duration", "6", "--runs", "1", "--holdout", "1", "--steps", str(_NB_STEPS),
              "--out", str(out)], tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"step {_NB_STEPS}/{_NB_STEPS}" in r.stdout and "tuned/true" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    keys = set(rep["true_noise"])
    assert keys == set(rep["initial_noise"]) == set(rep["tuned_noise"]) and "pixel_sigma_px" in keys
    assert rep["initial_noise"]["pixel_sigma_px"] == 5 * rep["true_noise"]["pixel_sigma_px"]
    assert rep["tuned_noise"]["pixel_sigma_px"] < rep["initial_noise"]["pixel_sigma_px"]
    assert rep["loss_final"] < rep["loss_initial"] and rep["skipped_steps"] == []
    for which in ("initial", "tuned", "true"):
        assert rep["held_out"][which]["all_finite"] is True
    rows = np.genfromtxt(out / "loss.csv", delimiter=",", names=True)
    assert len(rows) == _NB_STEPS and np.all(rows["finite"] == 1)
    model = read_noise_file(out / "noise.json")  # the tuned model, as every command reads it
    assert model.pixel_sigma("synthetic") == pytest.approx(rep["tuned_noise"]["pixel_sigma_px"])
    assert model.provenance["loss"] == "nll" and model.rate_hz == 100.0
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = _run(["tune", "mems-loop", "--loss", "mse", "--out", str(tmp_path / "b")], tmp_path)
    assert bad.returncode != 0 and "loss must be one of" in bad.stderr


def test_noise_tuning_notebook_runs():
    """The tuning notebook at its smallest setting (1 run of 6 s, 8 Adam steps, 1 held-out run,
    3 EuRoC steps over 8 s segments), in a fresh process: its gradient programs are among the
    largest XLA:CPU compiles of the suite, and compiling them late in one long pytest process
    segfaulted XLA in CI (they pass alone).  Recovery itself is asserted by
    ``tests/test_tune.py``'s recovery test; here, that the notebook runs through and that every
    step goes the right way: Adam moves each log-σ by up to the learning rate per step, so 8
    steps from 5× must bring the pixel σ at least halfway along that path (ln 5 − ½·8·0.15)."""
    import subprocess
    import sys

    from .conftest import require_data

    require_data()
    env = compile_bound_env()
    r = subprocess.run([sys.executable, "-c", _TUNING_SUMMARY], cwd=NB.parent, env=env, capture_output=True,
                       text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    assert res["skipped"] == []
    assert abs(np.log(res["ratio_px"])) < np.log(5.0) - 0.5 * _NB_STEPS * 0.15
    assert res["nees_tuned"] > res["nees_initial"]  # less conservative than the 5x start
    # real IMU: every step finite, and the NLL raises the datasheet's IMU densities (Adam moves
    # each log-σ by about the learning rate per step, here in the direction of larger noise)
    assert res["eu_skipped"] == [] and res["eu_loss"][1] < res["eu_loss"][0]
    assert res["eu_accel"][0] > res["eu_accel"][1]
    assert res["eu_finite"]


def test_tune_real_euroc_position_beats_the_datasheet_on_held_out_sequences(tmp_path):
    """Real IMU (issue 6, now the command of issue 32): ``jaxnav tune euroc V1_02 V1_03 --loss
    position``: the four IMU densities from the ``sensor.yaml`` datasheet values, on two 20 s
    segments of each (real IMU, synthetic features along the real truth), 10 Adam steps; then
    every training and held-out segment (V1_01, V2_02, MH_01) filtered with both.  Asserted:
    the tuned values give a lower ATE than the datasheet on the held-out segments in aggregate
    (geometric mean of the paired ratios < 1) and on most of them; ``noise.json`` is a valid
    noise file that ``jaxnav.episodes.real.prepare`` applies (its densities reach the filter) and
    ``jaxnav run --noise`` refuses a broken one naming the field.  Measured 2026-12-15 with the
    benchmark script this replaces (same shapes): ratio 0.827, 5 of 5 held-out runs better."""
    require_data("euroc_imu_groundtruth")
    out = tmp_path / "tune"
    r = _run(["tune", "euroc", "V1_02", "V1_03", "--loss", "position", "--steps", "10", "--segments", "2",
              "--holdout", "V1_01", "V2_02", "MH_01", "--out", str(out)], tmp_path, compile_bound=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    print(r.stdout[-2500:])
    assert "step 10/10" in r.stdout and "ATE tuned / initial" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    held = [v for v in rep["segments"].values() if v["role"] == "held-out"]
    assert len(held) >= 4 and len([v for v in rep["segments"].values() if v["role"] == "training"]) == 4
    assert rep["ate_ratio_tuned_to_initial_geometric_mean"]["held-out"] < 1.0
    better = [v["tuned"]["ate_rmse_m"] < v["initial"]["ate_rmse_m"] for v in held]
    assert sum(better) > len(better) / 2
    assert rep["trained"] == [
        "accel_noise_density_m_s2_per_sqrt_hz",
        "gyro_noise_density_rad_s_per_sqrt_hz",
        "accel_bias_random_walk_m_s3_per_sqrt_hz",
        "gyro_bias_random_walk_rad_s2_per_sqrt_hz",
    ]
    model = read_noise_file(out / "noise.json")
    assert model.provenance["loss"] == "position" and model.provenance["data"][0] == "V1_02[0]"
    assert abs(model.rate_hz - 200.0) < 1.0 and model.pixel_sigma("synthetic") == 1.0
    from jaxnav.episodes.real import real_episode

    ep = real_episode("euroc", "V1_01", duration=2.0, noise_model=model)
    tuned = rep["tuned_noise"]
    assert float(ep.noise.imu.sigma_a) == pytest.approx(tuned["accel_noise_density_m_s2_per_sqrt_hz"])
    assert float(ep.noise.imu.sigma_bg) == pytest.approx(tuned["gyro_bias_random_walk_rad_s2_per_sqrt_hz"])
    assert ep.provenance["noise"]["source"] == f"file {out / 'noise.json'}"
    bad = json.loads((out / "noise.json").read_text())
    bad["imu"]["gyro_noise_density_rad_s_per_sqrt_hz"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    r = _run(["run", "euroc", "V1_01", "--noise", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x")], tmp_path)
    assert r.returncode != 0 and "bad.json: imu.gyro_noise_density_rad_s_per_sqrt_hz: expected a positive" in r.stderr
    assert not (tmp_path / "x").exists()  # refused before anything was written
