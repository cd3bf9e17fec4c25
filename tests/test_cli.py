"""End to end: ``jaxnav simulate`` writes a valid report, the CSV and the figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "jaxnav.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_simulate_end_to_end(tmp_path):
    """``--method ins`` writes the same report schema as any filter method (issue 16):
    ``modes.<mode>.ins``, the trajectory CSV at the keyframes, the top view and the
    Monte Carlo figure."""
    out = tmp_path / "demo"
    r = _run(["simulate", "--method", "ins", "--mode", "sequential", "--duration", "8", "--runs", "3",
              "--seed", "5", "--out", str(out)], tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "runs 3/3" in r.stdout and "final pos err" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["preset"] == "paper-loop" and rep["runs"] == 3 and rep["seed"] == 5
    assert set(rep["modes"]) == {"sequential"} and set(rep["modes"]["sequential"]) == {"ins"}
    ins = rep["modes"]["sequential"]["ins"]
    assert ins["all_finite"] is True and ins["runs"] == 3 and ins["updates"] == 0
    assert 0 < ins["final_position_error_m"] < 100 and 0 < ins["position_rmse_m"] < 100
    for f in ("top_view.png", "monte_carlo_sequential.png"):
        assert f in rep["files"]
        data = (out / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    rows = np.genfromtxt(out / "trajectory_sequential_ins.csv", delimiter=",", names=True)
    assert len(rows) == rep["keyframes"] and np.all(rows["sigma_x_m"] > 0)
    err = np.hypot(rows["est_x_m"] - rows["true_x_m"], rows["est_y_m"] - rows["true_y_m"])
    assert err[0] < 1.0  # starts within the initial σ of 0.1 m (a few σ at most)

    # a second run into the same folder refuses, unless --force
    r2 = _run(["simulate", "--method", "ins", "--mode", "sequential", "--duration", "8", "--runs", "1",
               "--out", str(out)], tmp_path)  # fmt: skip
    assert r2.returncode != 0 and "not empty" in r2.stderr
    r3 = _run(["simulate", "--method", "ins", "--mode", "sequential", "--duration", "8", "--runs", "1",
               "--out", str(out), "--force"], tmp_path)  # fmt: skip
    assert r3.returncode == 0, r3.stderr
    assert json.loads((out / "report.json").read_text())["runs"] == 1


def test_simulate_filter_monte_carlo(tmp_path):
    """``--method ins,trifocal --mode sequential`` on 2 worker processes: report fields,
    trajectory CSV and the Figure-3 style PNG; the trifocal filter beats INS only."""
    out = tmp_path / "mc"
    r = _run(["simulate", "--method", "ins,trifocal", "--mode", "sequential", "--duration", "6", "--runs", "2",
              "--workers", "2", "--out", str(out)], tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    res = rep["modes"]["sequential"]
    for m in ("ins", "trifocal"):
        for key in ("final_position_error_m", "position_rmse_m", "nees_mean", "nees_position_mean", "nis_mean",
                    "updates", "loop_updates", "all_finite"):  # fmt: skip
            assert key in res[m], (m, key)
        assert res[m]["runs"] == 2 and res[m]["all_finite"] is True
    assert res["ins"]["updates"] == 0 and res["trifocal"]["updates"] == 11  # keyframes 2..12
    assert res["trifocal"]["final_position_error_m"] < res["ins"]["final_position_error_m"]
    assert (out / "monte_carlo_sequential.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = np.genfromtxt(out / "trajectory_sequential_trifocal.csv", delimiter=",", names=True)
    assert len(rows) == 13


def test_simulate_bad_arguments(tmp_path):
    r = _run(["simulate", "--preset", "nope", "--out", str(tmp_path / "x")], tmp_path)
    assert r.returncode != 0 and "unknown preset" in r.stderr
    r = _run(["simulate", "--runs", "0", "--out", str(tmp_path / "y")], tmp_path)
    assert r.returncode != 0 and "--runs must be at least 1" in r.stderr
    r = _run(["simulate", "--method", "kalman", "--out", str(tmp_path / "z")], tmp_path)
    assert r.returncode != 0 and "--method 'kalman'" in r.stderr


def test_tune_end_to_end(tmp_path):
    """``jaxnav tune mems-loop``: per-step progress, report keys in physical units with the true
    values, loss CSV/PNG, held-out metrics for the initial, tuned and true noise; the NLL falls
    from the 5x start (Adam moves every log-σ by about the learning rate per step)."""
    out = tmp_path / "tune"
    r = _run(["tune", "mems-loop", "--duration", "3", "--runs", "1", "--holdout", "1", "--steps", "3",
              "--out", str(out)], tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "step 3/3" in r.stdout and "tuned/true" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    keys = set(rep["true_noise"])
    assert keys == set(rep["initial_noise"]) == set(rep["tuned_noise"]) and "pixel_sigma_px" in keys
    assert rep["initial_noise"]["pixel_sigma_px"] == 5 * rep["true_noise"]["pixel_sigma_px"]
    assert rep["tuned_noise"]["pixel_sigma_px"] < rep["initial_noise"]["pixel_sigma_px"]
    assert rep["loss_final"] < rep["loss_initial"] and rep["skipped_steps"] == []
    for which in ("initial", "tuned", "true"):
        assert rep["held_out"][which]["all_finite"] is True
    rows = np.genfromtxt(out / "loss.csv", delimiter=",", names=True)
    assert len(rows) == 3 and np.all(rows["finite"] == 1)
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = _run(["tune", "mems-loop", "--loss", "mse", "--out", str(tmp_path / "b")], tmp_path)
    assert bad.returncode != 0 and "loss must be one of" in bad.stderr
