"""The update's linearization (MATH.md §9.6-9.8): the image points' Sampson point, the
right-invariant error coordinates and the noise-independent Jacobian of the mean.

Each test can fail: the bias test is run with the old linearization too and must fail
there; the null-space test is checked against the standard coordinates, where the yaw
direction depends on the estimate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.episodes.simulated import filter_camera, filter_inputs, filter_noise, keyframe_truth
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter, triplet_update
from jaxnav.iekf import select
from jaxnav.linearize import linearize_features
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.types import FilterConfig, NavState
from jaxnav.update import joint_jacobian, joint_spans

SIM = jax.jit(simulate_run, static_argnames="cfg")
# 3 px and 0.2 s keyframes: the errors-in-variables bias of the measured-point linearization
# (it grows as σ_px² / parallax²) is then a few standard errors of a 300-draw mean
BIAS_WORLD = get_preset("paper-loop").replace(duration=20.0, pixel_sigma=3.0, keyframe_every=4)
PLAIN = dict(gate_probability=None, consensus=0, joint_gate_probability=None)
POSE = [0, 1, 2, 6, 7, 8]


@pytest.fixture(scope="module")
def bias_setup():
    """The true state at the last keyframe of a 20 s run, a realistic joint prior (the
    filter's covariance there, cloned, plus a little independent pose noise) and the
    noise-free pixels of its sequential triplet."""
    cfg = BIAS_WORLD
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = SIM(arrays, jax.random.key(0), cfg=cfg)
    inputs = filter_inputs(w, arrays, run, "sequential", reference=True)
    out = run_filter(inputs, FilterConfig(), filter_noise(cfg))
    truth = keyframe_truth(w, arrays, run)
    k = len(w.schedule.kf_t) - 1
    assert bool(np.asarray(inputs.schedule.do_seq)[k])
    P15 = np.asarray(out.P[k - 1])
    J = np.zeros((27, 15))
    J[:15] = np.eye(15)
    J[15:21] = np.eye(15)[POSE]
    J[21:27] = np.eye(15)[POSE]
    P = J @ P15 @ J.T + np.diag([0.0] * 15 + [1e-4] * 3 + [1e-8] * 3 + [4e-4] * 3 + [4e-8] * 3)
    nav = NavState(*(x[k] for x in truth))
    past_p = jnp.stack([truth.p[k - 2], truth.p[k - 1]])
    past_C = jnp.stack([truth.C[k - 2], truth.C[k - 1]])
    clean = inputs.reference.seq_uv[k]
    mask = inputs.schedule.seq_mask[k]
    return cfg, filter_camera(w), jnp.asarray(P), nav, past_p, past_C, clean, mask


def _mean_correction_t(setup, fc: FilterConfig, draws: int = 300) -> np.ndarray:
    """t-statistics ``mean / (sd / √N)`` of the 15 components of one update's correction,
    started at the true state, over ``draws`` fresh pixel-noise draws."""
    cfg, cam, P, nav, past_p, past_C, clean, mask = setup
    sig = jnp.asarray(cfg.pixel_sigma)

    @jax.jit
    def one(key: jax.Array) -> jax.Array:
        uv = jnp.where(mask[:, None, None], clean + sig * jax.random.normal(key, clean.shape), clean)
        res = triplet_update(fc, cam, sig, nav, P, past_p, past_C, uv, mask)
        return -nav_error(nav, res.nav)  # estimate − truth = the correction

    d = np.asarray(jax.lax.map(one, jax.vmap(jax.random.key)(jnp.arange(1000, 1000 + draws))))
    return d.mean(0) / (d.std(0, ddof=1) / np.sqrt(draws))


@pytest.mark.parametrize("method", ["trifocal", "threeview", "epipolar"])
def test_single_update_is_unbiased_at_the_sampson_point(bias_setup, method):
    """MATH.md §9.7: one update started at the true state has a mean correction of zero
    within 3σ/√N in all 15 components with the image points' linearization point at the
    Sampson correction; with ``H``, ``D`` at the measured pixels the same draws give a mean
    more than 3 standard errors from zero (the test has power)."""
    t_new = _mean_correction_t(bias_setup, FilterConfig(method=method, **PLAIN))
    t_old = _mean_correction_t(bias_setup, FilterConfig(method=method, image_points="measured", **PLAIN))
    print(f"{method}: max |t| Sampson {np.abs(t_new).max():.2f}, measured {np.abs(t_old).max():.2f}")
    assert np.all(np.abs(t_new) < 3.0), t_new.round(2)
    assert np.abs(t_old).max() > 3.0, t_old.round(2)


def _noisy_triplet(loop: bool):
    """A sequential or loop triplet of ``paper-loop`` at noisy poses (5 cm, 1°) and pixels (1 px)."""
    cfg = get_preset("paper-loop").replace(duration=115.0, max_features=24)
    w = build_world(cfg)
    arrays = world_arrays(w)
    sch = w.schedule
    ok = np.asarray(sch.loop_valid if loop else sch.seq_valid) & ((np.asarray(sch.kf_pass) > 0) if loop else True)
    k = int(np.flatnonzero(ok)[0 if loop else 40])
    run = SIM(arrays, jax.random.key(3), cfg=cfg)
    fs = filter_inputs(w, arrays, run, "both").schedule
    idx = np.asarray(fs.loop_idx if loop else fs.seq_idx)[k]
    uv = np.asarray(fs.loop_uv if loop else fs.seq_uv)[k]
    mask = np.asarray(fs.loop_mask if loop else fs.seq_mask)[k]
    kf = np.asarray(sch.kf_imu)[[idx[0], idx[1], k]]
    rng = np.random.default_rng(11)
    from jaxnav.rotations import so3_exp

    p = np.asarray(arrays.p)[kf] + rng.normal(0, 0.05, (3, 3))
    C = np.stack([np.asarray(so3_exp(jnp.asarray(rng.normal(0, 0.017, 3)))) @ np.asarray(arrays.C)[j] for j in kf])
    return w, jnp.asarray(p), jnp.asarray(C), jnp.asarray(uv), jnp.asarray(mask)


@pytest.mark.parametrize("loop", [False, True], ids=["sequential", "loop"])
@pytest.mark.parametrize("method", ["trifocal", "threeview", "epipolar"])
def test_invariant_jacobian_annihilates_translation_and_yaw(method, loop):
    """MATH.md §9.6: in right-invariant coordinates ``H′ N_u = 0`` to rounding at a noisy
    linearization point for the four constant unobservable directions (global translation,
    global yaw), in the joint state of a sequential (27) and a loop update with live clones
    (39).  In the standard coordinates the same constant yaw direction is not annihilated."""
    w, p, C, uv, mask = _noisy_triplet(loop)
    cam = filter_camera(w)
    cfg = FilterConfig(method=method, updates="both")
    y = jnp.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)
    sig = jnp.full(6, 1.0 / float(cam.fx))
    feats = linearize_features(cfg, cam, sig, p, C, jnp.where(mask[:, None, None], y, 0.0), mask)
    o = 27 if loop else 15
    n = o + 12
    Nu = np.zeros((n, 4))
    pose_offsets = [0, *([15, 21] if loop else []), o, o + 6]
    for off in pose_offsets:
        Nu[off : off + 3, :3] = np.eye(3)  # translation: δp′ = t for every pose
        phi = 6 if off == 0 else off + 3
        Nu[phi + 2, 3] = 1.0  # yaw: φ = e₃ for every pose
    Nu = np.asarray(select(jnp.asarray(Nu), joint_spans(o), axis=0))  # the columns H holds
    Hi = np.asarray(joint_jacobian(feats, o, invariant=True))[np.asarray(mask)]
    Hs = np.asarray(joint_jacobian(feats, o, invariant=False))[np.asarray(mask)]
    scale = np.abs(Hi).max()
    assert np.abs(Hi @ Nu).max() <= 1e-9 * scale, np.abs(Hi @ Nu).max() / scale
    assert np.abs(Hs @ Nu[:, 3]).max() > 1e-4 * scale  # the estimate-dependent yaw direction of §2.2


def test_invariant_update_equals_standard_to_first_order(bias_setup):
    """The two coordinate systems differ at second order: with the prior error and the
    covariance scaled by ε, the posteriors of the two updates differ by O(ε²), so a 10× smaller
    ε shrinks the difference at least 30× (quadratic: 100×) while the correction shrinks 10×."""
    cfg, cam, P, nav, past_p, past_C, clean, mask = bias_setup
    sig = jnp.asarray(cfg.pixel_sigma)
    from jaxnav.error_state import inject

    e0 = np.array([0.05, -0.03, 0.02, 0.01, 0.02, -0.01, 0.002, -0.001, 0.004, 0, 0, 0, 0, 0, 0])
    out = {}
    for eps in (1.0, 0.1):
        start = inject(nav, jnp.asarray(eps * e0))
        res = {}
        for coords in ("invariant", "standard"):
            fc = FilterConfig(coordinates=coords, **PLAIN)
            r = triplet_update(fc, cam, sig * eps, start, P * eps**2, past_p, past_C, clean, mask)
            res[coords] = np.asarray(nav_error(r.nav, start))  # the applied correction
            res[coords + "_P"] = np.asarray(r.P[:15, :15])
        diff = np.linalg.norm(res["invariant"] - res["standard"])
        dP = np.abs(res["invariant_P"] - res["standard_P"]).max() / np.abs(res["standard_P"]).max()
        out[eps] = (diff, np.linalg.norm(res["standard"]), dP)
    (d1, c1, p1), (d2, c2, p2) = out[1.0], out[0.1]
    assert 0.05 * c1 < c2 < 0.2 * c1  # the correction itself scales with ε
    assert d2 < d1 / 30.0, (d1, d2)
    assert p2 < p1 / 5.0, (p1, p2)  # relative covariance difference O(ε)
