"""``jaxnav run`` end to end as a user runs it: a subprocess per command, to a successful end.

Each test starts ``python -m jaxnav.cli run ...``, then reads what it wrote: ``report.json``
(every field of every method finite), the TUM trajectories (parse, one row per keyframe,
unit quaternions, the dataset's clock), ``truth.tum`` and the figures.  The real-image test
runs the whole shared MH_05 part 1 (146 real frames, KLT front end, every method); the others
are short runs of each other kind of input: EuRoC and TUM-VI with synthetic features, sFly
rendered images, EqVIO's real tracks, and ``--updates both`` (loop triplets).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from .conftest import require_data

MH05 = "euroc_MH05_images_part1"


def _run(args: list[str], tmp_path: Path) -> tuple[subprocess.CompletedProcess, dict, Path]:
    """Run ``jaxnav run <args> --out <tmp>/out`` and return (process, report, out folder);
    the front-end cache goes to the test's own folder."""
    out = tmp_path / "out"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", JAXNAV_FRONTEND_CACHE_DIR=str(tmp_path / "frontend"))
    cmd = [sys.executable, "-m", "jaxnav.cli", "run", *args, "--out", str(out)]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    rep = json.loads((out / "report.json").read_text())
    return r, rep, out


def _check_outputs(rep: dict, out: Path, methods: tuple[str, ...]) -> None:
    """Every method present and finite, its trajectory a valid TUM file on the keyframes."""
    assert set(rep["methods"]) == set(methods)
    K = rep["keyframes"]
    assert K >= 10 and rep["duration_s"] > 0
    for key in ("sigma_a", "sigma_g", "sigma_ba", "sigma_bg"):
        assert rep["imu_noise"][key] > 0
    kf_t = None
    for m in methods:
        e = rep["methods"][m]
        assert e["all_finite"] is True, m
        for key in ("ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "filter_run_s"):
            assert isinstance(e[key], float) and math.isfinite(e[key]) and e[key] >= 0, (m, key, e[key])
        if m != "ins":
            assert e["updates"] > 0 and e["features_per_update_mean"] >= 8
        tum = np.loadtxt(out / f"trajectory_{m}.tum")
        assert tum.shape == (K, 8) and np.isfinite(tum).all()
        np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-9)
        assert np.all(np.diff(tum[:, 0]) > 0)
        kf_t = tum[:, 0] if kf_t is None else kf_t
        np.testing.assert_array_equal(tum[:, 0], kf_t)  # every method on the same keyframes
    assert kf_t is not None and abs(kf_t[0] - rep["t_start_s"]) < 1e-6  # the dataset's own clock
    truth = np.loadtxt(out / "truth.tum")
    assert truth.shape[1] == 8 and len(truth) >= K - 2
    for name in ("features_per_update.png", "position_error.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_real_mh05_images_end_to_end(tmp_path):
    """``jaxnav run euroc <MH_05 part 1> --features images`` on its defaults: KLT tracks,
    150 slots filled by spatial bucketing, 0.2 s keyframes from the frame times, every method.
    Measured 2026-12-15: ATE INS only 0.656 m, epipolar 0.174 m, three-view 0.120 m, trifocal
    0.127 m, 150 features per update.  Asserted: the issue's bound, trifocal <= 0.3 m and below
    INS only / 2.5 (a lost or unaided filter, 0.66 m and more, fails both)."""
    root = require_data(MH05)
    r, rep, out = _run(["euroc", str(root), "--features", "images"], tmp_path)
    _check_outputs(rep, out, ("ins", "epipolar", "threeview", "trifocal"))
    assert rep["frontend"] == "klt" and rep["max_features"] == 150 and rep["pixel_sigma_px"] == 0.3
    assert abs(rep["keyframe_spacing_s"] - 0.2) < 0.01 and rep["keyframe_every"] == 2
    ins, tri = rep["methods"]["ins"]["ate_rmse_m"], rep["methods"]["trifocal"]["ate_rmse_m"]
    print("\nMH_05 part 1 (real images): ATE " + ", ".join(
        f"{m} {e['ate_rmse_m']:.3f} m" for m, e in rep["methods"].items()))  # fmt: skip
    assert tri <= 0.3 and tri < ins / 2.5
    assert rep["scheduled_sequential"] >= 0.9 * (rep["keyframes"] - 2)
    assert rep["methods"]["trifocal"]["features_per_update_mean"] >= 140  # the slots are filled
    assert "front end: " in r.stdout and "sequential triplets" in r.stdout  # the progress lines
    for m in ("epipolar", "threeview", "trifocal"):
        assert rep["methods"][m]["update_time_ms_median"] > 0


def test_run_smooth_on_real_mh05_images(tmp_path):
    """``jaxnav run ... --smooth`` (MATH.md §16) on the real MH_05 part-1 images, trifocal: the
    smoothed entry, its trajectory and figure curves are written; with the IMU densities ×4
    (the datasheet's make this filter over-confident: state statistic 8.8 per informed dof,
    ``FilterConfig.state_gate_probability``), the smoothed ATE is below the filter's, with and
    without SE(3) alignment.  The iterated smoother's passes (default 3) are reported,
    each with its ATE, and relinearizing lowers it below the first pass's (one RTS pass at the
    filter's linearization points).  Measured: filter 0.057 m, smoothed 0.0415 m after one
    pass, 0.0389 m after three (GTSAM's full batch on these images: 0.033 / 0.026 m)."""
    root = require_data(MH05)
    args = ["euroc", str(root), "--features", "images", "--method", "trifocal", "--no-timing", "--smooth",
            "--imu-noise-scale", "4"]  # fmt: skip
    r, rep, out = _run(args, tmp_path)
    _check_outputs(rep, out, ("trifocal",))
    tri = rep["methods"]["trifocal"]
    sm = tri["smoothed"]
    print(
        f"\nMH_05 part 1, --smooth: filter {tri['ate_rmse_m']:.3f} / {tri['ate_rmse_se3_m']:.3f} m, "
        f"smoothed {sm['ate_rmse_m']:.3f} / {sm['ate_rmse_se3_m']:.3f} m, fixed lag {sm['fixed_lag_ate_rmse_m']:.3f}"
    )
    assert sm["ate_rmse_m"] < tri["ate_rmse_m"] and sm["ate_rmse_se3_m"] < tri["ate_rmse_se3_m"]
    passes = sm["passes"]
    assert [q["pass"] for q in passes] == [1, 2, 3], passes
    assert passes[-1]["ate_rmse_m"] < passes[0]["ate_rmse_m"], passes
    assert abs(passes[-1]["ate_rmse_m"] - sm["ate_rmse_m"]) < 1e-12
    assert "smoother pass 3" in r.stdout
    assert (out / "trajectory_trifocal_smoothed.tum").exists()
    assert "trifocal smoothed" in r.stdout


def test_run_euroc_and_tumvi_synthetic_features(tmp_path):
    """EuRoC V1_01 and TUM-VI room1, 3 s of synthetic features along the real flights (one
    method: INS only and the others run in the real-image test above)."""
    require_data()
    for ds, path in (("euroc", "V1_01"), ("tumvi", "room1")):
        sub = tmp_path / ds
        sub.mkdir()
        _, rep, out = _run([ds, path, "--duration", "3", "--method", "trifocal", "--no-timing"], sub)
        _check_outputs(rep, out, ("trifocal",))
        assert rep["features"] == "synthetic" and rep["frontend"] is None


def test_run_sfly_rendered_and_eqvio_tracks(tmp_path):
    """1LoopDown with rendered downward images through the SIFT front end, and EqVIO's real
    feature tracks, 3 s each."""
    require_data()
    for ds, extra in (("sfly", ["--features", "rendered"]), ("eqvio", [])):
        sub = tmp_path / ds
        sub.mkdir()
        _, rep, out = _run([ds, "shared", "--duration", "3", "--method", "trifocal", "--no-timing", *extra], sub)
        _check_outputs(rep, out, ("trifocal",))
        assert rep["features"] == ("rendered" if ds == "sfly" else "tracks")
        if ds == "sfly":
            assert rep["frontend"] == "sift"


def test_run_with_loop_updates(tmp_path):
    """``--updates both``: loop triplets are scheduled and run beside the sequential ones
    (TUM-VI room1, synthetic features on the room's walls, loop pairs at least 2 s old)."""
    require_data()
    _, rep, out = _run(["tumvi", "room1", "--duration", "6", "--method", "trifocal", "--no-timing",
                        "--updates", "both", "--loop-min-age", "2"], tmp_path)  # fmt: skip
    _check_outputs(rep, out, ("trifocal",))
    assert rep["updates"] == "both" and rep["scheduled_loop"] > 0 and rep["scheduled_sequential"] > 0
    # loop updates ran, beside the sequential ones
    e = rep["methods"]["trifocal"]
    assert e["loop_updates"] > 0 and e["sequential_updates"] > 0
    assert e["loop_updates"] <= rep["scheduled_loop"] and e["sequential_updates"] <= rep["scheduled_sequential"]
