"""Statistical checks of the whole filter (MATH.md §13 items 14-16; issues 4 and 13).

The consistency tests run 100 s (a 25 s horizon hid an attitude drift to 3x INS only at
215 s, MATH.md §9.6), in two worlds: ``paper-loop`` itself (10 mg accelerometer, one noisy
pixel per image shared by consecutive triplets) and a world whose truth follows the filter's
own models (3 mg, 1.5 cm/s initial velocity error, every update with its own image noise,
:func:`jaxnav.sim.schedule.with_independent_noise`).  The short gating tests use the latter at 25 s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.episodes.simulated import filter_inputs, filter_noise, keyframe_truth
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter
from jaxnav.monte_carlo import run_filter_seeds
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.stats import chi2_quantile, nees_band
from jaxnav.types import FilterConfig

SIM = jax.jit(simulate_run, static_argnames="cfg")
CONSISTENT = get_preset("paper-loop").replace(duration=25.0, accel_bias_mg=3.0, init_vel_sigma=0.015)
LONG = {
    "paper-loop": (get_preset("paper-loop").replace(duration=100.0), False),
    "own-models": (CONSISTENT.replace(duration=100.0), True),
}
RUNS = 24


@pytest.fixture(scope="module")
def consistent_world():
    w = build_world(CONSISTENT)
    return w, world_arrays(w)


@pytest.fixture(scope="module")
def long_runs():
    """24 runs of 100 s of INS only and trifocal (defaults) in both worlds of :data:`LONG`
    (the two worlds have the same shapes: one compile per method), and in ``paper-loop`` the
    truth-Jacobian reference ``trifocal-ideal`` (``H``, ``D`` at the true states and pixels)."""
    methods = {"paper-loop": ("ins", "trifocal", "trifocal-ideal"), "own-models": ("ins", "trifocal")}
    return {name: run_filter_seeds(cfg, range(RUNS), methods[name], ("sequential",), independent_noise=ind)
            for name, (cfg, ind) in LONG.items()}  # fmt: skip


@pytest.mark.parametrize("world", list(LONG))
def test_long_horizon_nees_yaw_and_attitude(long_runs, world):
    """Over 100 s, the run- and time-averaged 15-state NEES and yaw NEES (φ_z, 1 dof) lie in the
    99 % bands of ``χ²_{d·R}/R`` (R = 24 runs; averaging over time only narrows the true
    spread, so the single-time band is conservative), and the RMS attitude error at the end
    is no worse than INS only's on the same seeds (before the invariant update it was 3.2°
    against 0.86° at 215 s)."""
    st = long_runs[world][("sequential", "trifocal")]
    ins = long_runs[world][("sequential", "ins")]
    assert st.runs == RUNS and st.finite
    nees = float(np.mean(st.nees[1:]) / RUNS)
    yaw = float(np.mean(st.nees_yaw[1:]) / RUNS)
    lo, hi = nees_band(15, RUNS, confidence=0.99)
    lo1, hi1 = nees_band(1, RUNS, confidence=0.99)
    att = float(np.sqrt(np.mean(np.square(st.final_att))))
    att_ins = float(np.sqrt(np.mean(np.square(ins.final_att))))
    print(f"{world}: NEES {nees:.2f} in [{lo:.2f}, {hi:.2f}], yaw {yaw:.2f} in [{lo1:.2f}, {hi1:.2f}], "
          f"attitude {att:.3f} vs INS {att_ins:.3f} deg")  # fmt: skip
    assert lo <= nees <= hi, (nees, lo, hi)
    assert lo1 <= yaw <= hi1, (yaw, lo1, hi1)
    assert att <= att_ins, (att, att_ins)


def test_close_to_the_truth_jacobian_reference(long_runs):
    """Issue 13 item 3: on ``paper-loop`` the filter linearized at its estimates is within 20 %
    of the truth-Jacobian reference in position RMSE and within 10 % in time-averaged NEES
    (before the fixes of MATH.md §9.6-9.8: RMSE 1.67 m against 0.83 m, NEES 29 against 13)."""
    runs = long_runs["paper-loop"]
    est, ideal = (runs[("sequential", m)].summary() for m in ("trifocal", "trifocal-ideal"))
    print(
        f"RMSE {est['position_rmse_m']:.3f} vs ideal {ideal['position_rmse_m']:.3f} m; "
        f"NEES {est['nees_mean']:.2f} vs {ideal['nees_mean']:.2f}"
    )
    rmse, rmse_ideal = est["position_rmse_m"], ideal["position_rmse_m"]
    nees, nees_ideal = est["nees_mean"], ideal["nees_mean"]
    assert rmse <= 1.2 * rmse_ideal, (rmse, rmse_ideal)
    assert abs(nees - nees_ideal) <= 0.1 * nees_ideal, (nees, nees_ideal)


def test_update_nis_per_dof_near_one(long_runs):
    """The NIS of all sequential updates of 24 runs of 100 s (own-models world) against χ²_dof:
    total NIS / dof within 5 % of 1 (the 99 % χ² band alone is ±0.3 % here; the rest allows
    the second-order linearization error at the prior)."""
    st = long_runs["own-models"][("sequential", "trifocal")]
    ratio = st.nis / st.dof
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
    features.

    The tolerance is 4σ of the rejected count, with σ from the data (no fudge term): the
    features of one update share that update's state error, and consecutive updates share
    much of it, so rejections are positively correlated and the count is over-dispersed
    against a binomial.  Blocks of ``B = 10`` consecutive updates of one run are taken as
    the independent units (batch means), and ``Σ_b (r_b − α n_b)²`` over blocks ``b``
    (``r_b`` rejected of ``n_b`` valid features) estimates the variance of
    ``Σ r − α Σ n`` under the hypothesis rate ``α`` (the cluster-robust variance); the
    binomial σ is the floor."""
    w, arrays = consistent_world
    cfg = FilterConfig(gate_probability=0.99)
    alpha = 0.01
    n_k, r_k = [], []
    for s in range(6):
        run = SIM(arrays, jax.random.key(200 + s), cfg=w.cfg)
        inputs = filter_inputs(w, arrays, run, "sequential", fresh_noise_key=jax.random.key(300 + s))
        out = run_filter(inputs, cfg, filter_noise(w.cfg))
        ran = np.asarray(inputs.schedule.do_seq)
        n = np.asarray(inputs.schedule.seq_mask)[ran].sum(axis=1)
        r = n - np.asarray(out.used)[ran, 0]
        blocks = np.arange(len(n)) // 10  # batch means over 10 consecutive updates
        n_k.append(np.bincount(blocks, weights=n))
        r_k.append(np.bincount(blocks, weights=r))
    n, r = np.concatenate(n_k), np.concatenate(r_k)
    expect = alpha * n.sum()
    sd_cluster = float(np.sqrt(np.sum((r - alpha * n) ** 2)))
    sd_binomial = float(np.sqrt(alpha * (1 - alpha) * n.sum()))
    print(f"\ngate rejections {r.sum():.0f} of {n.sum():.0f} ({r.sum() / n.sum():.4f}), expected {expect:.1f}, "
          f"sd cluster {sd_cluster:.1f}, binomial {sd_binomial:.1f}")  # fmt: skip
    assert abs(r.sum() - expect) < 4 * max(sd_cluster, sd_binomial), (r.sum(), expect, sd_cluster, sd_binomial)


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


LOOP_RUNS = 24
LOOP_LOST_FIRST_ORDER = (118, 140, 193)  # seeds of paper-loop that the first-order loop update lost


def test_loop_mode_is_consistent_at_the_whole_horizon():
    """The whole 215 s ``paper-loop`` in loop mode (sequential updates in the first pass, loop
    triplets with first-pass Schmidt anchors in the second, MATH.md §9.9), R = 24 runs:

    * the run- and time-averaged 15-state NEES within ±10 % of 15 (before the anchors: 35 on 8
      runs, 27 on 200);
    * the yaw NEES (φ_z, 1 dof) in the 99 % band of ``χ²_R/R`` (before: 10);
    * the run-averaged NEES at each keyframe from the first loop update on inside its
      per-time 99 % band ``χ²_{15R}/R`` at 95 % of those keyframes or more, the yaw NEES too
      (before: a staircase up to 80-100 at 215 s);
    * every loop update's joint prior positive semi-definite (no negative pivots; the
      independent pair's prior had them at 20 of 22 loop updates);
    * at most 2 joint-test failures over the 24 runs' 5,650 updates: at the test's probability
      0.9999 the model expects 0.57 (P(≤ 2) = 0.98).  Its statistic is the prior's NIS; with
      first-order loop updates the loop updates' curvature failed it 3 times on these runs (20
      times in 200 runs; 2 now, with the second-order term in loop updates);
    * the three seeds of 200 that the first-order loop update lost (118, 140, 193: final
      position errors 19.8, 22.3, 21.0 m with ``state_second_order=False``, their second
      passes pulled away at a prior metres wide) each end below 1 m with the default
      (loop updates with the Gaussian second-order term, docs/consistency.md, "Loop updates at
      a wide prior").  The same compiled program: three more runs.
    """
    cfg = get_preset("paper-loop")
    st = run_filter_seeds(cfg, range(LOOP_RUNS), ("trifocal",), ("loop",))[("loop", "trifocal")]
    assert st.runs == LOOP_RUNS and st.finite
    w = build_world(cfg)
    sch = w.schedule
    first = int(np.flatnonzero(np.asarray(sch.loop_valid) & (np.asarray(sch.kf_pass) > 0))[0])
    nees, yaw = st.nees / LOOP_RUNS, st.nees_yaw / LOOP_RUNS
    lo, hi = nees_band(15, LOOP_RUNS, confidence=0.99)
    lo1, hi1 = nees_band(1, LOOP_RUNS, confidence=0.99)
    inside = float(np.mean((nees[first:] >= lo) & (nees[first:] <= hi)))
    inside_yaw = float(np.mean((yaw[first:] >= lo1) & (yaw[first:] <= hi1)))
    print(f"loop-mode NEES {nees.mean():.2f}, yaw {yaw.mean():.2f}, inside the band after the first loop update "
          f"{inside:.3f} (yaw {inside_yaw:.3f}), negative pivots {st.negative_pivots}")  # fmt: skip
    assert abs(nees.mean() - 15.0) <= 1.5, nees.mean()
    assert lo1 <= yaw.mean() <= hi1, (yaw.mean(), lo1, hi1)
    assert inside >= 0.95 and inside_yaw >= 0.95, (inside, inside_yaw)
    assert st.negative_pivots == 0
    assert st.responses.get("inflated", 0) + st.responses.get("skipped", 0) <= 2, st.responses
    hard = run_filter_seeds(cfg, LOOP_LOST_FIRST_ORDER, ("trifocal",), ("loop",))[("loop", "trifocal")]
    assert hard.runs == 3 and max(hard.final_pos) < 1.0, hard.final_pos


def test_loop_update_resets_error_and_epipolar_leaves_along_track():
    """MATH §13 item 16 (paper-loop, 115 s: the second pass starts at 107.5 s).  In ``loop``
    mode the first loop update brings the trifocal position error in every axis to within
    3x the larger error of the two first-pass keyframes it uses (plus 5 cm) and at least 2x
    below its error before the update (the sequential updates now hold the error before the
    loop at 2-2.5x the first-pass level, so a reset to that level halves it; with the old
    linearization the error before was 5x the level); the epipolar baseline keeps at least
    half of its along-track error (scale is unobservable to it); INS only has drifted beyond both."""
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
        assert np.linalg.norm(after) * 2 <= np.linalg.norm(before), (after, before)
        v = np.asarray(truth.v[k])
        along = v / np.linalg.norm(v)
        e_before, e_after = err["epipolar"][0][k, :3] @ along, err["epipolar"][1][k, :3] @ along
        assert abs(e_after) >= 0.5 * abs(e_before), (e_before, e_after)
        assert np.linalg.norm(err["ins"][1][k, :3]) > 3 * np.linalg.norm(after)


def test_joint_nis_test_detects_unmodelled_image_noise_and_stays_bounded():
    """Issue 13 item 4: from 8 to 20 s of a 30 s run the pixels carry 3x the image noise the
    filter assumes (a blurred or badly tracked stretch).  The per-update joint NIS test flags
    at least 90 % of the updates in that window and at most 2 % outside it (its false-alarm
    rate is 1 − 0.9999); the response is reported per update (``FilterOutput.response``) and
    the filter stays bounded, with either response, at less than a tenth of INS only's error."""
    cfg = get_preset("paper-loop").replace(duration=30.0, max_features=48)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = SIM(arrays, jax.random.key(0), cfg=cfg)
    inputs = filter_inputs(w, arrays, run, "sequential", fresh_noise_key=jax.random.key(5))
    truth = keyframe_truth(w, arrays, run)
    kt = np.asarray(w.schedule.kf_t)
    window = (kt >= 8.0) & (kt <= 20.0)
    sch = inputs.schedule
    extra = np.sqrt(8.0) * cfg.pixel_sigma * jax.random.normal(jax.random.key(9), sch.seq_uv.shape)
    hit = (jnp.asarray(window)[:, None] & sch.seq_mask)[..., None, None]
    bad = inputs._replace(schedule=sch._replace(seq_uv=jnp.where(hit, sch.seq_uv + extra, sch.seq_uv)))
    noise = filter_noise(cfg)
    ins = run_filter(inputs, FilterConfig(method="ins"), noise)
    ins_err = np.linalg.norm(np.asarray(nav_error(truth, ins.nav))[:, :3], axis=1).max()
    ran = np.asarray(inputs.schedule.do_seq)
    clean = run_filter(inputs, FilterConfig(), noise)
    assert np.mean(np.asarray(clean.response)[ran, 0] > 0) <= 0.02
    for response, code in (("inflate", 1), ("skip", 2)):
        out = run_filter(bad, FilterConfig(on_inconsistent=response), noise)
        flagged = np.asarray(out.response)[:, 0] == code
        inside, outside = flagged[window & ran].mean(), flagged[~window & ran].mean()
        err = np.linalg.norm(np.asarray(nav_error(truth, out.nav))[:, :3], axis=1)
        print(f"{response}: flagged {inside:.2f} inside, {outside:.3f} outside; max error {err.max():.2f} m "
              f"(INS only {ins_err:.1f} m)")  # fmt: skip
        assert bool(np.all(np.asarray(out.finite)))
        assert inside >= 0.9 and outside <= 0.02, (inside, outside)
        assert err.max() < 0.1 * ins_err, (err.max(), ins_err)
        if response == "inflate":
            assert np.all(np.asarray(out.inflation)[flagged, 0] > 1.0)
