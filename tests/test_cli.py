"""End to end: ``jaxnav simulate`` writes a valid report, the CSV and the figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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
    """``--method ins,trifocal --mode sequential --smooth --noise FILE`` on 2 worker processes:
    report fields, trajectory CSV and the Figure-3 style PNG; the trifocal filter beats INS
    only.  The noise file doubles the true pixel σ (1 px): the innovations then fall to about
    a quarter of their predicted variance in the pixel part, so NIS/dof < 0.5 (near 1 with the
    true noise) shows the file reached the filter.  The smoother's entry is there, and with
    ``--smooth-passes 1`` its final error is the filter's own (an RTS pass ends on the
    filter's last posterior; later passes re-run the filter)."""
    from jaxnav.episodes.simulated import filter_noise
    from jaxnav.noise_file import from_physical, write_noise_file
    from jaxnav.sim import get_preset
    from jaxnav.tune import NoiseParams

    phys = NoiseParams.from_noise(filter_noise(get_preset("paper-loop"))).physical()
    noise = write_noise_file(tmp_path / "noise.json", from_physical(phys, {"synthetic": 2.0 * phys["pixel_sigma_px"]},
                                                                     rate_hz=200.0))  # fmt: skip
    out = tmp_path / "mc"
    r = _run(["simulate", "--method", "ins,trifocal", "--mode", "sequential", "--duration", "6", "--runs", "2",
              "--workers", "2", "--smooth", "--smooth-passes", "1", "--noise", str(noise), "--out", str(out)],
             tmp_path)  # fmt: skip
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
    assert rep["noise"]["source"] == f"file {noise}" and rep["noise"]["pixel_sigma_px"] == {"synthetic": 2.0}
    assert res["trifocal"]["nis_per_dof_mean"] < 0.5
    sm = res["trifocal"]["smoothed"]
    assert sm["runs"] == 2 and sm["all_finite"] is True
    assert sm["final_position_error_m"] == pytest.approx(res["trifocal"]["final_position_error_m"], rel=1e-9)
    assert "trifocal smoothed" in r.stdout
    r = _run(["simulate", "--noise", str(tmp_path / "none.json"), "--out", str(tmp_path / "n")], tmp_path)
    assert r.returncode != 0 and "none.json: cannot read the noise file" in r.stderr


def test_simulate_bad_arguments(tmp_path):
    r = _run(["simulate", "--preset", "nope", "--out", str(tmp_path / "x")], tmp_path)
    assert r.returncode != 0 and "unknown preset" in r.stderr
    r = _run(["simulate", "--smooth", "--smooth-passes", "0", "--out", str(tmp_path / "y")], tmp_path)
    assert r.returncode != 0 and "--smooth-passes" in r.stderr and "integer >= 1" in r.stderr
    r = _run(["simulate", "--runs", "0", "--out", str(tmp_path / "y")], tmp_path)
    assert r.returncode != 0 and "--runs must be at least 1" in r.stderr
    r = _run(["simulate", "--method", "kalman", "--out", str(tmp_path / "z")], tmp_path)
    assert r.returncode != 0 and "--method 'kalman'" in r.stderr
