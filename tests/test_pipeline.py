"""``jaxnav run`` on real sequences: synthetic features along real trajectories
(:mod:`jaxnav.sim.along`), real EqVIO tracks, IMU padding, faults and the CLI's errors.

Every filter run here has the same shapes (K = 96 keyframes, L = 42 IMU steps per interval,
M = 48 feature slots), so each method compiles once for the whole module: 1LoopDown at
0.2 s keyframes (every 10th frame of the 50 Hz camera), EuRoC V1_01 and the EqVIO replay at
0.2 s (every 4th frame of 20 Hz); 96 keyframes are 19 s.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from jaxnav.cli import run as run_cli
from jaxnav.episodes.features import centre_loop_finder
from jaxnav.episodes.keyframes import default_keyframe_every
from jaxnav.episodes.load import clean_imu, load_dataset
from jaxnav.episodes.real import filter_inputs_from_sequence, prepare
from jaxnav.evaluate import run_method
from jaxnav.results import summarize, write_outputs
from jaxnav.sim import along
from jaxnav.truth import interpolate_truth
from jaxnav.types import filter_camera_from

from .conftest import require_data

K, L, M = 96, 42, 48


def _prep(dataset: str, path: str, seq=None, **kw):  # noqa: ANN001
    require_data()
    seq, tracks = load_dataset(dataset, path) if seq is None else (seq, None)
    kw.setdefault("keyframe_every", 10 if dataset == "sfly" else 4)
    return prepare(dataset, seq, tracks=tracks, num_keyframes=K, pad_to=L, max_features=M, **kw)


@pytest.fixture(scope="module")
def sfly_seq():
    """The shared 1LoopDown sequence (read once)."""
    require_data()
    return load_dataset("sfly", "shared")[0]


@pytest.fixture(scope="module")
def sfly(sfly_seq):
    return _prep("sfly", "shared", sfly_seq)


@pytest.fixture(scope="module")
def sfly_ins(sfly):
    return run_method(sfly, "ins", timing=False)


def _ate(prep, r) -> float:
    return summarize(prep, r)["ate_rmse_m"]


# ---- along.py -----------------------------------------------------------------------------


def test_short_baselines_leave_out_sequential_and_loop_triplets_alike():
    """A triplet whose true camera baselines are shorter than ``min_baseline`` is not
    scheduled, loop triplets included: MH_04's slow start gave loop pairs 0.000 m apart
    (issue 35 note), the same degeneracy the sequential rule leaves out."""
    K, M = 12, 16
    centres = np.zeros((K, 3))
    centres[:, 0] = 0.5 * np.arange(K)
    centres[3] = centres[2]  # keyframes 2 and 3: the vehicle hovered (0 m apart)
    pixels = np.random.default_rng(0).uniform(0, 100, (M, 3, 2))
    pairs = {8: (2, 3), 10: (5, 6)}  # a hovering loop pair and a good one

    arrays, info = along.build_schedule(K, M, lambda i1, i2, k: pixels, centres=centres, min_baseline=0.02,
                                        loop=lambda k: pairs.get(k))  # fmt: skip
    assert not arrays["do_loop"][8] and arrays["do_loop"][10]
    assert info.skipped["loop: baseline too short"] == 1
    assert not arrays["do_seq"][4] and not arrays["do_seq"][3] and arrays["do_seq"][5]
    assert info.skipped["sequential: baseline too short"] == 2
    arrays, info = along.build_schedule(K, M, lambda i1, i2, k: pixels, centres=centres, min_baseline=0.0,
                                        loop=lambda k: pairs.get(k))  # fmt: skip
    assert arrays["do_loop"][8] and "loop: baseline too short" not in info.skipped


def test_interpolate_truth_slerp_and_spline():
    """Midway between two truth samples rotating about z by 0.2 rad, slerp gives exactly the
    0.1 rad rotation (a linear blend of DCMs would not be orthonormal); a quadratic position
    track is reproduced by the cubic spline to rounding; a time across a long gap is invalid."""
    from jaxnav.types import GroundTruth

    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0])
    yaw = 0.2 * t
    q = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    p = np.stack([t**2, 2 * t, 0 * t], axis=1)
    at = interpolate_truth(GroundTruth(t=t, p=p, q_wxyz=q), np.array([0.5, 2.5, 7.0]), max_gap=1.5)
    c, s = math.cos(0.1), math.sin(0.1)
    np.testing.assert_allclose(at.C[0], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    # the not-a-knot cubic spline reproduces every cubic exactly, so a quadratic to rounding
    np.testing.assert_allclose(at.p[1], [6.25, 5.0, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(at.v[1, 0], 5.0, atol=1e-12)
    np.testing.assert_allclose(at.v[1, 1], 2.0, atol=1e-9)  # spline derivative where no truth v
    assert at.valid.tolist() == [True, True, False]


def test_synthetic_observations_satisfy_the_trifocal_constraint(sfly, sfly_seq):
    """Noise-free synthetic pixels at the true poses: the trifocal residual of every scheduled
    triplet is zero to rounding (it would not be with a wrong frame, extrinsic or pixel
    convention), and the noisy ones are O(1 px / f) away."""
    import jax
    import jax.numpy as jnp

    from jaxnav.constraints import trifocal_residual

    seq = sfly_seq
    kf_t = sfly.kf_t[:12]
    from jaxnav.camera import PinholeCamera

    cam = PinholeCamera(fx=450.0, fy=450.0, cx=375.5, cy=239.5, width=752, height=480)
    R_cb = along.downward_R_cb(seq.accel)
    tr = along.synthetic_along(seq.truth, kf_t, cam, R_cb, np.zeros(3), pixel_sigma=0.0, max_features=M)
    sch = tr.schedule
    ks = np.nonzero(np.asarray(sch.do_seq))[0]
    assert len(ks) >= 8

    @jax.jit
    def residual(p, C, y):  # one compile: every triplet padded to M slots
        return trifocal_residual(p, C, y, R_cb=jnp.asarray(R_cb), lever_arm=jnp.zeros(3))

    worst = 0.0
    for k in ks:
        i1, i2 = (int(x) for x in np.asarray(sch.seq_idx[k]))
        uv = np.asarray(sch.seq_uv[k])
        y = np.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)
        idx = [i1, i2, int(k)]
        r = np.asarray(residual(jnp.asarray(tr.truth.p[idx]), jnp.asarray(tr.truth.C[idx]), jnp.asarray(y)))
        worst = max(worst, float(np.abs(r[np.asarray(sch.seq_mask[k])]).max()))
    assert worst < 1e-10, worst


# ---- IMU intervals --------------------------------------------------------------------------


def _irregular_imu(seed: int = 0):
    rng = np.random.default_rng(seed)
    dt = 0.005 * (1 + 0.2 * rng.uniform(-1, 1, 400))
    dt[[50, 51, 52, 200]] *= 3.0  # gaps: unequal sample counts between keyframes
    t = 100.0 + np.concatenate([[0.0], np.cumsum(dt)])
    n = len(t)
    gyro = 0.3 * np.stack([np.sin(t), np.cos(0.7 * t), 0.2 * np.sin(2 * t)], 1) + 0.01 * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, 9.81]) + 0.5 * np.stack([np.cos(t), np.sin(1.3 * t), 0 * t], 1)
    return t, gyro, accel


def _ins_vs_run_ins(t, gyro, accel, kf_t, ref_t, ref_gyro, ref_accel, pad_to):
    import jax.numpy as jnp

    from jaxnav.camera import PinholeCamera
    from jaxnav.filter import run_filter
    from jaxnav.ins import run_ins
    from jaxnav.rotations import euler_zyx_to_dcm
    from jaxnav.types import FilterConfig, FilterNoise, FilterSchedule, ImuNoise, NavState, Sequence

    seq = Sequence(name="irregular", t=t, gyro=gyro, accel=accel)
    Kk = len(kf_t)
    sched = FilterSchedule(jnp.zeros(Kk, bool), jnp.zeros((Kk, 2), jnp.int32), jnp.zeros((Kk, 4, 3, 2)),
                           jnp.zeros((Kk, 4), bool), jnp.zeros(Kk, bool), jnp.zeros((Kk, 2), jnp.int32),
                           jnp.zeros((Kk, 4, 3, 2)), jnp.zeros((Kk, 4), bool))  # fmt: skip
    nav0 = NavState(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, -0.2, 0.1]), euler_zyx_to_dcm(0.1, -0.05, 0.7),
                    jnp.array([0.01, 0.02, -0.03]), jnp.array([1e-3, -2e-3, 5e-4]))  # fmt: skip
    noise = ImuNoise(0.01, 1e-3, 1e-3, 1e-5)
    cam = filter_camera_from(PinholeCamera(1.0, 1.0, 0.0, 0.0, 2, 2), np.eye(3), np.zeros(3))
    inputs, iv, _ = filter_inputs_from_sequence(seq, kf_t, sched, cam, np.eye(15) * 1e-4, nav0=nav0, pad_to=pad_to)
    assert len(set(iv.counts.tolist())) > 1 and (iv.dts == 0).any()  # really unequal, really padded
    out = run_filter(inputs, FilterConfig(method="ins"), FilterNoise(noise, jnp.asarray(1.0)))
    i0 = int(np.searchsorted(ref_t, kf_t[0]))
    i1 = int(np.searchsorted(ref_t, kf_t[-1]))
    ref = run_ins(nav0, np.eye(15) * 1e-4, ref_t[i0 : i1 + 1], ref_gyro[i0 : i1 + 1], ref_accel[i0 : i1 + 1], noise,
                  gravity=(0.0, 0.0, -9.80665))  # fmt: skip
    at = np.searchsorted(ref_t[i0 : i1 + 1], kf_t)
    np.testing.assert_allclose(np.asarray(out.nav.p), np.asarray(ref.nav.p)[at], atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.asarray(out.nav.C), np.asarray(ref.nav.C)[at], atol=1e-11, rtol=0)
    Pr = np.asarray(ref.P)[at]
    np.testing.assert_allclose(np.asarray(out.P), Pr, rtol=1e-9, atol=1e-12 * np.abs(Pr).max())


def test_padding_unequal_intervals_matches_run_ins():
    """Keyframes on IMU samples with unequal sample counts between them (irregular stamps and
    gaps), padded with dt = 0 steps: the filter's INS equals run_ins over the raw samples to
    1e-9 m (both integrate the same samples in the same order; padding adds exact no-ops)."""
    t, gyro, accel = _irregular_imu()
    kf_t = t[[10, 47, 90, 130, 176, 199, 240, 290]]
    _ins_vs_run_ins(t, gyro, accel, kf_t, t, gyro, accel, pad_to=60)


def test_keyframe_between_samples_splits_the_held_sample():
    """Keyframe times between IMU stamps: the interval is split there and both parts hold the
    earlier sample, i.e. the same as run_ins over the record with that held sample inserted at
    each keyframe time (1e-9 m)."""
    t, gyro, accel = _irregular_imu(1)
    kf_t = 0.4 * t[[10, 47, 90, 130, 176, 199, 240, 290]] + 0.6 * t[[11, 48, 91, 131, 177, 200, 241, 291]]
    j = np.searchsorted(t, kf_t) - 1
    ref_t = np.concatenate([t, kf_t])
    order = np.argsort(ref_t, kind="stable")
    ref_g = np.concatenate([gyro, gyro[j]])[order]
    ref_a = np.concatenate([accel, accel[j]])[order]
    _ins_vs_run_ins(t, gyro, accel, kf_t, ref_t[order], ref_g, ref_a, pad_to=60)


def test_clean_imu_drops_nan_and_duplicates_and_reports_gaps():
    t, gyro, accel = _irregular_imu()
    t2 = np.insert(t, 100, t[99])  # duplicated stamp
    g2 = np.insert(gyro, 100, gyro[99], axis=0)
    a2 = np.insert(accel, 100, accel[99], axis=0)
    g2[7, 1] = np.nan
    tc, gc, ac, notes = clean_imu(t2, g2, a2, gap_factor=2.0)
    assert len(tc) == len(t) - 1 and np.all(np.diff(tc) > 0) and np.isfinite(gc).all()
    text = " ".join(notes)
    assert "NaN" in text and "duplicates" in text and "gaps" in text


# ---- real sequences -------------------------------------------------------------------------


def test_sfly_1loopdown_synthetic_trifocal_and_threeview_beat_ins(sfly, sfly_ins):
    """1LoopDown (real IMU, Vicon truth, synthetic 50 Hz downward camera): INS only drifts by
    tens of metres in 19 s (ATE 54.5 m: uncompensated 0.014 rad/s gyro bias, 2 % accelerometer
    scale); trifocal updates keep the ATE 116x lower (0.47 m; 0.58 m with another landmark and
    noise seed), three-view 21x (2.55 m), measured 2026-12-13.  Asserted: 20x and 5x, which
    a filter that is lost (gate rejecting every feature after the 2 s hover near t = 10 s, as
    with a 5x smaller accelerometer noise: 6.3 m) fails, with margin for the realization."""
    ins = _ate(sfly, sfly_ins)
    res = {m: run_method(sfly, m, timing=(m == "trifocal"), max_timed=6) for m in ("threeview", "trifocal")}
    tri, tv = _ate(sfly, res["trifocal"]), _ate(sfly, res["threeview"])
    print(f"\n1LoopDown ATE: ins {ins:.3f} m, threeview {tv:.3f} m ({ins / tv:.1f}x), trifocal {tri:.3f} m "
          f"({ins / tri:.1f}x)")  # fmt: skip
    assert ins > 10.0
    assert tri < ins / 20 and tv < ins / 5
    for r in res.values():
        assert r.finite and r.ran.sum() > K / 3
    e = summarize(sfly, res["trifocal"])
    assert e["update_time_ms_median"] is not None and 0 < e["update_time_ms_median"] <= e["update_time_ms_max"]


def test_whole_1loopdown_trifocal_below_epipolar(sfly_seq):
    """The paper's comparison on its own flight, whole (32 s, real IMU and Vicon, synthetic
    downward camera; the start found by :func:`jaxnav.episodes.real.prepare`): the trifocal filter's
    ATE is below the epipolar one's.  Measured: trifocal 0.822 m, epipolar 1.615 m; with the
    joint NIS test read at the final Gauss-Newton linearization
    (``joint_test_statistic="final"``) trifocal was 1.699 m, above epipolar
    (docs/consistency.md, §9.10)."""
    ep = prepare("sfly", sfly_seq, features="synthetic", start=None)
    ate = {m: _ate(ep, run_method(ep, m, timing=False)) for m in ("epipolar", "trifocal")}
    print(f"\nwhole 1LoopDown ATE: {ate}")
    assert ate["trifocal"] < ate["epipolar"], ate


def test_vanishing_features_are_skipped_without_nan(sfly, sfly_ins, sfly_seq):
    """No features for 3 s (keyframes 8-11 s after the start): every triplet touching those
    keyframes is unscheduled, so the filter skips them (dof 0) and coasts on the INS; the
    output stays finite and, with updates before and after, far below INS only."""
    prep = prepare("sfly", sfly_seq, keyframe_every=10, num_keyframes=K, pad_to=L, max_features=M,
                      blackout=[(8.0, 11.0)])  # fmt: skip
    rel = prep.kf_t - prep.kf_t[0]
    dark = (rel >= 8.0) & (rel <= 11.0)
    assert prep.provenance["zero_feature_keyframes"] == dark.sum() > 10
    r = run_method(prep, "trifocal", timing=False)
    hit = np.zeros(K, bool)
    for k in range(2, K):
        hit[k] = dark[k - 2 : k + 1].any()
    assert not np.asarray(prep.inputs.schedule.do_seq)[hit].any()
    assert np.all(np.asarray(r.out.dof)[hit] == 0)
    assert r.ran[~hit].sum() > K / 3
    assert r.finite and np.isfinite(r.p).all() and np.isfinite(np.asarray(r.out.P)).all()
    ate, ins = _ate(prep, r), _ate(sfly, sfly_ins)
    print(f"\n1LoopDown with a 3 s feature blackout: trifocal ATE {ate:.3f} m (INS only {ins:.3f} m)")
    assert ate < ins / 5


def test_euroc_v101_synthetic_runs_finite_beats_ins_and_writes_outputs(tmp_path):
    """EuRoC V1_01 (shared copy, 6-25 s: the MAV moves), cam0 with the real intrinsics and
    T_BS looking at a synthetic room: trifocal ATE 0.46 m, 6.7x below INS only (3.10 m),
    measured; asserted 3x.  The outputs (report.json, TUM trajectories, figures) are written and hold
    no NaN."""
    prep = _prep("euroc", "V1_01", start=6.0)
    res = {m: run_method(prep, m, timing=(m == "trifocal"), max_timed=4) for m in ("ins", "trifocal")}
    ins, tri = _ate(prep, res["ins"]), _ate(prep, res["trifocal"])
    print(f"\nEuRoC V1_01 ATE: ins {ins:.3f} m, trifocal {tri:.3f} m ({ins / tri:.1f}x)")
    assert res["trifocal"].finite and tri < ins / 3
    rep = write_outputs(tmp_path, prep, res)
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk["methods"]["trifocal"]["ate_rmse_m"] == pytest.approx(tri)
    for key in ("ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "update_time_ms_median",
                "update_time_ms_max", "features_per_update_mean"):  # fmt: skip
        assert math.isfinite(rep["methods"]["trifocal"][key])
    tum = np.loadtxt(tmp_path / "trajectory_trifocal.tum")
    assert tum.shape == (K, 8) and np.isfinite(tum).all()
    np.testing.assert_allclose(tum[:, 0], prep.kf_t)  # the dataset's own clock
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-12)
    for name in ("features_per_update.png", "update_time.png", "position_error.png", "truth.tum"):
        assert (tmp_path / name).stat().st_size > 0


def test_eqvio_real_tracks_run_finite_and_beat_ins():
    """EqVIO's real feature tracks (first 30 s of V1_01, from 5 s): trifocal with real
    features stays finite: ATE 0.11 m against 3.43 m for INS only (32x, measured); asserted
    4x (the tracks carry real outliers and real pixel errors, hence the margin)."""
    prep = _prep("eqvio", "shared", features="tracks", start=5.0)
    assert prep.provenance["scheduled_sequential"] > K / 2
    res = {m: run_method(prep, m, timing=False) for m in ("ins", "trifocal")}
    ins, tri = _ate(prep, res["ins"]), _ate(prep, res["trifocal"])
    print(f"\nEqVIO tracks ATE: ins {ins:.3f} m, trifocal {tri:.3f} m ({ins / tri:.1f}x)")
    assert res["trifocal"].finite and tri < ins / 4


# ---- the command -----------------------------------------------------------------------------


def _args(**kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    run_cli.add_parser(sub)
    argv = ["run", kw.pop("dataset"), kw.pop("path")]
    for k, v in kw.items():
        argv += [f"--{k}"] if v is True else [f"--{k}", str(v)]
    return p.parse_args(argv)


def test_cmd_run_missing_path_exits_with_a_clear_message(tmp_path):
    missing = tmp_path / "no_such_folder"
    with pytest.raises(SystemExit) as e:
        run_cli.cmd_run(_args(dataset="euroc", path=str(missing), out=str(tmp_path / "o1")))
    assert str(missing) in str(e.value.code) and "does not exist" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        run_cli.cmd_run(_args(dataset="sfly", path=str(missing), out=str(tmp_path / "o2")))
    assert str(missing) in str(e.value.code)


def test_cmd_run_missing_calibration_and_bad_imu_rows(tmp_path):
    """An ASL folder with IMU and truth but no cam0/sensor.yaml: a clear message, no
    traceback; a NaN IMU row: the reader's message, naming the file and line."""
    mav0 = tmp_path / "seq" / "mav0"
    (mav0 / "imu0").mkdir(parents=True)
    (mav0 / "state_groundtruth_estimate0").mkdir()
    (mav0 / "cam0").mkdir()
    t = (1_000_000_000 + np.arange(400) * 5_000_000).astype(np.int64)
    rows = [f"{ti},0,0,0,0,0,9.81" for ti in t]
    (mav0 / "imu0" / "data.csv").write_text("#t,wx,wy,wz,ax,ay,az\n" + "\n".join(rows) + "\n")
    gt = [f"{ti},{i * 1e-3},0,1,1,0,0,0,0.2,0,0,0,0,0,0,0,0" for i, ti in enumerate(t)]
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(gt) + "\n")
    (mav0 / "cam0" / "data.csv").write_text("\n".join(f"{ti},{ti}.png" for ti in t[::10]) + "\n")
    with pytest.raises(SystemExit) as e:
        run_cli.cmd_run(_args(dataset="euroc", path=str(tmp_path / "seq"), out=str(tmp_path / "o")))
    assert "no camera calibration" in str(e.value.code)
    assert str(mav0 / "cam0" / "sensor.yaml") in str(e.value.code)  # the file it looked for
    rows[50] = f"{t[50]},nan,0,0,0,0,9.81"
    (mav0 / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(SystemExit) as e:
        run_cli.cmd_run(_args(dataset="euroc", path=str(tmp_path / "seq"), out=str(tmp_path / "o"), force=True))
    assert "data.csv" in str(e.value.code)


def test_cmd_run_refuses_a_non_empty_out(tmp_path):
    require_data()
    out = tmp_path / "full"
    out.mkdir()
    (out / "x").write_text("keep")
    with pytest.raises(SystemExit) as e:
        run_cli.cmd_run(_args(dataset="sfly", path="shared", out=str(out)))
    assert "not empty" in str(e.value.code)


# ---- rendered images end to end, wrong matches on real tracks ------------------------------


def test_sfly_rendered_images_end_to_end_beat_ins(sfly, sfly_ins, sfly_seq, tmp_path):
    """Render → SIFT → RANSAC → triplets → trifocal IEKF on 1LoopDown: downward views of a
    textured floor rendered at the Vicon poses of the same 96 keyframes (0.2 s, 19 s) as the
    synthetic-feature prep, so that prep's INS run is the baseline (INS ignores features; the
    keyframe times are checked equal).  Measured 2026-12-14: render + front end 10 s, 88 of
    the 94 possible triplets scheduled (the other 6 are the hover near t = 10 s, "baseline too
    short", not a front-end failure), each with the full M = 48 matches, all 88 updates ran;
    trifocal ATE 0.24 m against 54.5 m INS only (226x).  Asserted: >= 80 % of the keyframes
    after the second scheduled, >= M/2 matches per scheduled triplet, >= 90 % of them run,
    ATE < 1 m and < INS/20 (the bound of the synthetic test, which a lost filter, 6.3 m, fails).
    Rendering is seeded and SIFT deterministic, so the margin only has to cover OpenCV/BLAS
    versions, not a noise realization."""
    prep = _prep("sfly", "shared", sfly_seq, features="rendered", cache_dir=tmp_path / "frontend")
    np.testing.assert_array_equal(prep.kf_t, sfly.kf_t)
    sch = prep.inputs.schedule
    do = np.asarray(sch.do_seq)
    n = np.asarray(sch.seq_mask).sum(axis=1)
    r = run_method(prep, "trifocal", timing=False)
    ins, tri = _ate(sfly, sfly_ins), _ate(prep, r)
    print(f"\n1LoopDown rendered: {int(do.sum())}/{K - 2} triplets scheduled, matches per triplet "
          f"min {int(n[do].min()) if do.any() else 0} mean {n[do].mean():.1f}, updates ran {int(r.ran.sum())}, "
          f"used per update {r.used[r.ran].mean():.1f}; ATE trifocal {tri:.3f} m, ins {ins:.3f} m "
          f"({ins / tri:.0f}x); skipped {prep.provenance['skipped_triplets']}")  # fmt: skip
    assert do[2:].mean() >= 0.8
    assert n[do].min() >= M // 2
    assert r.ran[do].mean() >= 0.9 and r.used[r.ran].mean() >= M // 2
    assert r.finite and np.isfinite(r.p).all() and np.isfinite(np.asarray(r.out.P)).all()
    assert tri < 1.0 and tri < ins / 20


_WRONG_SEEDS = range(12)


def _wrong_matches(schedule, fraction: float, seed: int):
    """A copy of ``schedule.seq_uv`` where, in every scheduled sequential triplet,
    ``round(fraction * n_valid)`` valid slots get the third-view pixel of another (random)
    valid feature of the same image; returns ``(uv, corrupted (K, M), displacement px (K, M))``."""
    rng = np.random.default_rng(seed)
    uv0 = np.asarray(schedule.seq_uv)
    mask = np.asarray(schedule.seq_mask)
    uv, bad, dist = uv0.copy(), np.zeros(mask.shape, bool), np.zeros(mask.shape)
    for k in np.nonzero(np.asarray(schedule.do_seq))[0]:
        valid = np.nonzero(mask[k])[0]
        for j in rng.choice(valid, int(round(fraction * len(valid))), replace=False):
            o = rng.choice(valid[valid != j])
            uv[k, j, 2] = uv0[k, o, 2]
            bad[k, j] = True
            dist[k, j] = np.linalg.norm(uv0[k, o, 2] - uv0[k, j, 2])
    return uv, bad, dist


@pytest.fixture(scope="module")
def eqvio_wrong_matches():
    """EqVIO real tracks (as in the EqVIO test) with 30 % wrong third-view matches, trifocal with
    the default gate, for 12 seeds of the corruption; plus the clean and INS-only runs."""
    import jax
    import jax.numpy as jnp

    from jaxnav.filter import run_filter
    from jaxnav.metrics import ate
    from jaxnav.types import FilterConfig

    prep = _prep("eqvio", "shared", features="tracks", start=5.0)
    v = prep.truth_valid
    cfg = FilterConfig(method="trifocal")

    def run(schedule):
        out = jax.block_until_ready(run_filter(prep.inputs._replace(schedule=schedule), cfg, prep.noise))
        p = np.asarray(out.nav.p)
        return out, (ate(p[v], prep.truth_p[v], align="none").rmse if np.isfinite(p).all() else math.inf)

    sch = prep.inputs.schedule
    clean = run(sch)
    runs = []
    for seed in _WRONG_SEEDS:
        uv, bad, dist = _wrong_matches(sch, 0.3, seed)
        out, a = run(sch._replace(seq_uv=jnp.asarray(uv)))
        runs.append((seed, out, a, bad, dist))
    return prep, clean, _ate(prep, run_method(prep, "ins", timing=False)), runs


def test_eqvio_30pct_wrong_matches_are_gated_without_nan(eqvio_wrong_matches):
    """Faults on real data: 30 % of every scheduled triplet's valid slots get the third-view
    pixel of another feature of the same image (a swapped match, typically hundreds of px
    off: median 330 px).  For every one of 12 corruption seeds the filter emits no NaN or Inf
    (state, covariance, NIS), reports what it skipped (``used`` = the gate's survivors, fewer
    than handed over wherever a wrong match was handed over), and gates the wrong matches.
    With the prior gate alone, 1-4 of 544 corrupted slots passed per seed (pooled 0.44 %),
    mostly at the first update (keyframe 3, prior = P0, where the innovation covariance is
    dominated by H P0 Hᵀ and the 0.999 χ² gate is wide); with the consensus re-gate (default,
    2 rounds) 0-3 per seed (20 of 6528 pooled, 0.31 %; measured 2026-12-14).  Asserted:
    <= 5 % per seed and <= 3 % pooled.  Without a working gate every corrupted
    slot would be used (the gate is the only thing that drops a valid slot; the clean run
    keeps 97 % of its features), so the bound separates a gate from none with wide margin."""
    prep, (out0, ate0), ins, runs = eqvio_wrong_matches
    mask = np.asarray(prep.inputs.schedule.seq_mask)
    do = np.asarray(prep.inputs.schedule.do_seq)
    passed_all = n_bad_all = 0
    for seed, out, a, bad, dist in runs:
        fu = np.asarray(out.feature_used[:, 0, :])
        used = np.asarray(out.used[:, 0])
        passed = int((fu & bad).sum())
        print(f"\nseed {seed}: corrupted {int(bad.sum())} (median {np.median(dist[bad]):.0f} px), passed {passed} "
              f"at keyframes {sorted({int(k) for k in np.nonzero(fu & bad)[0]})}, clean kept "
              f"{fu[mask & ~bad & do[:, None]].mean():.3f}, ATE {a:.3f} m", end="")  # fmt: skip
        assert bool(np.all(np.asarray(out.finite)))
        for x in (out.nav.p, out.nav.C, out.nav.v, out.P, out.nis):
            assert np.isfinite(np.asarray(x)).all()
        assert not (fu & ~mask).any()  # only valid slots can be used
        np.testing.assert_array_equal(used, fu.sum(axis=1))
        assert np.all(used[do] < mask[do].sum(axis=1))  # every triplet had wrong matches handed over
        assert passed <= 0.05 * bad.sum()
        passed_all += passed
        n_bad_all += int(bad.sum())
    fu0 = np.asarray(out0.feature_used[:, 0, :])
    print(f"\nclean run: kept {fu0[mask & do[:, None]].mean():.3f}, ATE {ate0:.3f} m; INS {ins:.3f} m; "
          f"pooled wrong matches passed {passed_all}/{n_bad_all} = {passed_all / n_bad_all:.4f}")  # fmt: skip
    assert passed_all <= 0.03 * n_bad_all


def test_eqvio_30pct_wrong_matches_recover(eqvio_wrong_matches):
    """The other half of the issue's fault claim, "... gates the outliers and recovers": with
    30 % wrong matches the trifocal run stays near the clean one.  Asserted for every seed:
    ATE <= 2x clean and <= INS/3, clean features kept >= 85 % (clean run: 97 %).

    Before the consensus re-gate (``FilterConfig.consensus``, MATH.md §9.4) 5 of 12 seeds
    diverged (ATE 7-79 m, worse than INS only): one or two swapped matches passed the prior
    gate at keyframes 3-9, where P is still P0, and the biased state then gated out the clean
    features.  Measured 2026-12-14 with it (2 rounds): every seed 0.091-0.181 m (<= 1.7x
    clean 0.107 m; INS only 3.43 m), clean features kept 96.2-97.2 %."""
    prep, (out0, ate0), ins, runs = eqvio_wrong_matches
    mask = np.asarray(prep.inputs.schedule.seq_mask)
    do = np.asarray(prep.inputs.schedule.do_seq)
    bad_seeds = []
    for seed, out, a, bad, _ in runs:
        fu = np.asarray(out.feature_used[:, 0, :])
        kept = fu[mask & ~bad & do[:, None]].mean()
        print(f"\nseed {seed}: ATE {a:.3f} m ({a / ate0:.1f}x clean {ate0:.3f} m), clean kept {kept:.3f}", end="")
        if not (a <= 2 * ate0 and a <= ins / 3 and kept >= 0.85):
            bad_seeds.append(seed)
    print(f"\nnot recovered: seeds {bad_seeds} (INS only {ins:.3f} m)")
    assert not bad_seeds


# ---- loop triplets for image features --------------------------------------------------------


def test_centre_loop_finder_picks_overlapping_older_pairs():
    """A circle of radius 2 m flown twice at 1.5 m height (downward camera), keyframes every
    0.5 s: a loop pair is a consecutive pair at least ``min_age`` s older whose centres are
    within ``max_offset`` x height of keyframe k's horizontally and whose optical axes are
    within 30°; the farthest qualifying pair is taken; at most one loop per ``interval``."""
    kf_t = np.arange(0.0, 40.0, 0.5)
    a = 2 * np.pi * kf_t / 20.0
    centres = np.stack([2 * np.cos(a), 2 * np.sin(a), np.full_like(a, 1.5)], axis=1)
    down = np.diag([1.0, -1.0, -1.0])  # camera z along n's -z
    R_nc = np.repeat(down[None], len(kf_t), axis=0)
    find = centre_loop_finder(centres, R_nc, kf_t, min_age=10.0, interval=2.0, max_offset=0.35)
    pairs = {k: find(k) for k in range(2, len(kf_t))}
    loops = {k: p for k, p in pairs.items() if p is not None}
    assert all(kf_t[k] >= 20.0 for k in loops)  # first-pass places are revisited after 20 s
    assert len(loops) >= 8
    ks = sorted(loops)
    assert np.all(np.diff(kf_t[ks]) >= 2.0 - 1e-9)
    for k, (i1, i2) in loops.items():
        assert i2 == i1 + 1 and kf_t[k] - kf_t[i2] >= 10.0
        d = np.linalg.norm(centres[[i1, i2], :2] - centres[k, :2], axis=1)
        assert d.max() <= 0.35 * 1.5 + 1e-12
        # no qualifying pair is farther (the finder keeps the widest baseline)
        for i in range(len(kf_t) - 1):
            if kf_t[k] - kf_t[i + 1] >= 10.0:
                di = np.linalg.norm(centres[[i, i + 1], :2] - centres[k, :2], axis=1).max()
                assert di <= d.max() + 1e-12 or di > 0.35 * 1.5
    # a camera turned away (optical axes 90° apart) never pairs
    side = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    R_mixed = R_nc.copy()
    R_mixed[kf_t >= 20.0] = side
    find = centre_loop_finder(centres, R_mixed, kf_t, min_age=10.0)
    assert all(find(k) is None for k in range(2, len(kf_t)))


def test_loop_triplets_need_a_config_that_keeps_keyframes():
    """With ``updates="sequential"`` the filter keeps 3 keyframes; a schedule with loop
    triplets is refused with a message naming the field, before anything is compiled."""
    import jax
    import jax.numpy as jnp

    from jaxnav.episodes.simulated import filter_inputs, filter_noise
    from jaxnav.filter import run_filter
    from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
    from jaxnav.types import FilterConfig

    cfg = get_preset("paper-loop").replace(duration=2.0, max_features=8)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = simulate_run(arrays, jax.random.key(0), cfg)
    inputs = filter_inputs(w, arrays, run, "sequential")
    sch = inputs.schedule
    bad = inputs._replace(schedule=sch._replace(do_loop=jnp.asarray(np.arange(sch.do_loop.shape[0]) == 3)))
    with pytest.raises(ValueError, match="do_loop.*updates = 'sequential'"):
        run_filter(bad, FilterConfig(), filter_noise(cfg))
    # INS only makes no update: it runs on a loop schedule under any update mode (``jaxnav
    # simulate --mode loop`` runs INS once, with the sequential configuration, on the loop inputs)
    out = run_filter(bad, FilterConfig(method="ins"), filter_noise(cfg))
    assert np.all(np.asarray(out.dof) == 0) and bool(np.all(np.asarray(out.finite)))


def test_default_keyframe_spacing_follows_the_frame_times():
    """0.2 s keyframes whatever the listed frame rate (issue 14): 10 frames at 50 Hz, 4 at
    20 Hz, 2 at 10 Hz (a folder holding every second 20 Hz frame), and dropped frames do not
    move the median interval."""
    t = np.arange(0.0, 10.0, 0.05)
    assert default_keyframe_every(np.arange(0.0, 10.0, 0.02)) == 10
    assert default_keyframe_every(t) == 4
    assert default_keyframe_every(t[::2]) == 2
    dropped = np.delete(t, np.arange(5, 200, 17))  # 6 % of the frames missing
    assert default_keyframe_every(dropped) == 4
    assert default_keyframe_every(np.array([1.0])) == 1
