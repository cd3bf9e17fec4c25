"""INS mechanization, error model, discretization and covariance (MATH.md §3-4, §13 items 10-12)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import discretize, error_state, ins
from jaxnav.rotations import so3_exp
from jaxnav.sim import (
    get_preset,
    simulate_run,
    trajectory_kinematics,
    truth_by_discrete_mechanization,
)
from jaxnav.stats import nees_band
from jaxnav.types import ImuNoise, NavState, initial_covariance

NOISE = ImuNoise(sigma_a=2e-3, sigma_g=1.7e-4, sigma_ba=3e-3, sigma_bg=1.9e-5)
G_N = jnp.array([0.0, 0.0, -9.81])


def _nav(seed: int = 0) -> NavState:
    r = np.random.default_rng(seed)
    return NavState(
        jnp.asarray(r.normal(size=3)), jnp.asarray(r.normal(size=3)),
        so3_exp(jnp.asarray(r.normal(size=3))), jnp.asarray(0.05 * r.normal(size=3)),
        jnp.asarray(0.002 * r.normal(size=3)),
    )  # fmt: skip


# ---- item 11: Van Loan ------------------------------------------------------------------


def test_van_loan_with_zero_F_is_Q_dt():
    Q = np.diag(np.arange(1.0, 16.0))
    Phi, Qd = discretize.van_loan(jnp.zeros((15, 15)), Q, 0.01)
    np.testing.assert_allclose(np.asarray(Phi), np.eye(15), atol=1e-15)
    np.testing.assert_allclose(np.asarray(Qd), Q * 0.01, rtol=1e-13)


def test_van_loan_double_integrator_closed_form():
    q, dt = 0.7, 0.3
    Phi, Qd = discretize.van_loan(jnp.array([[0.0, 1.0], [0.0, 0.0]]), jnp.array([[0.0, 0.0], [0.0, q]]), dt)
    np.testing.assert_allclose(np.asarray(Phi), [[1, dt], [0, 1]], atol=1e-15)
    ref = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    np.testing.assert_allclose(np.asarray(Qd), ref, rtol=1e-12)


def _ins_F_Q(seed: int = 1) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    r = np.random.default_rng(seed)
    C = so3_exp(jnp.asarray(r.normal(size=3)))
    f = jnp.asarray(r.normal(size=3) + [0.0, 0.0, 9.8])
    F = discretize.error_state_F(C, f)
    G = discretize.noise_G(C)
    return C, f, F, G @ discretize.noise_Qc(NOISE) @ G.T


def test_van_loan_agrees_with_rk4_lyapunov():
    _, _, F, Q = _ins_F_Q()
    dt = 0.5  # a long step, so that every block of Q_d is non-trivial
    _, Qd = discretize.van_loan(F, Q, dt)
    P = jnp.zeros((15, 15))
    n = 2000
    h = dt / n
    lyap = lambda P: F @ P + P @ F.T + Q  # noqa: E731
    for _ in range(n):  # RK4 on dP/dt = F P + P Fᵀ + Q from P(0) = 0
        k1 = lyap(P)
        k2 = lyap(P + 0.5 * h * k1)
        k3 = lyap(P + 0.5 * h * k2)
        k4 = lyap(P + h * k3)
        P = P + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # RK4 global error O(h⁴ ‖F‖⁴): far below 1e-10 relative here
    np.testing.assert_allclose(np.asarray(Qd), np.asarray(P), rtol=1e-9, atol=1e-12 * float(jnp.abs(P).max()))


@pytest.mark.parametrize("dt", [0.005, 0.01, 0.5])
def test_closed_form_and_series_equal_van_loan(dt):
    C, f, F, Q = _ins_F_Q(2)
    Phi_vl, Qd_vl = discretize.van_loan(F, Q, dt)
    Phi_cf, Qd_cf = discretize.closed_form_transition(C, f, dt, NOISE)
    Phi_s, Qd_s = discretize.discretize_series(F, Q, dt)
    scale = float(jnp.abs(Qd_cf).max())
    # Φ: all three exact for random-walk biases (F⁴ = 0), agreement to rounding
    np.testing.assert_allclose(np.asarray(Phi_cf), np.asarray(Phi_vl), atol=1e-13)
    np.testing.assert_allclose(np.asarray(Phi_s), np.asarray(Phi_vl), atol=1e-13)
    # Q_d: Van Loan's B12 block is formed by scaling-and-squaring of a matrix whose blocks
    # span 10 orders of magnitude; its rounding error is ~1e-9 of the largest entry
    np.testing.assert_allclose(np.asarray(Qd_cf), np.asarray(Qd_vl), atol=1e-8 * scale)
    # the order-7 series is exact for nilpotent F: it matches the closed form to rounding
    np.testing.assert_allclose(np.asarray(Qd_s), np.asarray(Qd_cf), rtol=1e-12, atol=1e-15 * scale)


@pytest.mark.parametrize("dt", [0.005, 0.5])
def test_structured_step_equals_dense_products(dt):
    """The filter's inner step (``ins_step_accumulate``) forms ``Φ P Φᵀ`` and ``Φ Φ_acc`` from
    Φ's coupling block: equal to the dense products of ``ins_step_with_transition`` within
    ``15 · 15 ε`` of ``max|Φ|² max|P|`` (``15 · 15 ε`` of ``max|Φ| max|Φ_acc|`` for ``Φ Φ_acc``):
    the rounding of 15-term sums, MATH.md §13, and the block is exactly Φ's off-identity part."""
    r = np.random.default_rng(3)
    nav = _nav(4)
    w, f = jnp.asarray(0.3 * r.normal(size=3)), jnp.asarray(r.normal(size=3) + [0, 0, 9.8])
    X = r.normal(size=(15, 15))
    P = jnp.asarray(X @ X.T + np.eye(15))
    Phi_acc = jnp.asarray(np.eye(15) + 0.1 * r.normal(size=(15, 15)))
    carry = ins.InsCarry(nav, P)
    dense, Phi = ins.ins_step_with_transition(carry, w, f, dt, NOISE, G_N)
    fast, acc = ins.ins_step_accumulate(carry, Phi_acc, w, f, dt, NOISE, G_N)
    eps = 15 * np.finfo(np.float64).eps
    mag = float(jnp.abs(Phi).max()) ** 2 * float(jnp.abs(P).max())
    np.testing.assert_allclose(np.asarray(fast.P), np.asarray(dense.P), rtol=0, atol=eps * 15 * mag)
    np.testing.assert_allclose(np.asarray(acc), np.asarray(Phi @ Phi_acc), rtol=0,
                               atol=eps * 15 * float(jnp.abs(Phi).max() * jnp.abs(Phi_acc).max()))  # fmt: skip
    asym = np.asarray(fast.P) - np.asarray(fast.P).T  # not symmetrized per step: rounding only
    assert np.abs(asym).max() <= 2 * eps * 15 * mag
    step = ins.ins_step(carry, w, f, dt, NOISE, G_N)  # the INS-only step symmetrizes
    assert np.array_equal(np.asarray(step.P), np.asarray(step.P).T)
    np.testing.assert_array_equal(np.asarray(step.P), 0.5 * (np.asarray(fast.P) + np.asarray(fast.P).T))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), fast.nav, dense.nav)
    C = 0.5 * (nav.C + dense.nav.C)
    N = discretize.closed_form_coupling(C, C @ (f - nav.ba), jnp.asarray(dt))
    off = np.asarray(Phi) - np.eye(15)
    np.testing.assert_array_equal(off[0:9, 3:15], np.asarray(N))
    off[0:9, 3:15] = 0.0
    assert not off.any()  # Φ is the identity outside its coupling block
    np.testing.assert_allclose(np.asarray(discretize.apply_coupling(N, Phi_acc)), np.asarray(Phi @ Phi_acc), rtol=0,
                               atol=eps * float(jnp.abs(Phi).max() * jnp.abs(Phi_acc).max()) * 15)  # fmt: skip


def test_auto_with_traced_correlation_times_warns_and_takes_the_series():
    """Under ``jit`` with the noise as an argument, ``"auto"`` cannot see ``τ = inf``: it takes
    the series (right for any τ) and says so; with concrete τ it stays silent."""
    import warnings

    seen = []

    @jax.jit
    def pick(noise):
        seen.append(discretize.resolve_method(noise))
        return noise.sigma_a

    with pytest.warns(discretize.TracedCorrelationTimeWarning, match="closed_form"):
        pick(NOISE)
    assert seen == ["series"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert discretize.resolve_method(NOISE) == "closed_form"
        assert discretize.resolve_method(NOISE._replace(tau_a=100.0)) == "series"


def test_gauss_markov_bias_needs_series_or_van_loan():
    gm = NOISE._replace(tau_a=100.0)
    assert discretize.resolve_method(gm) == "series"
    with pytest.raises(ValueError, match="random-walk"):
        discretize.resolve_method(gm, "closed_form")
    C, f, _, _ = _ins_F_Q()
    F = discretize.error_state_F(C, f, tau_a=100.0)
    np.testing.assert_allclose(np.asarray(F[9:12, 9:12]), -np.eye(3) / 100.0)


# ---- item 10: error model against the nonlinear mechanization ---------------------------


def _propagate(nav: NavState, steps: int, gyro, accel, dt):
    out = [nav]
    for _ in range(steps):
        out.append(ins.mechanize_step(out[-1], gyro, accel, dt, G_N))
    return out


def test_error_model_matches_nonlinear_mechanization():
    est = _nav(3)
    gyro, accel, dt, steps = jnp.array([0.3, -0.2, 0.5]), jnp.array([0.4, 0.3, 9.9]), 0.005, 2
    ests = _propagate(est, steps, gyro, accel, dt)
    Phi = jnp.eye(15)
    for j in range(steps):
        Phi_j, _ = discretize.step_transition(ests[j], ests[j + 1], accel, dt, NOISE)
        Phi = Phi_j @ Phi

    def nonlinear(dx0):
        true = _propagate(error_state.inject(est, dx0), steps, gyro, accel, dt)[-1]
        return error_state.nav_error(true, ests[-1])

    # linear part: the exact Jacobian of the discrete mechanization equals Φ up to the
    # O(dt²) difference between the discrete map and exp(F dt) (per step ≤ dt² |ω|(|f| + 1))
    J = jax.jit(jax.jacfwd(nonlinear))(jnp.zeros(15))
    bound = steps * dt**2 * float(jnp.linalg.norm(gyro)) * (float(jnp.linalg.norm(accel)) + 1.0)
    assert float(jnp.abs(J - Phi).max()) < bound
    # the remainder is second order: relative mismatch O(|δx0|), shrinking 10x with δx0
    d = jnp.asarray(np.random.default_rng(4).normal(size=15) * np.r_[[1.0] * 3, [0.1] * 3, [0.01] * 9])
    rel = []
    for s in (1e-1, 1e-2):
        r = nonlinear(s * d) - Phi @ (s * d)
        rel.append(float(jnp.linalg.norm(r) / jnp.linalg.norm(s * d)))
    assert rel[0] < 1e-4
    assert 7.0 < rel[0] / rel[1] < 13.0


def test_transition_matrix_composes(short_world):
    w, _ = short_world
    nav = NavState(jnp.asarray(w.p), jnp.asarray(w.v), jnp.asarray(w.C), jnp.zeros((len(w.t), 3)),
                   jnp.zeros((len(w.t), 3)))  # fmt: skip
    sl = lambda a, b: jax.tree.map(lambda x: x[a:b], nav)  # noqa: E731
    i1, i2, i3 = 0, 700, 1500
    f = jnp.asarray(w.f)
    P21 = ins.transition_matrix(w.t[i1 : i2 + 1], sl(i1, i2 + 1), f[i1 : i2 + 1], NOISE)
    P32 = ins.transition_matrix(w.t[i2 : i3 + 1], sl(i2, i3 + 1), f[i2 : i3 + 1], NOISE)
    P31 = ins.transition_matrix(w.t[i1 : i3 + 1], sl(i1, i3 + 1), f[i1 : i3 + 1], NOISE)
    np.testing.assert_allclose(np.asarray(P32 @ P21), np.asarray(P31), atol=1e-12 * float(jnp.abs(P31).max()))


# ---- item 12: mechanization against exact truth -----------------------------------------


def test_mechanization_reproduces_option_b_truth(full_world):
    """Option (B): truth from the same discrete equations, written independently (NumPy,
    quaternions); the JAX INS must reproduce it to rounding over 215 s (MATH.md §13.12)."""
    w, _ = full_world
    pB, vB, CB = truth_by_discrete_mechanization(w)
    nav0 = NavState(jnp.asarray(pB[0]), jnp.asarray(vB[0]), jnp.asarray(CB[0]), jnp.zeros(3), jnp.zeros(3))
    p, v, C = ins.integrate_ins(nav0, w.t, w.omega, w.f, gravity=(0.0, 0.0, -w.cfg.gravity))
    assert np.abs(np.asarray(p) - pB).max() < 1e-6
    assert np.abs(np.asarray(v) - vB).max() < 1e-8
    assert np.abs(np.asarray(C) - CB).max() < 1e-10


def _option_a_drift(rate_hz: float) -> float:
    cfg = get_preset("paper-loop").replace(imu_rate_hz=rate_hz)
    dt = 1.0 / rate_hz
    t = np.arange(int(round(cfg.duration * rate_hz)) + 1) * dt
    p, v, C, _, _ = trajectory_kinematics(cfg, t)
    _, _, _, w_mid, f_mid = trajectory_kinematics(cfg, t + 0.5 * dt)
    nav0 = NavState(jnp.asarray(p[0]), jnp.asarray(v[0]), jnp.asarray(C[0]), jnp.zeros(3), jnp.zeros(3))
    pe, _, _ = ins.integrate_ins(nav0, t, w_mid, f_mid, gravity=(0.0, 0.0, -cfg.gravity))
    return float(np.abs(np.asarray(pe) - p).max())


def test_option_a_drift_is_second_order_and_below_tolerance():
    """Option (A): analytic truth, mid-interval samples.  The mechanization is second-order
    accurate, so halving dt quarters the drift; documented tolerance at 200 Hz: 1 mm / 215 s."""
    d200 = _option_a_drift(200.0)
    d100 = _option_a_drift(100.0)
    assert d200 < 1e-3
    assert 3.0 < d100 / d200 < 5.0


# ---- scan = standalone functions; input checks -----------------------------------------


def test_run_ins_equals_integrate_plus_propagate(short_world):
    w, _ = short_world
    nav0 = NavState(jnp.asarray(w.p[0]), jnp.asarray(w.v[0]), jnp.asarray(w.C[0]),
                    jnp.array([0.01, -0.02, 0.03]), jnp.array([1e-4, 0.0, -2e-4]))  # fmt: skip
    t, gyro, acc = w.t[:400], w.omega[:400], w.f[:400]
    P0 = jnp.asarray(initial_covariance(w.cfg.initial_sigmas()))
    out = ins.run_ins(nav0, P0, t, gyro, acc, NOISE, gravity=(0, 0, -w.cfg.gravity))
    p, v, C = ins.integrate_ins(nav0, t, gyro, acc, gravity=(0, 0, -w.cfg.gravity))
    np.testing.assert_allclose(np.asarray(out.nav.p), np.asarray(p), atol=1e-12)
    nav = NavState(p, v, C, jnp.broadcast_to(nav0.ba, (400, 3)), jnp.broadcast_to(nav0.bg, (400, 3)))
    P = ins.propagate_covariance(P0, t, nav, acc, NOISE, method="series")
    # the series forms G Q_c Gᵀ with the mean DCM ½(Ĉ_j + Ĉ_j+1), orthonormal only to
    # O((|ω| dt)²) ≈ 1e-7; the closed form takes C Cᵀ = I exactly
    np.testing.assert_allclose(np.asarray(out.P), np.asarray(P), rtol=1e-6, atol=1e-12 * float(jnp.abs(P).max()))
    assert bool(np.all(np.asarray(out.finite)))
    diag = ins.run_ins(nav0, P0, t, gyro, acc, NOISE, gravity=(0, 0, -w.cfg.gravity), cov_output="diag")
    np.testing.assert_allclose(np.asarray(diag.P), np.asarray(jnp.diagonal(out.P, axis1=1, axis2=2)))
    assert np.allclose(np.asarray(out.P), np.swapaxes(np.asarray(out.P), 1, 2), atol=0)


def test_bad_imu_input_is_a_clear_error():
    nav0 = _nav()
    t = np.arange(10) * 0.005
    g = np.zeros((10, 3))
    a = np.tile([0.0, 0.0, 9.81], (10, 1))
    t_bad = t.copy()
    t_bad[5] = t_bad[4]
    with pytest.raises(ValueError, match=r"strictly increasing: t\[5\]"):
        ins.run_ins(nav0, np.eye(15), t_bad, g, a, NOISE)
    g_bad = g.copy()
    g_bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="gyro has a non-finite value at sample 7"):
        ins.integrate_ins(nav0, t, g_bad, a)
    with pytest.raises(ValueError, match=r"accel must have shape \(N, 3\)"):
        ins.run_ins(nav0, np.eye(15), t, g, a[:, :2], NOISE)
    with pytest.raises(ValueError, match="P0 must be"):
        ins.run_ins(nav0, np.eye(9), t, g, a, NOISE)


def test_float32_input_warns():
    nav0 = _nav()
    t = (np.arange(10) * 0.005).astype(np.float32)
    with pytest.warns(UserWarning, match="float32"):
        ins.run_ins(nav0, np.eye(15), t, np.zeros((10, 3), np.float32),
                    np.zeros((10, 3), np.float32), NOISE)  # fmt: skip


def test_inject_and_error_are_inverse_and_indelman_signs():
    est = _nav(5)
    dx = jnp.asarray(np.random.default_rng(6).normal(size=15) * 0.01)
    np.testing.assert_allclose(
        np.asarray(error_state.nav_error(error_state.inject(est, dx), est)), np.asarray(dx), atol=1e-14
    )
    ind = error_state.to_indelman_error(dx)
    np.testing.assert_allclose(np.asarray(ind[0:3]), -np.asarray(dx[0:3]))
    np.testing.assert_allclose(np.asarray(ind[9:12]), -np.asarray(dx[12:15]))  # d = −δb_g first
    np.testing.assert_allclose(np.asarray(error_state.from_indelman_error(ind)), np.asarray(dx))


def test_one_initial_covariance_for_simulation_and_real_runs():
    """``P0 = diag(σ²)`` from 15 σ (MATH.md §12.4), the simulator's and a real run's alike;
    a wrong number of σ is refused by name."""
    from jaxnav.episodes.real import real_initial_sigmas
    from jaxnav.sim import get_preset

    sig = np.asarray(get_preset("paper-loop").initial_sigmas())
    np.testing.assert_array_equal(initial_covariance(sig), np.diag(sig**2))
    P_real = initial_covariance(real_initial_sigmas(truth_biases=True))
    assert P_real[0, 0] == pytest.approx(0.02**2) and P_real[14, 14] == pytest.approx(0.002**2)
    with pytest.raises(ValueError, match="expected 15 standard deviations"):
        initial_covariance(sig[:9])


def test_gravity_helpers():
    from jaxnav import gravity

    np.testing.assert_allclose(gravity.gravity_vector(9.8, "NED"), [0, 0, 9.8])
    assert abs(gravity.normal_gravity(0.0) - 9.7803253359) < 1e-9
    assert abs(gravity.normal_gravity(90.0) - 9.8321849378) < 1e-6  # WGS-84 polar gravity


# ---- covariance consistency: Monte Carlo NEES (MATH.md §13.15 band) ---------------------


def test_propagated_covariance_matches_monte_carlo(short_world):
    """200 vmapped INS-only runs of 10 s whose truth follows the filter's own models: the
    run-averaged 15-state NEES at 5 s and 10 s lies in the two-sided 95 % χ²₍₁₅ₓ₂₀₀₎/200 band
    [14.25, 15.77]; the position-only NEES in its dof-3 band."""
    w, arrays = short_world
    cfg = w.cfg
    n10 = int(round(10.0 * cfg.imu_rate_hz))
    P0 = jnp.asarray(initial_covariance(cfg.initial_sigmas()))
    noise = cfg.imu_noise
    g_n = jnp.array([0.0, 0.0, -cfg.gravity])
    dts = jnp.diff(arrays.t)[:n10]

    def one(key):
        run = simulate_run(arrays, key, cfg)

        def body(c, xs):
            wj, fj, dt = xs
            return ins.ins_step(c, wj, fj, dt, noise, g_n), None

        xs = (run.gyro[:n10], run.accel[:n10], dts)
        half = n10 // 2
        c5, _ = jax.lax.scan(body, ins.InsCarry(run.nav0, P0), jax.tree.map(lambda a: a[:half], xs))
        c10, _ = jax.lax.scan(body, c5, jax.tree.map(lambda a: a[half:], xs))
        out = []
        for c, j in ((c5, half), (c10, n10)):
            truth = NavState(arrays.p[j], arrays.v[j], arrays.C[j], run.ba[j], run.bg[j])
            out.append((error_state.nav_error(truth, c.nav), c.P))
        return out

    keys = jax.vmap(jax.random.key)(jnp.arange(200))
    res = jax.jit(jax.vmap(one))(keys)
    lo, hi = nees_band(15, 200)
    lo3, hi3 = nees_band(3, 200)
    # NEES in NumPy: jaxlib's batched LAPACK kernels (ParallelBatchMap) were seen to deadlock
    # on this 2-core machine for a batch of 200 Cholesky factorizations
    for e, P in res:
        e, P = np.asarray(e), np.asarray(P)
        full = np.einsum("ri,ri->r", e, np.linalg.solve(P, e[..., None])[..., 0])
        pos = np.einsum("ri,ri->r", e[:, :3], np.linalg.solve(P[:, :3, :3], e[:, :3, None])[..., 0])
        assert lo < full.mean() < hi
        assert lo3 < pos.mean() < hi3
    assert math.isclose(lo, 14.25, abs_tol=0.01) and math.isclose(hi, 15.77, abs_tol=0.01)
