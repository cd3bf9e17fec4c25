"""Statistical checks of the whole filter (MATH.md §13 items 14-16; issue 4).

The consistency world is ``paper-loop`` over 25 s with an accelerometer of 3 mg turn-on bias
and 1.5 cm/s initial velocity error, and every update gets its own image noise
(:func:`jaxnav.filter.with_independent_noise`): its truth follows the filter's own models.
At the preset's 10 mg and 5 cm/s the velocity error reaches a large fraction of the 1 m/s
speed and the filter is over-confident (measured and reported in the README, not asserted).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.experiments import filter_inputs, filter_noise, keyframe_truth, run_filter_seeds
from jaxnav.filter import FilterConfig, run_filter
from jaxnav.ins import nav_error
from jaxnav.metrics import chi2_quantile, nees_band
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays

SIM = jax.jit(simulate_run, static_argnames="cfg")
CONSISTENT = get_preset("paper-loop").replace(duration=25.0, accel_bias_mg=3.0, init_vel_sigma=0.015)
RUNS = 50


@pytest.fixture(scope="module")
def consistent_world():
    w = build_world(CONSISTENT)
    return w, world_arrays(w)


@pytest.fixture(scope="module")
def nees_runs():
    """50 runs of trifocal clone-mode rows=3 (one compile, reused)."""
    stats = run_filter_seeds(CONSISTENT, range(RUNS), ("trifocal",), ("sequential",), independent_noise=True)
    return stats[("sequential", "trifocal")]


def test_filter_nees_inside_chi2_band(nees_runs):
    """MATH §13 item 15: run-averaged 15-state NEES inside the 99 % band of χ²_{15·50}/50 at
    three times (Bonferroni over the three), and the position NEES inside its dof-3 band."""
    st = nees_runs
    assert st.runs == RUNS and st.finite
    K = len(st.nees)
    lo, hi = nees_band(15, RUNS, confidence=0.99)
    lo3, hi3 = nees_band(3, RUNS, confidence=0.99)
    for k in (K // 4, K // 2, K - 1):
        assert lo <= st.nees[k] / RUNS <= hi, (k, st.nees[k] / RUNS, (lo, hi))
        assert lo3 <= st.nees_pos[k] / RUNS <= hi3, (k, st.nees_pos[k] / RUNS, (lo3, hi3))


def test_update_nis_per_dof_near_one(nees_runs):
    """The NIS of all sequential updates of 50 runs against χ²_dof: total NIS / dof within
    5 % of 1 (the 99 % χ² band alone is ±0.5 % here; the rest allows the second-order
    linearization error at the prior, measured at +0.2 % to +4 %)."""
    ratio = nees_runs.nis / nees_runs.dof
    assert 0.95 < ratio < 1.05, ratio


def _first_update_trials(rows: int, trials: int):
    cfg = CONSISTENT.replace(duration=1.0)
    w = build_world(cfg)
    arrays = world_arrays(w)
    nis, dof = [], []
    for s in range(trials):
        run = SIM(arrays, jax.random.key(100 + s), cfg=cfg)
        inputs = filter_inputs(w, arrays, run, "sequential", fresh_noise_key=jax.random.key(900 + s))
        out = run_filter(inputs, FilterConfig(rows=rows, gate_probability=None), filter_noise(cfg))
        nis.append(float(out.nis[2, 0]))
        dof.append(float(out.dof[2, 0]))
    return np.array(nis), np.array(dof)


def test_single_update_nis_rows3_in_band_and_rows4_recorded():
    """MATH §13 item 14: the first update's NIS over 40 trials inside the 99 % band of
    χ²_{Σdof}; for rows=4 the inflation is printed (recorded, not asserted)."""
    nis, dof = _first_update_trials(3, 40)
    k = dof.sum()
    assert chi2_quantile(0.005, k) <= nis.sum() <= chi2_quantile(0.995, k), (nis.sum(), k)
    nis4, dof4 = _first_update_trials(4, 10)
    print(f"rows=4 single-update NIS/dof = {nis4.sum() / dof4.sum():.3f} (rows=3: {nis.sum() / k:.3f})")


def test_gating_rejection_rate_matches_alpha(consistent_world):
    """With the filter consistent, a 99 % per-feature gate rejects about 1 % of the valid
    features: binomial 4σ tolerance around α·n."""
    w, arrays = consistent_world
    cfg = FilterConfig(gate_probability=0.99)
    valid = used = 0
    for s in range(6):
        run = SIM(arrays, jax.random.key(200 + s), cfg=w.cfg)
        inputs = filter_inputs(w, arrays, run, "sequential", fresh_noise_key=jax.random.key(300 + s))
        out = run_filter(inputs, cfg, filter_noise(w.cfg))
        ran = np.asarray(inputs.schedule.do_seq)
        valid += int(np.asarray(inputs.schedule.seq_mask)[ran].sum())
        used += int(np.asarray(out.used)[ran, 0].sum())
    rejected = valid - used
    expect, sd = 0.01 * valid, np.sqrt(0.01 * 0.99 * valid)
    assert abs(rejected - expect) < 4 * sd + 0.004 * valid, (rejected, expect, sd)


def test_gating_removes_20_percent_wrong_matches(consistent_world):
    """20 % of the features of every triplet get a wrong third view (a random pixel): the
    gate removes at least 95 % of them, keeps at least 97 % of the rest, and the filter's
    NEES at the end stays under the 99.9 % χ²₁₅ quantile on average over the runs."""
    w, arrays = consistent_world
    cfg = FilterConfig()
    rng = np.random.default_rng(5)
    nees, rejected_bad, kept_good = [], [], []
    for s in range(4):
        run = SIM(arrays, jax.random.key(400 + s), cfg=w.cfg)
        inputs = filter_inputs(w, arrays, run, "sequential", fresh_noise_key=jax.random.key(500 + s))
        sch = inputs.schedule
        mask = np.asarray(sch.seq_mask)
        bad = mask & (rng.random(mask.shape) < 0.2)
        uv = np.array(sch.seq_uv)
        uv[..., 2, 0] = np.where(bad, rng.uniform(0, w.cfg.image_width, bad.shape), uv[..., 2, 0])
        uv[..., 2, 1] = np.where(bad, rng.uniform(0, w.cfg.image_height, bad.shape), uv[..., 2, 1])
        inputs = inputs._replace(schedule=sch._replace(seq_uv=jnp.asarray(uv)))
        out = run_filter(inputs, cfg, filter_noise(w.cfg))
        ran = np.asarray(sch.do_seq)
        fu = np.asarray(out.feature_used)[ran, 0]
        good = (mask & ~bad)[ran]
        rejected_bad.append(1.0 - fu[bad[ran]].mean())
        kept_good.append(fu[good].mean())
        e = np.asarray(nav_error(keyframe_truth(w, arrays, run), out.nav))[-1]
        nees.append(e @ np.linalg.solve(np.asarray(out.P)[-1], e))
        assert bool(np.all(np.asarray(out.finite)))
    assert min(rejected_bad) >= 0.95, rejected_bad
    assert min(kept_good) >= 0.97, kept_good
    assert np.mean(nees) < chi2_quantile(0.999, 15), nees


def test_loop_update_resets_error_and_epipolar_leaves_along_track():
    """MATH §13 item 16 (paper-loop, 115 s: the second pass starts at 107.5 s).  In ``loop``
    mode the first loop update brings the trifocal position error in every axis to within
    3x the larger error of the two first-pass keyframes it uses (plus 5 cm) and at least 3x
    below its error before the update; the epipolar baseline keeps at least half of its
    along-track error (scale is unobservable to it); INS only has drifted beyond both."""
    cfg = get_preset("paper-loop").replace(duration=115.0)
    w = build_world(cfg)
    arrays = world_arrays(w)
    sch = w.schedule
    ks = np.flatnonzero(np.asarray(sch.loop_valid) & (np.asarray(sch.kf_pass) > 0))
    assert len(ks) >= 1
    k = int(ks[0])
    i1, i2 = (int(i) for i in np.asarray(sch.loop_idx)[k])
    noise = filter_noise(cfg)
    for s in range(2):
        run = SIM(arrays, jax.random.key(600 + s), cfg=cfg)
        inputs = filter_inputs(w, arrays, run, "loop")
        truth = keyframe_truth(w, arrays, run)
        err = {}
        for m in ("ins", "epipolar", "trifocal"):
            out = run_filter(inputs, FilterConfig(method=m, updates="loop"), noise)
            err[m] = (np.asarray(nav_error(truth, out.nav_prior)), np.asarray(nav_error(truth, out.nav)))
        before, after = err["trifocal"][0][k, :3], err["trifocal"][1][k, :3]
        level = np.abs(err["trifocal"][1][[i1, i2], :3]).max()
        assert np.all(np.abs(after) <= 3 * level + 0.05), (after, level)
        assert np.linalg.norm(after) * 3 <= np.linalg.norm(before), (after, before)
        v = np.asarray(truth.v[k])
        along = v / np.linalg.norm(v)
        e_before, e_after = err["epipolar"][0][k, :3] @ along, err["epipolar"][1][k, :3] @ along
        assert abs(e_after) >= 0.5 * abs(e_before), (e_before, e_after)
        assert np.linalg.norm(err["ins"][1][k, :3]) > 3 * np.linalg.norm(after)


def test_clone_mode_loop_update_keeps_the_joint_covariance_consistent():
    """A loop update in clone mode carries the live clones (MATH.md §9.3, ``_triplet_update``):
    their ``H`` columns are zero, so the live state's correction and ``P_ll`` must equal the
    update without them (paper mode's loop update, same prior) to rounding, while ``P_lc`` and
    ``P_cc`` are updated so that the joint ``[[P_ll, P_lc], [P_lcᵀ, P_cc]]`` stays positive
    semi-definite (before the fix ``P_lc`` was left at its prior value)."""
    import dataclasses

    from jaxnav.experiments import filter_camera
    from jaxnav.filter import _Carry, _triplet_update

    cfg = get_preset("paper-loop").replace(duration=115.0, max_features=24)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = SIM(arrays, jax.random.key(7), cfg=cfg)
    truth = keyframe_truth(w, arrays, run)
    sch = w.schedule
    k = int(np.flatnonzero(np.asarray(sch.loop_valid) & (np.asarray(sch.kf_pass) > 0))[0])
    i1, i2 = (int(i) for i in np.asarray(sch.loop_idx)[k])
    rng = np.random.default_rng(0)
    R = 8  # ring slots: old pair in 0, 1; clones k-2, k-1 in (k-2) % R, (k-1) % R; live k

    def spd(n: int, scale: float) -> np.ndarray:
        A = rng.normal(size=(n, n))
        return scale * (A @ A.T / n + 0.05 * np.eye(n))

    joint = spd(27, 1e-3)  # live 15 + clones 12, strongly correlated
    buf_p = np.zeros((R, 3))
    buf_C = np.tile(np.eye(3), (R, 1, 1))
    for slot, kf in ((0, i1), (1, i2), ((k - 2) % R, k - 2), ((k - 1) % R, k - 1)):
        buf_p[slot] = np.asarray(truth.p[kf]) + rng.normal(0, 0.02, 3)
        buf_C[slot] = np.asarray(truth.C[kf])
    buf_Pf = np.zeros((R, 15, 6))
    buf_Pf[0], buf_Pf[1] = spd(15, 1e-4)[:, [0, 1, 2, 6, 7, 8]], spd(15, 1e-4)[:, [0, 1, 2, 6, 7, 8]]
    nav = truth.__class__(*(np.asarray(x[k]) for x in truth))._replace(p=np.asarray(truth.p[k]) + [0.3, -0.2, 0.1])
    c = _Carry(nav=nav, P_ll=jnp.asarray(joint[:15, :15]), P_lc=jnp.asarray(joint[:15, 15:]),
               P_cc=jnp.asarray(joint[15:, 15:]), Phi=jnp.eye(15), buf_p=jnp.asarray(buf_p),
               buf_C=jnp.asarray(buf_C), buf_P21=jnp.zeros((R, 6, 6)), buf_Pf=jnp.asarray(buf_Pf))  # fmt: skip
    cam = filter_camera(w)
    fs = filter_inputs(w, arrays, run, "loop").schedule
    uv, mask = np.asarray(fs.loop_uv)[k], np.asarray(fs.loop_mask)[k]
    assert bool(np.asarray(fs.do_loop)[k]) and mask.sum() >= 8
    fc = FilterConfig(updates="both", gate_probability=None, consensus=0)
    idx = jnp.array([0, 1])
    args = (cam, jnp.asarray(cfg.pixel_sigma), c, idx, jnp.asarray(uv), jnp.asarray(mask), True, k)
    new, *_ = _triplet_update(fc, *args)
    ref, *_ = _triplet_update(dataclasses.replace(fc, mode="paper"), *args)
    np.testing.assert_allclose(np.asarray(new.nav.p), np.asarray(ref.nav.p), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(new.P_ll), np.asarray(ref.P_ll), rtol=1e-9, atol=1e-15)
    assert not np.allclose(np.asarray(new.nav.p), np.asarray(nav.p))  # the update did something
    post = np.block([[np.asarray(new.P_ll), np.asarray(new.P_lc)], [np.asarray(new.P_lc).T, np.asarray(new.P_cc)]])
    assert np.linalg.eigvalsh(post).min() >= -1e-12 * np.trace(post)
    assert np.abs(np.asarray(new.P_lc) - joint[:15, 15:]).max() > 1e-6  # the cross terms moved
    # the clones were corrected through their correlation with the live state
    moved = np.abs(np.asarray(new.buf_p) - buf_p).max(axis=1)
    assert moved[(k - 1) % R] > 0 and moved[(k - 2) % R] > 0 and moved[0] == moved[1] == 0
