"""Simulator: kinematics, observations, schedule and the statistics of the random runs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.camera import camera_pose, project
from jaxnav.rotations import skew
from jaxnav.sim import build_world, get_preset, simulate_run, simulate_runs, trajectory_kinematics


def test_kinematics_are_consistent_by_finite_differences():
    cfg = get_preset("paper-loop")
    t = np.array([3.0, 50.0, 120.0])
    h = 1e-5
    p, v, C, w, f = trajectory_kinematics(cfg, t)
    pp, vp, Cp, _, _ = trajectory_kinematics(cfg, t + h)
    pm, vm, Cm, _, _ = trajectory_kinematics(cfg, t - h)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-8)
    acc = (vp - vm) / (2 * h)
    g = np.array([0.0, 0.0, -cfg.gravity])
    np.testing.assert_allclose(np.einsum("nij,nj->ni", C, f), acc - g, atol=1e-7)
    Cdot = (Cp - Cm) / (2 * h)
    np.testing.assert_allclose(Cdot, C @ np.asarray(skew(w)), atol=1e-8)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", C, C), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-13)
    assert np.all(np.abs(np.linalg.norm(v, axis=1) - 0.95) < 0.3)  # about 1 m/s (MATH §12.4)


def test_observations_reproject_from_truth(short_world):
    w, _ = short_world
    assert w.obs_mask.sum(axis=1).min() >= 30
    for k in (0, 57, len(w.frame_imu) - 1):
        j = w.frame_imu[k]
        R, c = camera_pose(w.p[j], w.C[j], w.R_cb, w.lever_arm)
        m = w.obs_mask[k]
        xy, depth = project(w.landmarks[w.obs_ids[k, m]], R, c)
        uv = np.asarray(w.camera.normalized_to_pixel(xy))
        np.testing.assert_allclose(uv, w.obs_uv[k, m], atol=1e-9)
        assert np.all(np.asarray(depth) > 0)
        assert np.all(np.asarray(w.camera.in_image(w.obs_uv[k, m])))
        assert np.all(w.obs_ids[k, ~m] == -1) and np.all(w.obs_uv[k, ~m] == 0.0)
    assert np.all(np.isfinite(w.obs_uv))


def test_sequential_schedule_matches_ids(short_world):
    w, _ = short_world
    s = w.schedule
    assert np.all(np.diff(s.kf_t) == pytest.approx(0.5))
    assert not s.seq_valid[:2].any() and s.seq_valid[2:].all()
    ids = w.obs_ids[s.kf_frame]
    for k in np.nonzero(s.seq_valid)[0]:
        i1, i2 = s.seq_idx[k]
        assert (i1, i2) == (k - 2, k - 1)
        sl = s.seq_slots[k][s.seq_mask[k]]
        assert len(sl) >= w.cfg.min_triplets
        np.testing.assert_array_equal(ids[i1, sl[:, 0]], ids[k, sl[:, 2]])
        np.testing.assert_array_equal(ids[i2, sl[:, 1]], ids[k, sl[:, 2]])
    assert not s.loop_valid.any()  # 12 s: no second pass


def test_loop_schedule_revisits_first_pass(full_world):
    w, _ = full_world
    s = w.schedule
    loops = np.nonzero(s.loop_valid)[0]
    assert len(loops) >= 10
    assert np.all(np.diff(s.kf_t[loops]) >= w.cfg.loop_interval - 1e-9)
    ids = w.obs_ids[s.kf_frame]
    for k in loops:
        i1, i2 = s.loop_idx[k]
        assert s.kf_pass[i1] == s.kf_pass[i2] == 0 and s.kf_pass[k] >= 1 and i2 == i1 + 1
        assert s.kf_t[k] - s.kf_t[i2] >= 0.5 * w.cfg.loop_period
        # the revisit is over the same ground: camera centres within a footprint
        assert np.linalg.norm(w.p[s.kf_imu[k], :2] - w.p[s.kf_imu[i2], :2]) < 6.0
        sl = s.loop_slots[k][s.loop_mask[k]]
        np.testing.assert_array_equal(ids[i1, sl[:, 0]], ids[k, sl[:, 2]])


def test_runs_are_reproducible_independent_and_have_the_stated_noise(short_world):
    w, arrays = short_world
    cfg = w.cfg
    r1 = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(3), cfg=cfg)
    r2 = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(3), cfg=cfg)
    np.testing.assert_array_equal(np.asarray(r1.gyro), np.asarray(r2.gyro))
    runs = jax.jit(simulate_runs, static_argnames="cfg")(arrays, jax.vmap(jax.random.key)(jnp.arange(400)), cfg=cfg)
    dt = 1.0 / cfg.imu_rate_hz
    # white noise: per-sample std σ/√dt; with 400 × 2401 × 3 samples the std of the sample
    # std is below 0.1 %: 1 % tolerance
    na = np.asarray(runs.accel - arrays.f - runs.ba)
    ng = np.asarray(runs.gyro - arrays.omega - runs.bg)
    assert abs(na.std() / (cfg.imu_noise.sigma_a / np.sqrt(dt)) - 1) < 0.01
    assert abs(ng.std() / (cfg.imu_noise.sigma_g / np.sqrt(dt)) - 1) < 0.01
    # turn-on biases and initial errors: sample std over 400 runs × 3 axes within 4σ of the
    # sampling error of a std estimate, σ/√(2n) with n = 1200
    tol = 4.0 / np.sqrt(2 * 1200)
    ba0 = np.asarray(runs.ba[:, 0])
    assert abs(ba0.std() / cfg.accel_bias_sigma - 1) < tol
    sig = np.asarray(cfg.initial_sigmas())
    dx0 = np.asarray(runs.dx0)
    assert abs(dx0[:, 0:3].std() / sig[0] - 1) < tol
    # bias random walk: the variance of b(T) − b(0) grows as σ_b² T
    T = arrays.t[-1]
    drift = np.asarray(runs.bg[:, -1] - runs.bg[:, 0])
    assert abs(drift.std() / (cfg.imu_noise.sigma_bg * np.sqrt(T)) - 1) < tol
    # pixel noise only where a slot is filled; empty slots stay exactly 0 (no NaN padding)
    mask = np.asarray(arrays.kf_mask)
    px = np.asarray(runs.kf_uv) - np.asarray(arrays.kf_uv)[None]
    assert abs(px[:, mask].std() / cfg.pixel_sigma - 1) < 0.01
    assert np.all(np.asarray(runs.kf_uv)[:, ~mask] == 0.0)
    # the initial estimate differs from the truth by exactly −δx0
    from jaxnav.error_state import nav_error
    from jaxnav.sim import true_state

    e = nav_error(true_state(arrays, r1, 0), r1.nav0)
    np.testing.assert_allclose(np.asarray(e), np.asarray(r1.dx0), atol=1e-12)


def test_indelman_preset_geometry():
    cfg = get_preset("indelman").replace(duration=20.0)
    w = build_world(cfg)
    assert cfg.focal_px == 1570.0 and cfg.image_width == 300 and cfg.image_height == 200
    assert w.schedule.seq_valid[2:].all()
    k0, k1 = w.schedule.kf_imu[:2]
    baseline = np.linalg.norm(w.p[k1] - w.p[k0])
    # 0.5 s between keyframes at 70-126 m/s around the ellipse (mean 100 m/s)
    assert baseline == pytest.approx(0.5 * np.linalg.norm(w.v[k0]), rel=0.02)
    assert 60.0 < np.linalg.norm(w.v, axis=1).mean() / 1.0 < 140.0


def test_bad_configuration_is_a_clear_error():
    with pytest.raises(ValueError, match="whole multiple"):
        build_world(get_preset("paper-loop").replace(camera_rate_hz=30.0, duration=5.0))
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("nope")
