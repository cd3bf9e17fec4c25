"""The whole-sequence filter (MATH.md §9-10, §13 items 13-16)."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.episodes.simulated import filter_inputs, filter_noise, keyframe_truth
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter
from jaxnav.ins import run_ins
from jaxnav.sim import simulate_run
from jaxnav.sim.schedule import make_schedule
from jaxnav.stats import chi2_quantile
from jaxnav.types import FilterConfig

SIM = jax.jit(simulate_run, static_argnames="cfg")


def _setup(short_world, clean: bool, seed: int = 2):
    w, arrays = short_world
    run = SIM(arrays, jax.random.key(seed), cfg=w.cfg)
    if clean:
        run = run._replace(kf_uv=arrays.kf_uv)
    return w, arrays, run, filter_inputs(w, arrays, run, "sequential"), keyframe_truth(w, arrays, run)


def test_ins_method_reproduces_run_ins_at_keyframes(short_world):
    w, arrays, run, inputs, _ = _setup(short_world, clean=True)
    out = run_filter(inputs, FilterConfig(method="ins"), filter_noise(w.cfg))
    ref = run_ins(run.nav0, inputs.P0, arrays.t, run.gyro, run.accel, w.cfg.imu_noise, gravity=(0, 0, -w.cfg.gravity))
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
    w, arrays, run, inputs, truth = _setup(short_world, clean=True)
    noise = filter_noise(w.cfg)
    out = run_filter(inputs, FilterConfig(method=method, mode="clone", updates="sequential"), noise)
    ins = run_filter(inputs, FilterConfig(method="ins"), noise)
    e = np.asarray(nav_error(truth, out.nav))
    e_ins = np.asarray(nav_error(truth, ins.nav))
    P = np.asarray(out.P)
    nees = e[-1] @ np.linalg.solve(P[-1], e[-1])
    assert nees < chi2_quantile(0.999, 15)
    assert np.linalg.norm(e[-1, :3]) < np.linalg.norm(e_ins[-1, :3]) / 5
    assert bool(np.all(np.asarray(out.finite)))
    assert np.all(np.asarray(out.used)[2:, 0] >= w.cfg.min_triplets)


def test_second_call_with_new_data_does_not_recompile(short_world):
    """Same shapes, different run and noise values: the compiled program is reused."""
    from jaxnav.filter import _run_filter

    w, arrays, run, inputs, _ = _setup(short_world, clean=False, seed=3)
    cfg = FilterConfig()
    noise = filter_noise(w.cfg)
    run_filter(inputs, cfg, noise)
    before = _run_filter.cache_size()
    _, _, _, inputs2, _ = _setup(short_world, clean=False, seed=4)
    noise2 = noise._replace(pixel_sigma=jnp.asarray(1.5))
    out = run_filter(inputs2, cfg, noise2)
    assert _run_filter.cache_size() == before
    assert bool(np.all(np.asarray(out.finite)))


def test_schedule_keeps_every_matched_feature_in_fewer_slots(short_world):
    """``make_schedule`` sizes the triplets by their fullest one (``slot_width``): every
    matched feature of every triplet is kept, in its order and with its pixels, valid slots
    first, in a multiple of ``ceil(M / SLOT_STEPS)`` slots that is at most ``M``."""
    from jaxnav.sim.schedule import SLOT_STEPS, slot_width

    w, _, run, _, _ = _setup(short_world, clean=False)
    s, uv = w.schedule, np.asarray(run.kf_uv)
    K, M = s.seq_mask.shape
    sch = make_schedule(s, run.kf_uv, "both")
    W = sch.seq_mask.shape[1]
    counts = np.concatenate([s.seq_mask.sum(1), s.loop_mask.sum(1)])
    assert W == slot_width(M, counts) and W % -(-M // SLOT_STEPS) == 0 and counts.max() <= W <= M
    for idx, slots, mask, got_uv, got_mask in (
        (s.seq_idx, s.seq_slots, s.seq_mask, sch.seq_uv, sch.seq_mask),
        (s.loop_idx, s.loop_slots, s.loop_mask, sch.loop_uv, sch.loop_mask),
    ):
        for k in range(K):
            frames = [idx[k, 0], idx[k, 1], k]
            want = np.stack([uv[frames[v], slots[k][mask[k]][:, v]] for v in range(3)], axis=1)  # (n, 3, 2)
            n = len(want)
            assert np.asarray(got_mask[k]).tolist() == [True] * n + [False] * (W - n)
            np.testing.assert_array_equal(np.asarray(got_uv[k])[:n], want)
    # the width rounds up to a step, never past M, and is at least one step
    assert slot_width(128, np.array([105, 58])) == 112
    assert slot_width(128, np.array([0])) == 16 and slot_width(100, np.array([99])) == 100


def test_schedule_plan_belongs_to_its_schedule_object(short_world):
    """``make_schedule`` works out the schedule-only part once per schedule object: a second
    call gives the same triplets, and another schedule (here with each triplet cut to its
    first four features) gets its own width and masks, not the cached ones."""
    w, _, run, _, _ = _setup(short_world, clean=False)
    s = w.schedule
    first = make_schedule(s, run.kf_uv, "sequential")
    again = make_schedule(s, run.kf_uv, "sequential")
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), first, again)
    cut = np.asarray(s.seq_mask) & (np.cumsum(np.asarray(s.seq_mask), axis=1) <= 4)
    fewer = make_schedule(s._replace(seq_mask=cut, loop_mask=np.zeros_like(cut)), run.kf_uv, "sequential")
    assert fewer.seq_mask.shape[1] < first.seq_mask.shape[1]
    np.testing.assert_array_equal(np.asarray(fewer.seq_mask).sum(1), cut.sum(1))
    np.testing.assert_array_equal(np.asarray(fewer.seq_uv)[:, :4], np.asarray(first.seq_uv)[:, :4])


def test_host_glue_equals_the_traced_schedule_and_compiles_nothing(short_world, caplog):
    """The schedule of concrete pixels (NumPy gathers and one ``device_put``) equals the one
    traced under ``jit``, leaf for leaf and dtype for dtype; building a run's filter inputs
    and keyframe truth compiles no program (an eager ``jnp`` op would load one each)."""
    w, arrays, run, _, _ = _setup(short_world, clean=False)
    host = make_schedule(w.schedule, run.kf_uv, "both")
    traced = jax.jit(lambda uv: make_schedule(w.schedule, uv, "both"))(run.kf_uv)
    for name, a, b in zip(host._fields, host, traced, strict=True):
        assert isinstance(a, jax.Array) and a.dtype == b.dtype, name
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    jax.clear_caches()  # an eager op compiled earlier in this process would not log again
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        inputs = filter_inputs(w, arrays, run, "both", reference=True)
        keyframe_truth(w, arrays, run)
    compiles = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling")]
    assert compiles == []
    assert isinstance(inputs.dts, jax.Array) and inputs.dts.dtype == arrays.t.dtype
    np.testing.assert_array_equal(np.asarray(inputs.dts), np.diff(np.asarray(arrays.t)))
