"""The experimental whole-sequence filter (issue 4 open): plumbing and the noise-free case."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.filter import Camera, FilterConfig, make_schedule, run_filter
from jaxnav.ins import nav_error, run_ins
from jaxnav.metrics import chi2_quantile
from jaxnav.sim import initial_covariance, simulate_run
from jaxnav.types import NavState


def _setup(short_world, clean: bool):
    w, arrays = short_world
    cfg = w.cfg
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(2), cfg=cfg)
    cam = Camera(*(jnp.asarray(x) for x in (w.camera.fx, w.camera.fy, w.camera.cx, w.camera.cy)),
                 jnp.asarray(w.R_cb), jnp.asarray(w.lever_arm), jnp.asarray(cfg.pixel_sigma))  # fmt: skip
    uv = arrays.kf_uv if clean else run.kf_uv
    sched = make_schedule(w.schedule, uv, "sequential")
    args = (run.nav0, jnp.asarray(initial_covariance(cfg)), jnp.diff(arrays.t), run.gyro[:-1], run.accel[:-1],
            cfg.imu_noise, jnp.array([0.0, 0.0, -cfg.gravity]), cam, sched)  # fmt: skip
    kf = w.schedule.kf_imu
    truth = NavState(arrays.p[kf], arrays.v[kf], arrays.C[kf], run.ba[kf], run.bg[kf])
    return w, arrays, run, args, truth


def test_ins_method_reproduces_run_ins_at_keyframes(short_world):
    w, arrays, run, args, _ = _setup(short_world, clean=True)
    out = run_filter(*args, FilterConfig(method="ins"))
    ref = run_ins(run.nav0, args[1], arrays.t, run.gyro, run.accel, w.cfg.imu_noise, gravity=(0, 0, -w.cfg.gravity))
    kf = w.schedule.kf_imu
    np.testing.assert_allclose(np.asarray(out.nav.p), np.asarray(ref.nav.p)[kf], atol=1e-9)
    # same arithmetic in a different op order: rounding accumulated over 2400 steps
    Pr = np.asarray(ref.P)[kf]
    np.testing.assert_allclose(np.asarray(out.P), Pr, rtol=1e-9, atol=1e-10 * np.abs(Pr).max())
    assert np.all(np.asarray(out.dof) == 0) and bool(np.all(np.asarray(out.finite)))


@pytest.mark.parametrize("method", ["trifocal", "threeview"])
def test_noise_free_images_clone_mode_is_consistent_and_corrects(short_world, method):
    """Noise-free image points (the filter still assumes 1 px): sequential clone-mode updates
    keep the 15-state NEES at the last keyframe below the 99.9 % χ²₁₅ quantile and cut the
    INS-only position error by more than 5x."""
    w, arrays, run, args, truth = _setup(short_world, clean=True)
    out = run_filter(*args, FilterConfig(method=method, mode="clone", updates="sequential"))
    ins = run_filter(*args, FilterConfig(method="ins"))
    e = np.asarray(nav_error(truth, out.nav))
    e_ins = np.asarray(nav_error(truth, ins.nav))
    P = np.asarray(out.P)
    nees = e[-1] @ np.linalg.solve(P[-1], e[-1])
    assert nees < chi2_quantile(0.999, 15)
    assert np.linalg.norm(e[-1, :3]) < np.linalg.norm(e_ins[-1, :3]) / 5
    assert bool(np.all(np.asarray(out.finite)))
    assert np.all(np.asarray(out.used)[2:, 0] >= w.cfg.min_triplets)
