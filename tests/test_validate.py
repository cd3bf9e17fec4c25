"""One validation for every entry point (issue 16): :func:`jaxnav.filter.validate` on single and
batched inputs, the discretization chosen from the noise, and the lossless noise round trip
(the ``P0`` scale reaches the filter)."""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.batch import run_many
from jaxnav.discretize import TracedCorrelationTimeWarning
from jaxnav.episodes.simulated import filter_inputs, filter_noise
from jaxnav.filter import run_filter, validate
from jaxnav.sim import cached_world, get_preset, simulate_run
from jaxnav.tune import NoiseParams, TuneConfig, filter_with, stack_inputs, tune
from jaxnav.types import FilterConfig

CFG = get_preset("paper-loop").replace(duration=3.0, max_features=16)


@pytest.fixture(scope="module")
def small():
    w, arrays = cached_world(CFG)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=CFG)
    return filter_inputs(w, arrays, run, "sequential"), filter_noise(CFG)


def _with_tau(noise, tau_a, tau_g=math.inf):  # noqa: ANN001, ANN202
    return noise._replace(imu=noise.imu._replace(tau_a=tau_a, tau_g=tau_g))


def test_discretization_is_chosen_from_the_noise(small):
    inputs, noise = small
    assert FilterConfig().discretization == "auto"
    assert validate(inputs, FilterConfig(), noise).discretization == "closed_form"
    assert validate(inputs, FilterConfig(), _with_tau(noise, 300.0)).discretization == "series"
    assert validate(inputs, FilterConfig(discretization="van_loan"), _with_tau(noise, 300.0)).discretization == (
        "van_loan"
    )
    with pytest.raises(ValueError, match="closed_form.*random-walk"):
        validate(inputs, FilterConfig(discretization="closed_form"), _with_tau(noise, 300.0))
    # under jit a traced (unknown) tau takes the series, which is right for any tau, and says so
    seen = []
    with pytest.warns(TracedCorrelationTimeWarning):
        jax.jit(lambda t: seen.append(validate(inputs, FilterConfig(), _with_tau(noise, t))) or t)(1.0)
    assert seen[0].discretization == "series"
    # random walks as NoiseParams hold them (no tau leaf) stay concrete under jax.grad, silently
    p = NoiseParams.from_noise(noise)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TracedCorrelationTimeWarning)
        jax.grad(lambda q: seen.append(validate(inputs, FilterConfig(), q.to_noise())) or q.log_pixel_sigma)(p)
    assert seen[1].discretization == "closed_form"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("pixel_sigma", -1.0, r"FilterNoise.pixel_sigma = -1.0: expected positive and finite"),
        ("pixel_sigma", math.nan, r"FilterNoise.pixel_sigma = nan"),
        ("P0_scale", 0.0, r"FilterNoise.P0_scale = 0.0"),
        ("tau_a", -5.0, r"FilterNoise.imu.tau_a = -5.0: expected positive \(inf for a random walk\)"),
        ("sigma_g", math.inf, r"FilterNoise.imu.sigma_g = inf"),
    ],
)
def test_bad_noise_is_named(small, field, value, match):
    inputs, noise = small
    if field in ("tau_a", "sigma_g"):
        noise = noise._replace(imu=noise.imu._replace(**{field: value}))
    else:
        noise = noise._replace(**{field: value})
    with pytest.raises(ValueError, match=match):
        run_filter(inputs, FilterConfig(), noise)


def test_default_config_and_p0_scale_reach_the_same_program(small):
    """``"auto"`` runs the closed-form program bit for bit; ``P0_scale = s`` equals ``s² P0``
    given directly (the scale is applied, not dropped on the way)."""
    inputs, noise = small
    ref = run_filter(inputs, FilterConfig(discretization="closed_form"), noise)
    out = run_filter(inputs, FilterConfig(), noise)
    np.testing.assert_array_equal(np.asarray(out.nav.p), np.asarray(ref.nav.p))
    scaled = run_filter(inputs, FilterConfig(), noise._replace(P0_scale=2.0))
    direct = run_filter(inputs._replace(P0=inputs.P0 * 4.0), FilterConfig(), noise)
    np.testing.assert_array_equal(np.asarray(scaled.P), np.asarray(direct.P))
    assert not np.array_equal(np.asarray(scaled.P), np.asarray(ref.P))
    # the tuning path (NoiseParams -> FilterNoise) carries the scale to the same numbers
    via = filter_with(NoiseParams.from_noise(noise._replace(P0_scale=2.0)), inputs, FilterConfig())
    np.testing.assert_allclose(np.asarray(via.P), np.asarray(direct.P), rtol=1e-12, atol=0)


def test_batched_entry_points_check_every_sequence(small):
    """``run_many`` and ``tune`` see tracers inside their programs, so they validate the stacked
    batch first: a bad triplet in sequence 1 is named before anything compiles."""
    inputs, noise = small
    sch = inputs.schedule
    k = int(np.flatnonzero(np.asarray(sch.do_seq))[0])
    bad = inputs._replace(schedule=sch._replace(seq_idx=sch.seq_idx.at[k, 0].set(0 if k != 2 else 1)))
    batch = stack_inputs([inputs, bad])
    want = rf"sequence 1: schedule.seq_idx\[{k}\]"
    with pytest.raises(ValueError, match=want):
        run_many(batch, FilterConfig(), noise)
    with pytest.raises(ValueError, match=want):
        tune(NoiseParams.from_noise(noise), batch, FilterConfig(), TuneConfig(steps=1))
    with pytest.raises(ValueError, match=r"inputs.P0 must be \(B, 15, 15\)"):
        run_many(batch._replace(P0=jnp.zeros((2, 14, 14))), FilterConfig(), noise)


def _as_loop(inputs, lag: int):  # noqa: ANN001, ANN202
    """The sequential triplets of ``inputs`` moved to the loop part of the schedule, each one
    ``(k - lag, k - lag + 1, k)`` (the pixels are those of ``(k-2, k-1, k)``: right only for
    ``lag = 2``; enough to compare ring sizes, which must not change a single bit)."""
    s = inputs.schedule
    K = s.do_seq.shape[0]
    k = np.arange(K)
    do = np.asarray(s.do_seq) & (k >= lag)
    idx = np.stack([np.maximum(k - lag, 0), np.maximum(k - lag + 1, 0)], axis=1)
    sched = s._replace(do_seq=jnp.zeros_like(s.do_seq), do_loop=jnp.asarray(do), loop_idx=jnp.asarray(idx),
                       loop_uv=s.seq_uv, loop_mask=s.seq_mask)  # fmt: skip
    return inputs._replace(schedule=sched)


def test_ring_size_is_derived_from_the_schedule():
    """``FilterConfig.ring_slots`` (issue 16): the longest loop lag plus one, rounded up to 8 and
    at most K; with a smaller ring the filter is bit for bit the one that keeps all K records,
    and a given ring too small for the schedule is refused, naming the triplet (12 s: K = 25).
    The ring serves the independent loop prior; with Schmidt anchors (the default) the loop
    pairs come from the anchor records and the ring keeps the 3 of the clones."""
    cfg = CFG.replace(duration=12.0)
    w, arrays = cached_world(cfg)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=cfg)
    inputs, noise = filter_inputs(w, arrays, run, "sequential"), filter_noise(cfg)
    K = int(inputs.schedule.do_seq.shape[0])
    assert K > 16
    assert validate(inputs, FilterConfig(), noise).ring_slots is None  # sequential: 3 slots
    both = FilterConfig(method="epipolar", iterations=1, consensus=0, updates="both", loop_prior="independent")
    anchored = validate(_as_loop(inputs, 9), both.replace(loop_prior="schmidt"), noise)
    assert anchored.ring_slots == 3 and anchored.anchor_slots == 8
    loop = _as_loop(inputs, 2)
    assert validate(loop, both, noise).ring_slots == 8 < K
    assert validate(_as_loop(inputs, 9), both, noise).ring_slots == 16
    assert validate(_as_loop(inputs, K - 1), both, noise).ring_slots == K
    out = run_filter(loop, both, noise)
    assert int(np.sum(np.asarray(out.dof)[:, 1] > 0)) >= 3  # loop updates ran
    full = run_filter(loop, both.replace(ring_slots=K), noise)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(full), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(
        ValueError, match=r"ring_slots = 4 is too small: schedule.loop_idx\[\d+\] .* needs ring_slots >= 10"
    ):
        validate(_as_loop(inputs, 9), both.replace(ring_slots=4), noise)
    batched = stack_inputs([loop, _as_loop(inputs, 9)])
    assert validate(batched, both, noise, batched=True).ring_slots == 16  # the longest lag of the batch
    with pytest.raises(ValueError, match="sequence 1: schedule.loop_idx"):
        validate(batched, both.replace(ring_slots=8), noise, batched=True)
    # a loop triplet must use two earlier keyframes (the filter traces no update at keyframe 0)
    bad = loop.schedule._replace(loop_idx=loop.schedule.loop_idx.at[5].set(jnp.array([3, 5])))
    with pytest.raises(ValueError, match=r"schedule.loop_idx\[5\] = \[3, 5\]: .* two earlier keyframes"):
        validate(loop._replace(schedule=bad), both, noise)
    with pytest.raises(ValueError, match="ring_slots must be None or an int >= 3"):
        FilterConfig(ring_slots=2)


def test_state_second_order_choice_is_checked():
    """``FilterConfig.state_second_order`` takes ``True``, ``False`` or ``"loop"``; anything else
    is refused by name."""
    assert FilterConfig().state_second_order == "loop"
    for ok in (True, False, "loop"):
        assert FilterConfig(state_second_order=ok).state_second_order == ok
    with pytest.raises(ValueError, match="state_second_order"):
        FilterConfig(state_second_order="sequential")


def test_linearization_poses_are_checked(small):
    """``FilterInputs.linearize_at`` (the iterated smoother's linearization poses) must hold one
    finite pose per keyframe; otherwise ``run_filter`` says so by field, before tracing."""
    import jax.numpy as jnp

    from jaxnav.types import LinearizationPoses

    inputs, noise = small
    K = inputs.schedule.do_seq.shape[0]
    good = LinearizationPoses(jnp.zeros((K, 3)), jnp.broadcast_to(jnp.eye(3), (K, 3, 3)))
    validate(inputs._replace(linearize_at=good), FilterConfig(), noise)
    with pytest.raises(ValueError, match=r"linearize_at must hold p \(\d+, 3\)"):
        validate(inputs._replace(linearize_at=LinearizationPoses(good.p[:-1], good.C[:-1])), FilterConfig(), noise)
    with pytest.raises(ValueError, match="non-finite pose"):
        validate(inputs._replace(linearize_at=good._replace(p=good.p.at[3, 0].set(jnp.nan))), FilterConfig(), noise)
