"""The keyframe smoother (MATH.md §16, :mod:`jaxnav.smooth`): exact on a linear-Gaussian chain
of the filter's augmented state, fed a tape that obeys the filter's transition model,
differentiable, and consistent with a lower error than the filter over 100 s."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxnav.episodes.simulated import filter_inputs, filter_noise, fresh_noise_key, keyframe_truth, simulate_once
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter
from jaxnav.linearize import pose_offset, retract_pose
from jaxnav.metrics import ate
from jaxnav.rotations import so3_exp
from jaxnav.sim import cached_world, get_preset
from jaxnav.smooth import SmoothingError, imu_rate_trajectory, rts_pass, smooth, smooth_iterated, transition_augmented
from jaxnav.stats import nees_band
from jaxnav.types import FilterConfig, LinearizationPoses, NavState, SmootherTape
from jaxnav.update import POSE

#: the means of the linear chain are scaled by this, so that Exp/Log (MATH.md §2.2) are linear:
#: the Baker-Campbell-Hausdorff term ½ a × b of ``Log(Exp(a) Exp(b)ᵀ)`` is below ½ (SCALE·m)² for
#: means of size m, so the unscaled smoothed means agree with the dense solve to SCALE·m²
SCALE = 1e-8


def _nav(m: np.ndarray) -> NavState:
    """A 15-vector (MATH.md §2.2 order) as a state about the zero nominal (``C = Exp(φ)``)."""
    m = jnp.asarray(m)
    return NavState(m[..., 0:3], m[..., 3:6], so3_exp(m[..., 6:9]), m[..., 9:12], m[..., 12:15])


def _linear_chain(K: int, seed: int = 0):  # noqa: ANN202
    """A random linear-Gaussian chain with the filter's clone structure: ``x_{k+1} = Φ x_k + w``
    and at every ``k ≥ 2`` a measurement of ``[x_k, S x_{k−1}, S x_{k−2}]``.  Returns the
    forward Kalman filter's tape and the dense batch solution (means and marginals)."""
    rng = np.random.default_rng(seed)
    n = 15
    Phis = [np.eye(n) + 0.05 * rng.standard_normal((n, n)) for _ in range(K)]
    Qs = []
    for _ in range(K):
        A = 0.1 * rng.standard_normal((n, n))
        Qs.append(A @ A.T + 1e-3 * np.eye(n))
    P0 = np.diag(rng.uniform(0.5, 2.0, n))
    m0 = np.zeros(n)
    Hs = [0.5 * rng.standard_normal((8, 27)) for _ in range(K)]
    Rs = [np.diag(rng.uniform(0.05, 0.2, 8)) for _ in range(K)]
    # truth and measurements (scaled so the means stay tiny)
    x = [rng.multivariate_normal(m0, P0)]
    for k in range(1, K):
        x.append(Phis[k] @ x[-1] + rng.multivariate_normal(np.zeros(n), Qs[k]))
    S = np.eye(n)[POSE]
    ys = {}
    for k in range(2, K):
        z = np.concatenate([x[k], S @ x[k - 1], S @ x[k - 2]])
        ys[k] = Hs[k] @ z + rng.multivariate_normal(np.zeros(8), Rs[k])
    # forward Kalman filter over the augmented state (the filter's bookkeeping)
    z, P = np.concatenate([m0, np.zeros(12)]), np.zeros((27, 27))
    P[:15, :15] = P0
    tape = {"P_prior": [], "P_post": [], "Phi": [], "clone": []}
    prior, post = [], []
    for k in range(K):
        if k > 0:
            F = np.asarray(transition_augmented(jnp.asarray(Phis[k])))
            z, P = F @ z, F @ P @ F.T
            P[:15, :15] += Qs[k]
        tape["P_prior"].append(P.copy())
        prior.append(z[:15].copy())
        if k in ys:
            H, R = Hs[k], Rs[k]
            G = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            z = z + G @ (ys[k] - H @ z)
            IKH = np.eye(27) - G @ H
            P = IKH @ P @ IKH.T + G @ R @ G.T  # Joseph form
        tape["P_post"].append(P.copy())
        tape["Phi"].append(Phis[k] if k > 0 else np.eye(n))
        tape["clone"].append(z[15:].reshape(2, 6).copy())
        post.append(z[:15].copy())
    # dense batch least squares over (x_0 .. x_{K-1})
    N = n * K
    Lam, eta = np.zeros((N, N)), np.zeros(N)

    def add(J: np.ndarray, W: np.ndarray, r: np.ndarray) -> None:  # factor ‖J X − r‖²_W
        nonlocal Lam, eta
        Lam += J.T @ W @ J
        eta += J.T @ W @ r

    J = np.zeros((n, N))
    J[:, :n] = np.eye(n)
    add(J, np.linalg.inv(P0), m0)
    for k in range(1, K):
        J = np.zeros((n, N))
        J[:, n * k : n * k + n] = np.eye(n)
        J[:, n * (k - 1) : n * k] = -Phis[k]
        add(J, np.linalg.inv(Qs[k]), np.zeros(n))
    for k, y in ys.items():
        J = np.zeros((8, N))
        J[:, n * k : n * k + n] = Hs[k][:, :15]
        J[:, n * (k - 1) : n * k] = Hs[k][:, 15:21] @ S
        J[:, n * (k - 2) : n * (k - 1)] = Hs[k][:, 21:27] @ S
        add(J, np.linalg.inv(Rs[k]), y)
    cov = np.linalg.inv(Lam)
    mean = cov @ eta
    return tape, np.asarray(prior), np.asarray(post), mean.reshape(K, n), cov


def _tape(tape: dict, scale: float) -> SmootherTape:
    clone = np.asarray(tape["clone"]) * scale
    return SmootherTape(
        jnp.asarray(np.asarray(tape["P_prior"])), jnp.asarray(np.asarray(tape["P_post"])),
        jnp.asarray(np.asarray(tape["Phi"])), jnp.asarray(clone[..., :3]),
        jnp.where(jnp.arange(clone.shape[0])[:, None, None, None] >= jnp.array([1, 2])[None, :, None, None],
                  so3_exp(jnp.asarray(clone[..., 3:])), 0.0),
    )  # fmt: skip


def test_rts_equals_the_dense_batch_solution_on_a_linear_chain():
    """MATH.md §16: on a linear-Gaussian chain with the filter's clone structure (measurements
    of three consecutive keyframes), one RTS pass over the augmented tape gives the dense batch
    least-squares means and the diagonal blocks of the dense inverse, to rounding."""
    K = 9
    tape, prior, post, mean, cov = _linear_chain(K)
    out = jax.jit(rts_pass)(_nav(post * SCALE), _nav(prior * SCALE), _tape(tape, SCALE))  # one program
    got = np.concatenate([np.asarray(out.nav.p), np.asarray(out.nav.v), np.zeros((K, 3)), np.asarray(out.nav.ba),
                          np.asarray(out.nav.bg)], axis=1) / SCALE  # fmt: skip
    from jaxnav.rotations import so3_log

    got[:, 6:9] = np.asarray(so3_log(out.nav.C)) / SCALE
    m = float(np.max(np.abs(mean)))
    assert np.max(np.abs(got - mean)) < SCALE * m**2 + 1e-9 * m, np.max(np.abs(got - mean))
    blocks = np.stack([cov[15 * k : 15 * k + 15, 15 * k : 15 * k + 15] for k in range(K)])
    np.testing.assert_allclose(np.asarray(out.P), blocks, rtol=0, atol=1e-10 * np.max(np.abs(blocks)))
    # and the smoother changed something: the filter's marginals are not the smoothed ones
    assert np.max(np.abs(np.asarray(tape["P_post"])[:-1, :15, :15] - blocks[:-1])) > 1e-3


def _anchored_chain(K: int, A: int, made: dict[int, int], loops: dict[int, int], seed: int = 1):  # noqa: ANN202
    """:func:`_linear_chain` with ``A`` anchor slots: at the end of keyframe ``k`` in ``made``
    clone B (keyframe ``k − 2``) becomes anchor ``made[k]`` (:func:`jaxnav.smooth.transition_anchored`),
    and at keyframe ``k`` in ``loops`` a measurement of ``[x_k, clone A, clone B, anchor
    loops[k]]`` (a loop triplet's two first-pass poses in one slot, for brevity).  Returns the
    Kalman filter's tape (with the anchor blocks) over ``N = 27 + 6A`` and the dense batch
    solution over the keyframe states."""
    from jaxnav.smooth import transition_anchored

    rng = np.random.default_rng(seed)
    n, N = 15, 27 + 6 * A
    Phis = [np.eye(n) + 0.05 * rng.standard_normal((n, n)) for _ in range(K)]
    Qs = [(lambda B: B @ B.T + 1e-3 * np.eye(n))(0.1 * rng.standard_normal((n, n))) for _ in range(K)]
    P0 = np.diag(rng.uniform(0.5, 2.0, n))
    x = [rng.multivariate_normal(np.zeros(n), P0)]
    for k in range(1, K):
        x.append(Phis[k] @ x[-1] + rng.multivariate_normal(np.zeros(n), Qs[k]))
    S = np.eye(n)[POSE]
    holder = {}  # slot -> keyframe whose pose it holds, as time goes on
    meas = {}  # k -> (H over the augmented state, R, y, {block: keyframe})
    onehot = np.zeros((K, A), bool)
    for k in range(K):
        blocks = {0: k, 1: k - 1, 2: k - 2}
        if k >= 2:
            H = 0.5 * rng.standard_normal((8, N))
            H[:, 27:] = 0.0
            if k in loops:
                s = loops[k]
                assert s in holder, (k, s)
                H[:, 27 + 6 * s : 33 + 6 * s] = 0.5 * rng.standard_normal((8, 6))
                blocks[3 + s] = holder[s]
            R = np.diag(rng.uniform(0.05, 0.2, 8))
            z = np.concatenate([x[k], S @ x[k - 1], S @ x[k - 2]] + [S @ x[holder[s]] if s in holder else np.zeros(6)
                                                                     for s in range(A)])  # fmt: skip
            meas[k] = (H, R, H @ z + rng.multivariate_normal(np.zeros(8), R), blocks)
        if k in made:
            holder[made[k]] = k - 2
            onehot[k, made[k]] = True
    z, P = np.zeros(N), np.zeros((N, N))
    P[:15, :15] = P0
    tape = {"P_prior": [], "P_post": [], "Phi": [], "clone": [], "anc": []}
    prior, post = [], []
    for k in range(K):
        if k > 0:
            F = np.asarray(transition_anchored(jnp.asarray(Phis[k]), jnp.asarray(onehot[k - 1])))
            z, P = F @ z, F @ P @ F.T
            P[:15, :15] += Qs[k]
        tape["P_prior"].append(P.copy())
        prior.append(z[:15].copy())
        if k in meas:
            H, R, y, _ = meas[k]
            G = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            z = z + G @ (y - H @ z)
            IKH = np.eye(N) - G @ H
            P = IKH @ P @ IKH.T + G @ R @ G.T
        tape["P_post"].append(P.copy())
        tape["Phi"].append(Phis[k] if k > 0 else np.eye(n))
        tape["clone"].append(z[15:27].reshape(2, 6).copy())
        tape["anc"].append(z[27:].reshape(A, 6).copy())
        post.append(z[:15].copy())
    NX = n * K
    Lam, eta = np.zeros((NX, NX)), np.zeros(NX)
    Lam[:n, :n] += np.linalg.inv(P0)
    for k in range(1, K):
        J = np.zeros((n, NX))
        J[:, n * k : n * k + n] = np.eye(n)
        J[:, n * (k - 1) : n * k] = -Phis[k]
        Lam += J.T @ np.linalg.inv(Qs[k]) @ J
    for H, R, y, blocks in meas.values():
        J = np.zeros((8, NX))
        for b, j in blocks.items():
            cols = H[:, :15] if b == 0 else H[:, 15 + 6 * (b - 1) : 21 + 6 * (b - 1)] @ S
            J[:, n * j : n * j + n] += cols
        W = np.linalg.inv(R)
        Lam += J.T @ W @ J
        eta += J.T @ W @ y
    cov = np.linalg.inv(Lam)
    return tape, np.asarray(prior), np.asarray(post), (cov @ eta).reshape(K, n), cov, onehot


def test_anchored_rts_equals_the_dense_batch_solution_on_a_linear_chain():
    """MATH.md §16 with loop updates (issue 33): on a linear-Gaussian chain where first-pass
    poses become anchors when they leave the clone window (one slot reused) and later
    measurements tie the present to them, one RTS pass over the state augmented by the anchors
    gives the dense batch means and marginals over every keyframe, to rounding: the
    corrections a loop measurement makes reach the first-pass keyframes through the copies."""
    K, A = 12, 2
    made = {3: 0, 4: 1, 8: 0}  # keyframes 1, 2 become slots 0, 1; keyframe 6 overwrites slot 0
    loops = {6: 0, 7: 1, 9: 1, 10: 0, 11: 0}
    tape, prior, post, mean, cov, onehot = _anchored_chain(K, A, made, loops)
    base = _tape(tape, SCALE)
    anc = np.asarray(tape["anc"]) * SCALE
    P_prior, P_post = (np.asarray(tape[k]) for k in ("P_prior", "P_post"))
    made_slot = np.where(onehot.any(axis=1), onehot.argmax(axis=1), -1).astype(np.int32)
    tp = base._replace(P_prior=jnp.asarray(P_prior[:, :27, :27]), P_post=jnp.asarray(P_post[:, :27, :27]),
                       P_prior_xa=jnp.asarray(P_prior[:, :27, 27:]), P_prior_aa=jnp.asarray(P_prior[:, 27:, 27:]),
                       P_post_xa=jnp.asarray(P_post[:, :27, 27:]), P_post_aa=jnp.asarray(P_post[:, 27:, 27:]),
                       anc_p=jnp.asarray(anc[..., :3]), anc_C=so3_exp(jnp.asarray(anc[..., 3:])),
                       anchor_made=jnp.asarray(made_slot))  # fmt: skip
    out = jax.jit(rts_pass)(_nav(post * SCALE), _nav(prior * SCALE), tp)
    from jaxnav.rotations import so3_log

    got = np.concatenate([np.asarray(out.nav.p), np.asarray(out.nav.v), np.asarray(so3_log(out.nav.C)),
                          np.asarray(out.nav.ba), np.asarray(out.nav.bg)], axis=1) / SCALE  # fmt: skip
    m = float(np.max(np.abs(mean)))
    assert np.max(np.abs(got - mean)) < SCALE * m**2 + 1e-9 * m, np.max(np.abs(got - mean))
    blocks = np.stack([cov[15 * k : 15 * k + 15, 15 * k : 15 * k + 15] for k in range(K)])
    np.testing.assert_allclose(np.asarray(out.P), blocks, rtol=0, atol=1e-10 * np.max(np.abs(blocks)))
    # the loop measurements reached the first pass: keyframe 1 (slot 0's first pose) moved
    # against the smoother without anchors (rts_pass on the same tape's 27-state part)
    plain = jax.jit(rts_pass)(_nav(post * SCALE), _nav(prior * SCALE), SmootherTape(*tp[:5]))
    assert np.max(np.abs(np.asarray(plain.P)[1] - blocks[1])) > 1e-3 * np.max(np.abs(blocks[1]))


def test_rts_gradient_matches_finite_differences():
    """``jax.grad`` through the backward pass (reverse and forward mode) against finite
    differences, with respect to the filter's estimates and posterior covariances."""
    K = 6
    tape, prior, post, _, _ = _linear_chain(K, seed=1)
    tp = _tape(tape, 1e-2)

    def loss(p_post: jax.Array, P_post: jax.Array) -> jax.Array:
        nav = _nav(post * 1e-2)._replace(p=p_post)
        out = rts_pass(nav, _nav(prior * 1e-2), tp._replace(P_post=P_post))
        return jnp.sum(jnp.square(out.nav.p)) + 1e-3 * jnp.sum(out.P_diag)

    args = (jnp.asarray(post[:, :3] * 1e-2), tp.P_post)
    check_grads(jax.jit(loss), args, order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)


#: the world of ``test_filter_consistency``'s ``own-models``, 100 s
OWN_MODELS = get_preset("paper-loop").replace(duration=100.0, accel_bias_mg=3.0, init_vel_sigma=0.015)


@pytest.fixture(scope="module")
def smoothed_runs():
    """24 runs of 100 s of ``paper-loop`` with the filter's own noise model and independent
    image noise per update (the world of ``test_filter_consistency``'s ``own-models``),
    trifocal (defaults) with the smoother tape: truth, filter output, smoothed output."""
    cfg = OWN_MODELS
    world, arrays = cached_world(cfg)
    fc = FilterConfig(method="trifocal", smoother_tape=True)
    noise = filter_noise(cfg)
    runs = []
    for seed in range(24):
        run = simulate_once(arrays, seed, cfg)
        inputs = filter_inputs(world, arrays, run, "sequential", fresh_noise_key=fresh_noise_key(seed, True))
        out = run_filter(inputs, fc, noise)
        runs.append((keyframe_truth(world, arrays, run), out, smooth(fc, out), inputs))
    return fc, runs


def test_pose_offset_inverts_the_retraction():
    """``pose_offset`` (the ``⊖`` that gives the iterated smoother's first linearization point
    in an update's coordinates) inverts ``retract_pose`` in both error coordinates, to rounding."""
    rng = np.random.default_rng(3)
    for invariant in (False, True):
        p, dp, dphi = (jnp.asarray(rng.normal(size=3) * s) for s in (20.0, 0.5, 0.3))
        C = so3_exp(jnp.asarray(rng.normal(size=3)))
        p2, C2 = retract_pose(p, C, dp, dphi, invariant)
        dp_back, dphi_back = pose_offset(p, C, p2, C2, invariant)
        np.testing.assert_allclose(np.asarray(dphi_back), np.asarray(dphi), atol=1e-13)
        np.testing.assert_allclose(np.asarray(dp_back), np.asarray(dp), atol=1e-12)


@pytest.fixture(scope="module")
def iterated_runs(smoothed_runs):
    """The same 24 runs through the iterated smoother (:func:`jaxnav.smooth.smooth_iterated`,
    its default passes) and through the reference that knows the truth: one relinearized pass
    with every triplet factor linearized at the true poses (``LinearizationPoses`` of the
    truth, one Gauss-Newton step), the smoother's ideal linearization."""
    fc, runs = smoothed_runs
    noise = filter_noise(OWN_MODELS)
    iterated, ideal, history = [], [], []
    for truth, out, _, inputs in runs:
        sm, _, hist = smooth_iterated(inputs, fc, noise, out=out)
        iterated.append(sm)
        history.append(hist)
        ref = run_filter(inputs._replace(linearize_at=LinearizationPoses(truth.p, truth.C)),
                         fc.replace(iterations=1), noise)  # fmt: skip
        ideal.append(smooth(fc, ref))
    return iterated, ideal, history


def test_iterated_smoother_reaches_the_truth_linearized_reference(smoothed_runs, iterated_runs):
    """MATH.md §16's iterated Gauss-Newton (issue 33): over the 24 runs, the iterated
    smoother's SE(3)-aligned ATE (the trajectory's shape; the raw ATE is held by the drift of
    position and yaw, which no image observes) is below the single RTS pass's and within 5 %
    of the reference linearized at the true poses; its 15-state NEES stays in the 99 % band;
    and its passes converge: on run 0, six passes end with a step 1e-4 of the first one's.
    Measured: one pass 0.310 m, three passes 0.288 m, the reference 0.291 m (NEES 15.9)."""
    _, runs = smoothed_runs
    iterated, ideal, _ = iterated_runs

    def aligned(sm, truth) -> float:  # noqa: ANN001
        return ate(np.asarray(sm.nav.p), np.asarray(truth.p), align="se3").rmse

    one = np.mean([aligned(sm, truth) for truth, _, sm, _ in runs])
    it = np.mean([aligned(sm, truth) for (truth, *_), sm in zip(runs, iterated, strict=True)])
    ref = np.mean([aligned(sm, truth) for (truth, *_), sm in zip(runs, ideal, strict=True)])
    nees_t = np.mean([np.einsum("ki,kij,kj->k", e, np.linalg.inv(np.asarray(sm.P)), e)
                      for (truth, *_), sm in zip(runs, iterated, strict=True)
                      for e in [np.asarray(nav_error(truth, sm.nav))]], axis=0)  # fmt: skip
    lo, hi = nees_band(15, len(runs), confidence=0.99)
    print(f"SE(3)-aligned ATE: one pass {one:.3f}, iterated {it:.3f}, truth-linearized {ref:.3f} m; "
          f"iterated NEES {np.mean(nees_t[1:]):.2f} in [{lo:.2f}, {hi:.2f}]")  # fmt: skip
    assert it < one
    assert it <= 1.05 * ref
    assert lo <= float(np.mean(nees_t[1:])) <= hi
    fc, (_, out, _, inputs) = smoothed_runs[0], runs[0]
    _, _, hist = smooth_iterated(inputs, fc, filter_noise(OWN_MODELS), 6, out=out, tol_m=0.0)
    steps = [h["step_m"] for h in hist[1:]]
    assert len(hist) == 6 and steps[-1] < 1e-4 * steps[0], steps


def test_tape_follows_the_augmented_transition(smoothed_runs):
    """The filter's tape obeys the model the RTS pass assumes (module docstring of
    :mod:`jaxnav.smooth`): ``P⁻_{k+1} = F_k P⁺_k F_kᵀ + blkdiag(Q_d, 0, 0)`` with ``Q_d`` PSD,
    so every block but the live-live one equals ``F P⁺ Fᵀ`` to rounding."""
    _, runs = smoothed_runs
    tape = runs[0][1].tape
    for k in (0, 1, 2, 50, int(tape.P_post.shape[0]) - 2):
        F = transition_augmented(tape.Phi[k + 1])
        pred = np.asarray(F @ tape.P_post[k] @ F.T)
        Pm = np.asarray(tape.P_prior[k + 1])
        np.testing.assert_allclose(Pm[:, 15:], pred[:, 15:], rtol=1e-9, atol=1e-12 * np.abs(pred).max())
        Q = Pm[:15, :15] - pred[:15, :15]
        assert np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) > -1e-9 * np.abs(Pm).max(), k


def test_smoothed_nees_in_band_and_error_below_the_filter(smoothed_runs):
    """MATH.md §16, issue 33: at 100 s (and averaged over the run) the 24-run smoothed 15-state
    NEES lies in the 99 % band of ``χ²_{15·24}/24``; the smoothed position RMSE is below the
    filter's in the 24-run mean; and the fixed-lag (clone) estimate is no worse than the filter's."""
    _, runs = smoothed_runs
    nees_f, nees_s, rm_f, rm_s, rm_l = [], [], [], [], []
    for truth, out, sm, _ in runs:
        ef = np.asarray(nav_error(truth, out.nav))
        es = np.asarray(nav_error(truth, sm.nav))
        nees_f.append(np.einsum("ki,kij,kj->k", ef, np.linalg.inv(np.asarray(out.P)), ef))
        nees_s.append(np.einsum("ki,kij,kj->k", es, np.linalg.inv(np.asarray(sm.P)), es))
        rm_f.append(np.sqrt(np.mean(np.sum(ef[:, :3] ** 2, axis=1))))
        rm_s.append(np.sqrt(np.mean(np.sum(es[:, :3] ** 2, axis=1))))
        rm_l.append(np.sqrt(np.mean(np.sum((np.asarray(sm.fixed_lag_p) - np.asarray(truth.p)) ** 2, axis=1))))
    nees_s_t = np.mean(nees_s, axis=0)  # (K,) run-averaged
    lo, hi = nees_band(15, len(runs), confidence=0.99)
    print(f"smoothed NEES at 100 s {nees_s_t[-1]:.2f}, mean {np.mean(nees_s_t[1:]):.2f} in [{lo:.2f}, {hi:.2f}]; "
          f"filter {np.mean(np.mean(nees_f, axis=0)[1:]):.2f}; RMSE filter {np.mean(rm_f):.3f}, "
          f"fixed-lag {np.mean(rm_l):.3f}, smoothed {np.mean(rm_s):.3f} m")  # fmt: skip
    assert lo <= nees_s_t[-1] <= hi
    assert lo <= float(np.mean(nees_s_t[1:])) <= hi
    assert np.mean(rm_s) < np.mean(rm_f)
    assert np.mean(rm_l) <= np.mean(rm_f)


def test_imu_rate_trajectory_passes_through_the_smoothed_keyframes(smoothed_runs):
    """The IMU-rate re-integration (:func:`jaxnav.smooth.imu_rate_trajectory`) passes through
    every smoothed keyframe, and between keyframes stays within the smoothed keyframes' own
    spread of the truth (it integrates the real IMU samples from smoothed states)."""
    _, runs = smoothed_runs
    _, _, sm, inputs = runs[0]
    p, C = imu_rate_trajectory(sm.nav, inputs.dts, inputs.gyro, inputs.accel, inputs.g_n)
    K = sm.nav.p.shape[0]
    L = inputs.dts.shape[0] // (K - 1)
    np.testing.assert_allclose(np.asarray(p)[::L], np.asarray(sm.nav.p), atol=1e-9)
    np.testing.assert_allclose(np.asarray(C)[::L], np.asarray(sm.nav.C), atol=1e-9)
    # between keyframes: a smooth curve (no step larger than the motion of one IMU step allows)
    steps = np.linalg.norm(np.diff(np.asarray(p), axis=0), axis=1)
    vmax = float(np.max(np.linalg.norm(np.asarray(sm.nav.v), axis=1)))
    assert np.max(steps) <= 2.0 * vmax * float(np.max(np.asarray(inputs.dts))) + 1e-6


#: loop mode, 140 s of ``paper-loop``: the second pass from 107.5 s revisits the first pass
LOOP_WORLD = get_preset("paper-loop").replace(duration=140.0)


def test_loop_mode_smoother_on_exact_anchors_beats_the_filter_and_stays_consistent(monkeypatch):
    """Issue 33's loop triplets: 6 runs of 140 s of ``paper-loop`` in loop mode, trifocal on
    exact anchors (``loop_prior="full"``, the configuration :func:`jaxnav.smooth.smoother_config`
    gives the smoother), one RTS pass over the state augmented by the anchors.  The smoothed
    position RMSE is below the filter's in the run mean and in every run (the loop
    corrections reach the first pass through the anchors, MATH.md §16), and the smoothed
    15-state NEES, averaged over runs and keyframes and at the last keyframe, lies in the
    99 % band of ``χ²_{15·6}/6``."""
    from jaxnav.smooth import smoother_config

    cfg = LOOP_WORLD
    world, arrays = cached_world(cfg)
    fc = smoother_config(FilterConfig(method="trifocal", updates="loop"))
    assert fc.loop_prior == "full" and fc.smoother_tape
    noise = filter_noise(cfg)
    rm_f, rm_s, nees = [], [], []
    for seed in range(6):
        run = simulate_once(arrays, seed, cfg)
        truth = keyframe_truth(world, arrays, run)
        out = run_filter(filter_inputs(world, arrays, run, "loop", fresh_noise_key=fresh_noise_key(seed, True)), fc,
                         noise)  # fmt: skip
        assert out.tape is not None and out.tape.anc_p is not None  # the anchors are taped
        assert int((np.asarray(out.dof)[:, 1] > 0).sum()) > 0  # and loop updates ran
        sm = smooth(fc, out)
        ef, es = np.asarray(nav_error(truth, out.nav)), np.asarray(nav_error(truth, sm.nav))
        rm_f.append(np.sqrt(np.mean(np.sum(ef[:, :3] ** 2, axis=1))))
        rm_s.append(np.sqrt(np.mean(np.sum(es[:, :3] ** 2, axis=1))))
        nees.append(np.einsum("ki,kij,kj->k", es, np.linalg.inv(np.asarray(sm.P)), es))
    lo, hi = nees_band(15, len(nees), confidence=0.99)
    t_avg = np.mean(nees, axis=0)
    print(f"loop mode 140 s: RMSE filter {np.round(rm_f, 3)}, smoothed {np.round(rm_s, 3)}; smoothed NEES mean "
          f"{np.mean(t_avg[1:]):.2f}, last {t_avg[-1]:.2f} in [{lo:.2f}, {hi:.2f}]")  # fmt: skip
    assert np.mean(rm_s) < np.mean(rm_f) and all(s < f for s, f in zip(rm_s, rm_f, strict=True))
    assert lo <= float(np.mean(t_avg[1:])) <= hi and lo <= float(t_avg[-1]) <= hi
    # a tape over its memory limit is refused before anything is traced, with its size named
    monkeypatch.setenv("JAXNAV_SMOOTHER_TAPE_GIB", "0.01")
    inputs = filter_inputs(world, arrays, simulate_once(arrays, 0, cfg), "loop")
    with pytest.raises(ValueError, match=r"would hold \d+\.\d GiB .*JAXNAV_SMOOTHER_TAPE_GIB"):
        run_filter(inputs, fc, noise)


def test_smooth_refuses_what_it_cannot_smooth(smoothed_runs):
    """Loop updates, paper mode and a run without the tape get a clear error naming the field."""
    fc, runs = smoothed_runs
    out = runs[0][1]
    with pytest.raises(SmoothingError, match="needs a filter run with loop_prior='full'"):
        smooth(fc.replace(updates="loop"), out)  # a loop-mode run taped without its anchors
    with pytest.raises(SmoothingError, match="smoother_tape=True"):
        smooth(fc, out._replace(tape=None))
    with pytest.raises(ValueError, match="smoother_tape needs mode='clone'"):
        FilterConfig(mode="paper", smoother_tape=True)
