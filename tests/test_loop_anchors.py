"""Loop updates with first-pass poses as Schmidt anchors (MATH.md §9.9) and the tests of an
update's consistency (§9.10): the algebra against a dense Kalman update, the anchor
bookkeeping over many keyframes against a brute-force covariance of every keyframe pose, one
real loop update in Schmidt and full form (and a twin anchor that must get its twin's
posterior), the state-space test on a consistent and an over-confident prior, and the
negative-pivot report of an indefinite prior."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.anchors import anchor_slots, cross_update, keyframe_anchor_slots, no_anchors
from jaxnav.episodes.simulated import filter_camera, keyframe_truth
from jaxnav.filter import end_keyframe, propagate_anchors
from jaxnav.iekf import Information, information_posterior, information_sums, prior_sqrt, whiten
from jaxnav.linalg import psd_sqrt_checked
from jaxnav.rotations import so3_exp
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.types import FilterConfig, FilterSchedule, NavState
from jaxnav.update import (
    POSE,
    Carry,
    anchor_rows,
    joint_prior,
    joint_spans,
    triplet_update_carry,
)

SIM = jax.jit(simulate_run, static_argnames="cfg")
ROUND = 1e-10  # relative rounding of a few dozen products of O(1) matrices in float64, with margin


def _spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.05 * np.eye(n))


def _info(rng: np.random.Generator, N: int, r: int, k: int) -> Information:
    """The information sums of ``N`` random linear features of ``r`` rows on ``k`` columns."""
    H, z = rng.normal(size=(N, r, k)), rng.normal(size=(N, r))
    R = np.stack([np.diag(rng.uniform(0.3, 1.0, r)) for _ in range(N)])
    used = jnp.ones(N, bool)
    return information_sums(whiten(jnp.asarray(H), jnp.asarray(z), jnp.asarray(R), used), used), (H, z, R)


def test_cross_update_matches_the_dense_kalman_update_of_the_whole_state():
    """:func:`cross_update` from the information sums equals the dense Kalman update of the
    whole state [joint, others]: the others' posterior cross-covariance ``(I − KH) P_ja``,
    their optimal correction and covariance decrease."""
    rng = np.random.default_rng(1)
    n, m, N, r = 12, 9, 6, 3
    spans = ((0, 3), (5, 9), (10, 12))
    cols = np.r_[0:3, 5:9, 10:12]
    Pfull = _spd(rng, n + m)
    P, cross = Pfull[:n, :n], Pfull[:n, n:]
    info, (Hk, z, R) = _info(rng, N, r, len(cols))
    dx, P_post, _, _ = information_posterior(jnp.asarray(P), info, prior_sqrt(jnp.asarray(P)), spans)
    G_cross, d_other, dP = (np.asarray(x) for x in cross_update(P_post, info, jnp.asarray(cross), dx, spans))
    H = np.zeros((N * r, n + m))
    H[:, cols] = Hk.reshape(N * r, -1)
    S = H @ Pfull @ H.T + _block_diag(R)
    K = Pfull @ H.T @ np.linalg.inv(S)
    d, Pf = K @ z.reshape(-1), Pfull - K @ S @ K.T
    np.testing.assert_allclose(np.asarray(dx), d[:n], atol=ROUND * np.abs(d).max())
    np.testing.assert_allclose(G_cross, Pf[:n, n:], atol=ROUND)
    np.testing.assert_allclose(d_other, d[n:], atol=ROUND * np.abs(d).max())
    np.testing.assert_allclose(dP, (Pfull - Pf)[n:, n:], atol=ROUND)


def _block_diag(R: np.ndarray) -> np.ndarray:
    N, r, _ = R.shape
    out = np.zeros((N * r, N * r))
    for i in range(N):
        out[i * r : (i + 1) * r, i * r : (i + 1) * r] = R[i]
    return out


def _schedule(K: int, loops: dict[int, tuple[int, int]]) -> FilterSchedule:
    do_loop, loop_idx = np.zeros(K, bool), np.zeros((K, 2), np.int32)
    for k, pair in loops.items():
        do_loop[k], loop_idx[k] = True, pair
    seq_idx = np.stack([np.arange(K) - 2, np.arange(K) - 1], axis=1).clip(0).astype(np.int32)
    z = np.zeros((K, 1, 3, 2))
    return FilterSchedule(np.arange(K) >= 2, seq_idx, z, np.zeros((K, 1), bool), do_loop, loop_idx, z,
                          np.zeros((K, 1), bool))  # fmt: skip


def test_anchor_bookkeeping_equals_the_brute_force_covariance_of_every_keyframe_pose():
    """Twelve keyframes of a linear-Gaussian model with a sequential update at every keyframe
    and three loop updates (one pair used twice): the carry's ``P_ll``, ``P_lc``, ``P_cc``,
    ``P_xa`` and ``P_aa``, kept by the filter's own propagation, anchor creation, clone shift,
    joint prior and cross-covariance update, equal the blocks of a dense covariance over
    ``[live, every keyframe pose]`` propagated by ``blkdiag(Φ, I)`` and updated by Schmidt's
    gain (zero rows for every pose outside the live state and the two clones), to rounding."""
    rng = np.random.default_rng(5)
    K = 12
    loops = {8: (1, 2), 10: (3, 4), 11: (1, 2)}
    sched = _schedule(K, loops)
    cfg = FilterConfig(updates="both", coordinates="standard")
    A = anchor_slots(sched, cfg)
    assert A == 8  # 4 anchors alive at once, rounded up to 8
    slot_of = keyframe_anchor_slots(jnp.asarray(sched.do_loop), jnp.asarray(sched.loop_idx), A)
    np.testing.assert_array_equal(np.asarray(slot_of)[[1, 2, 3, 4]], [0, 1, 2, 3])
    assert np.all(np.asarray(slot_of)[[0, 5, 6, 7, 8, 9, 10, 11]] == -1)

    nav = NavState(jnp.zeros(3), jnp.zeros(3), jnp.eye(3), jnp.zeros(3), jnp.zeros(3))
    P0 = _spd(rng, 15, 0.1)
    c = Carry(nav=nav, P_ll=jnp.asarray(P0), P_lc=jnp.zeros((15, 12)), P_cc=jnp.zeros((12, 12)), Phi=jnp.eye(15),
              buf_p=jnp.zeros((3, 3)), buf_C=jnp.tile(jnp.eye(3), (3, 1, 1)), buf_P21=jnp.zeros((3, 6, 6)),
              buf_Pf=jnp.zeros((3, 15, 6)), **no_anchors(jnp.float64, A))  # fmt: skip
    # dense reference: [live 15, pose 0, ..., pose K-1]; pose k is cloned when keyframe k ends
    Pd = P0.copy()

    def pose_cols(i: int) -> np.ndarray:
        return 15 + 6 * i + np.arange(6)

    def dense_update(Pd: np.ndarray, active: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
        S = H @ Pd @ H.T + R
        Kg = np.zeros((Pd.shape[0], H.shape[0]))
        Kg[active] = Pd[active] @ H.T @ np.linalg.inv(S)  # Schmidt: no gain rows outside the active state
        IKH = np.eye(Pd.shape[0]) - Kg @ H
        return IKH @ Pd @ IKH.T + Kg @ R @ Kg.T

    def lib_update(c: Carry, loop: bool, anchors: jax.Array | None, info: Information) -> Carry:
        o = 27 if loop else 15
        spans = joint_spans(o)
        P = joint_prior(cfg, c, jnp.asarray(0), jnp.asarray(0), loop, anchors)
        dx, P_post, _, _ = information_posterior(P, info, prior_sqrt(P), spans)
        cross = c.P_xa if not loop else jnp.concatenate([c.P_xa, anchor_rows(c, anchors)])
        G_cross, _, _ = cross_update(P_post, info, cross, dx, spans)
        return c._replace(P_ll=P_post[:15, :15], P_lc=P_post[:15, 15:27], P_cc=P_post[15:27, 15:27],
                          P_xa=G_cross[:27])  # fmt: skip

    for k in range(K):
        if k > 0:  # propagate over the interval
            Phi = np.eye(15) + 0.1 * rng.normal(size=(15, 15))
            Q = _spd(rng, 15, 1e-3)
            c = propagate_anchors(c._replace(P_ll=jnp.asarray(Phi @ np.asarray(c.P_ll) @ Phi.T + Q),
                                             P_lc=jnp.asarray(Phi) @ c.P_lc), jnp.asarray(Phi))  # fmt: skip
            F = np.eye(Pd.shape[0])
            F[:15, :15] = Phi
            Pd = F @ Pd @ F.T
            Pd[:15, :15] += Q
        updates = []
        if k in loops:
            updates.append((True, loops[k]))
        if k >= 2:
            updates.append((False, (k - 2, k - 1)))
        for loop, (i1, i2) in updates:
            info, (Hk, _, R) = _info(rng, 5, 3, 18)
            H = np.zeros((Hk.shape[0] * 3, Pd.shape[0]))
            cols = np.r_[0:3, 6:9, pose_cols(i2), pose_cols(i1)]
            H[:, cols] = Hk.reshape(-1, 18)
            active = np.r_[0:15, pose_cols(k - 1), pose_cols(k - 2)]
            Pd = dense_update(Pd, active, H, _block_diag(R))
            anchors = jnp.asarray([int(slot_of[i2]), int(slot_of[i1])]) if loop else None
            c = lib_update(c, loop, anchors, info)
        c = end_keyframe(cfg, c, jnp.asarray(k), slot_of, first=k == 0)
        # clone the pose of keyframe k in the reference
        J = np.zeros((Pd.shape[0] + 6, Pd.shape[0]))
        J[: Pd.shape[0]] = np.eye(Pd.shape[0])
        J[Pd.shape[0] :, POSE] = np.eye(6)
        Pd = J @ Pd @ J.T

    K_ = K - 1
    x = np.r_[0:15, pose_cols(K_), pose_cols(K_ - 1)]  # live, clone A = keyframe K-1, clone B = K-2
    ref_x = Pd[np.ix_(x, x)]
    lib_x = np.block([[np.asarray(c.P_ll), np.asarray(c.P_lc)], [np.asarray(c.P_lc).T, np.asarray(c.P_cc)]])
    scale = np.abs(ref_x).max()
    np.testing.assert_allclose(lib_x, ref_x, atol=ROUND * scale)
    for i in (1, 2, 3, 4):
        s = int(slot_of[i])
        np.testing.assert_allclose(np.asarray(c.P_xa)[:, 6 * s : 6 * s + 6], Pd[np.ix_(x, pose_cols(i))],
                                   atol=ROUND * scale)  # fmt: skip
        for j in (1, 2, 3, 4):
            t = int(slot_of[j])
            np.testing.assert_allclose(np.asarray(c.P_aa)[6 * s : 6 * s + 6, 6 * t : 6 * t + 6],
                                       Pd[np.ix_(pose_cols(i), pose_cols(j))], atol=ROUND * scale)  # fmt: skip


def test_anchor_slots_refuses_a_loop_pair_inside_the_clone_window():
    sched = _schedule(12, {6: (3, 4)})
    with pytest.raises(ValueError, match=r"loop_idx\[6\] = \[3, 4\].*at least 3 back"):
        anchor_slots(sched, FilterConfig(updates="both"))
    with pytest.raises(ValueError, match="anchor_slots = 1 is too small"):
        anchor_slots(_schedule(12, {8: (1, 2)}), FilterConfig(updates="both", anchor_slots=1))
    assert anchor_slots(sched, FilterConfig(updates="both", loop_prior="independent")) == 0


# ---- one real loop update ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def loop_triplet():
    """A real loop triplet of ``paper-loop`` (second pass) and its truth."""
    cfg = get_preset("paper-loop").replace(duration=115.0, max_features=24)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = SIM(arrays, jax.random.key(7), cfg=cfg)
    truth = keyframe_truth(w, arrays, run)
    sch = w.schedule
    k = int(np.flatnonzero(np.asarray(sch.loop_valid) & (np.asarray(sch.kf_pass) > 0))[0])
    i1, i2 = (int(i) for i in np.asarray(sch.loop_idx)[k])
    from jaxnav.episodes.simulated import filter_inputs

    fs = filter_inputs(w, arrays, run, "loop").schedule
    uv, mask = np.asarray(fs.loop_uv)[k], np.asarray(fs.loop_mask)[k]
    assert bool(np.asarray(fs.do_loop)[k]) and mask.sum() >= 8
    return cfg, filter_camera(w), truth, k, i1, i2, jnp.asarray(uv), jnp.asarray(mask)


#: standard deviations of the error state (δp m, δv m/s, φ rad, b_a m/s², b_g rad/s) for the tests' priors
SIGMA15 = np.r_[[0.05] * 3, [0.02] * 3, [5e-4] * 3, [1e-3] * 3, [1e-5] * 3]
SIGMA6 = np.r_[[0.05] * 3, [5e-4] * 3]


def _prior(rng: np.random.Generator, extra: int) -> np.ndarray:
    """A correlated prior over [live 15, clone A, clone B, `extra` anchor poses]."""
    sig = np.r_[SIGMA15, SIGMA6, SIGMA6, np.tile(SIGMA6, extra)]
    C = _spd(rng, sig.size)
    d = 1.0 / np.sqrt(np.diag(C))
    return (sig * d)[:, None] * C * (sig * d)[None, :]


def _carry(truth: NavState, k: int, P: np.ndarray, err: np.ndarray, anchors: list[int], twin: bool = False) -> Carry:
    """The carry at keyframe ``k``: live state, clones ``k−1`` (A), ``k−2`` (B) in ring slots
    ``(k−1) % 3``, ``(k−2) % 3``, and anchors for the keyframes ``anchors``; estimates are the
    truth minus ``err`` (standard coordinates of MATH.md §2.2, the error ``truth ⊖ estimate``);
    ``twin``: one more anchor, a copy of clone A."""

    def est(p: np.ndarray, C: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return p - e[:3], np.asarray(so3_exp(-e[3:])) @ C

    tp, tC = np.asarray(truth.p), np.asarray(truth.C)
    p_live, C_live = est(tp[k], tC[k], np.r_[err[0:3], err[6:9]])
    v, ba, bg = (np.asarray(x[k]) for x in (truth.v, truth.ba, truth.bg))
    nav = NavState(jnp.asarray(p_live), jnp.asarray(v - err[3:6]), jnp.asarray(C_live), jnp.asarray(ba - err[9:12]),
                   jnp.asarray(bg - err[12:15]))  # fmt: skip
    buf_p, buf_C = np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1))
    for kf, off in ((k - 1, 15), (k - 2, 21)):
        buf_p[kf % 3], buf_C[kf % 3] = est(tp[kf], tC[kf], err[off : off + 6])
    n_a = len(anchors) + twin
    anc_p, anc_C = np.zeros((n_a, 3)), np.tile(np.eye(3), (n_a, 1, 1))
    for a, kf in enumerate(anchors):
        anc_p[a], anc_C[a] = est(tp[kf], tC[kf], err[27 + 6 * a : 33 + 6 * a])
    if twin:
        anc_p[-1], anc_C[-1] = buf_p[(k - 1) % 3], buf_C[(k - 1) % 3]
        sel = np.r_[np.arange(27 + 6 * len(anchors)), 15 + np.arange(6)]
        P = P[np.ix_(sel, sel)]
    return Carry(nav=nav, P_ll=jnp.asarray(P[:15, :15]), P_lc=jnp.asarray(P[:15, 15:27]),
                 P_cc=jnp.asarray(P[15:27, 15:27]), Phi=jnp.eye(15), buf_p=jnp.asarray(buf_p),
                 buf_C=jnp.asarray(buf_C), buf_P21=jnp.zeros((3, 6, 6)), buf_Pf=jnp.zeros((3, 15, 6)),
                 anc_p=jnp.asarray(anc_p), anc_C=jnp.asarray(anc_C), P_xa=jnp.asarray(P[:27, 27:]),
                 P_aa=jnp.asarray(P[27:, 27:]))  # fmt: skip


_UPDATE = jax.jit(triplet_update_carry, static_argnames=("cfg", "loop"))


def _update(fc: FilterConfig, c: Carry, trip, anchors=(0, 1)):  # noqa: ANN001, ANN202
    """One loop update of the carry ``c`` (compiled once per config)."""
    cfg, cam, _, k, i1, i2, uv, mask = trip
    return _UPDATE(fc, cam, jnp.asarray(cfg.pixel_sigma), c, jnp.array([i1, i2]), uv, mask, loop=True, k=k,
                   anchors=jnp.asarray(anchors))  # fmt: skip


@pytest.mark.parametrize("coordinates", ["standard", "invariant"])
def test_schmidt_and_full_loop_updates_share_the_active_posterior_and_a_twin_gets_its_twins(loop_triplet, coordinates):
    """One real loop update (first-pass pair as anchors 0, 1; anchor 2 an exact copy of clone A):

    * Schmidt and full give the same live state, clones and ``P_xx`` (to rounding): the
      x-block of Schmidt's update is the optimal one's; so is ``P_xa`` in standard coordinates
      (in invariant ones full's anchors are corrected, so their standard coordinates, and
      with them ``P_xa``, are those of other positions);
    * Schmidt leaves the anchors and ``P_aa`` as they were; full corrects them;
    * the twin's posterior cross-covariance with the active state equals clone A's, in both
      (``cov(x⁺, a)`` is ``(I − KH) P_xa`` for Schmidt and optimal alike), and with full its
      correction and variance equal clone A's (standard coordinates; in invariant ones for
      full, whose anchors move to their invariant coordinates in the update)."""
    _, _, truth, k, i1, i2, _, _ = loop_triplet
    rng = np.random.default_rng(3)
    P = _prior(rng, 2)
    c = _carry(truth, k, P, np.zeros(P.shape[0]), [i2, i1], twin=True)
    base = FilterConfig(updates="both", coordinates=coordinates, gate_probability=None, consensus=0,
                        joint_gate_probability=None, state_gate_probability=None)  # fmt: skip
    s, info = _update(base.replace(loop_prior="schmidt"), c, loop_triplet)
    f, _ = _update(base.replace(loop_prior="full"), c, loop_triplet)
    assert int(info.neg_pivots) == 0
    scale = np.abs(P).max()
    for name in ("P_ll", "P_lc", "P_cc", *(("P_xa",) if coordinates == "standard" else ())):
        np.testing.assert_allclose(np.asarray(getattr(s, name)), np.asarray(getattr(f, name)), atol=ROUND * scale)
    np.testing.assert_allclose(np.asarray(s.nav.p), np.asarray(f.nav.p), atol=1e-9)
    assert not np.allclose(np.asarray(s.nav.p), np.asarray(c.nav.p), atol=1e-6)  # the update did something
    np.testing.assert_array_equal(np.asarray(s.P_aa), np.asarray(c.P_aa))
    np.testing.assert_array_equal(np.asarray(s.anc_p), np.asarray(c.anc_p))
    assert not np.allclose(np.asarray(f.anc_p), np.asarray(c.anc_p), atol=1e-6)
    xA = np.concatenate([np.asarray(f.P_lc)[:, :6], np.asarray(f.P_cc)[:, :6]])  # cov(x⁺, clone A⁺)
    if coordinates == "standard":
        np.testing.assert_allclose(np.asarray(s.P_xa)[:, 12:18], xA, atol=ROUND * scale)
    np.testing.assert_allclose(np.asarray(f.P_xa)[:, 12:18], xA, atol=ROUND * scale)
    np.testing.assert_allclose(np.asarray(f.P_aa)[12:18, 12:18], np.asarray(f.P_cc)[:6, :6], atol=ROUND * scale)
    sA = (k - 1) % 3
    np.testing.assert_allclose(np.asarray(f.anc_p)[2], np.asarray(f.buf_p)[sA], atol=1e-9)


def test_clone_mode_loop_update_keeps_the_joint_covariance_consistent(loop_triplet):
    """With the independent loop prior (``loop_prior="independent"``, MATH.md §9.3) a loop
    update in clone mode carries the live clones:
    their ``H`` columns are zero, so the live state's correction and ``P_ll`` must equal the
    update without them (paper mode's loop update, same prior) to rounding, while ``P_lc`` and
    ``P_cc`` are updated so that the joint ``[[P_ll, P_lc], [P_lcᵀ, P_cc]]`` stays positive
    semi-definite (before the fix ``P_lc`` was left at its prior value)."""
    cfg, cam, truth, k, i1, i2, uv, mask = loop_triplet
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
    c = Carry(nav=nav, P_ll=jnp.asarray(joint[:15, :15]), P_lc=jnp.asarray(joint[:15, 15:]),
               P_cc=jnp.asarray(joint[15:, 15:]), Phi=jnp.eye(15), buf_p=jnp.asarray(buf_p),
               buf_C=jnp.asarray(buf_C), buf_P21=jnp.zeros((R, 6, 6)), buf_Pf=jnp.asarray(buf_Pf),
               **no_anchors(jnp.float64))  # fmt: skip
    fc = FilterConfig(updates="both", gate_probability=None, consensus=0, loop_prior="independent")
    idx = jnp.array([0, 1])
    args = (cam, jnp.asarray(cfg.pixel_sigma), c, idx, uv, mask, True, k)
    new, _ = triplet_update_carry(fc, *args)
    ref, _ = triplet_update_carry(fc.replace(mode="paper"), *args)
    np.testing.assert_allclose(np.asarray(new.nav.p), np.asarray(ref.nav.p), rtol=0, atol=1e-10)
    # rounding of the invariant-coordinate transforms T = I + N with |p| ≈ 20 m over a 39-state
    # joint: about n · eps · |T|² ≈ 39 · 2.2e-16 · 400 ≈ 3e-12 of the largest entry
    P_ref = np.asarray(ref.P_ll)
    np.testing.assert_allclose(np.asarray(new.P_ll), P_ref, rtol=1e-9, atol=1e-11 * np.abs(P_ref).max())
    assert not np.allclose(np.asarray(new.nav.p), np.asarray(nav.p))  # the update did something
    post = np.block([[np.asarray(new.P_ll), np.asarray(new.P_lc)], [np.asarray(new.P_lc).T, np.asarray(new.P_cc)]])
    assert np.linalg.eigvalsh(post).min() >= -1e-12 * np.trace(post)
    assert np.abs(np.asarray(new.P_lc) - joint[:15, 15:]).max() > 1e-6  # the cross terms moved
    # the clones were corrected through their correlation with the live state
    moved = np.abs(np.asarray(new.buf_p) - buf_p).max(axis=1)
    assert moved[(k - 1) % R] > 0 and moved[(k - 2) % R] > 0 and moved[0] == moved[1] == 0


def _monte_carlo_state_test(trip, scale: float, draws: int) -> tuple[np.ndarray, ...]:  # noqa: ANN001
    """``draws`` loop updates whose errors are drawn from the prior ``P`` while the filter is
    told ``scale · P``: the state statistic, its informed dof, the prior inflation and the
    joint test's response of each."""
    _, _, truth, k, i1, i2, _, _ = trip
    rng = np.random.default_rng(11)
    P = _prior(rng, 2)
    Ls = np.linalg.cholesky(P)
    fc = FilterConfig(updates="both", coordinates="standard", state_gate_probability=0.9999)
    out = []
    for _ in range(draws):
        err = Ls @ rng.normal(size=P.shape[0])
        c = _carry(truth, k, scale * P, err, [i2, i1])
        _, info = _update(fc, c, trip)
        out.append((float(info.state_stat), float(info.state_dof), float(info.P_inflation), int(info.response)))
    return tuple(np.asarray(x) for x in zip(*out, strict=True))  # type: ignore[return-value]


def test_state_space_test_fires_on_an_over_confident_prior_and_not_on_a_consistent_one(loop_triplet):
    """48 loop updates with errors drawn from the prior (5 cm, 0.5 mrad; the image noise of the
    triplet is the simulation's, σ = 1 px), the default gates and the state test's response on
    (``state_gate_probability=0.9999``).

    Told the true prior, the statistic's mean over the draws is its informed dof within 4
    standard errors (its variance is ``2 Σ wᵢ² ≤ 2 dof``) and the test never fires (probability
    1e-4 each).  Told a quarter of it (MATH.md §9.10: an over-confident prior, which the joint
    NIS test cannot see), a strongly informed direction's statistic is 4× its share, so the
    mean ratio is above 2; on 5-8 informed dof at probability 0.9999 the test fires on about
    one update in eight (at least once in 48: a miss of all has probability 0.2 %), and what
    fires has its prior inflated."""
    stat, dof, lam, resp = _monte_carlo_state_test(loop_triplet, 1.0, 48)
    assert np.all(resp == 0)  # the joint test accepts every consistent update
    se = np.sqrt(2 * np.sum(dof)) / len(dof)
    assert abs(np.mean(stat) - np.mean(dof)) < 4 * se, (np.mean(stat), np.mean(dof), se)
    assert np.all(lam == 1.0)
    stat, dof, lam, resp = _monte_carlo_state_test(loop_triplet, 0.25, 48)
    assert np.mean(stat) / np.mean(dof) > 2.0, np.mean(stat) / np.mean(dof)
    assert np.sum(lam > 1) >= 1
    assert np.all(stat[lam > 1] > dof[lam > 1])


def test_negative_pivots_are_counted_not_zeroed_silently(loop_triplet):
    """:func:`~jaxnav.linalg.psd_sqrt_checked` counts the pivots of an indefinite matrix and
    none of a singular semi-definite one (a fresh clone); a loop update whose joint prior is
    made indefinite (``P_xa`` scaled by 3 against the same ``P_xx``, ``P_aa``) reports them."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(6, 6))
    S = X @ X.T
    clone = np.block([[S, S[:, :3]], [S[:3], S[:3, :3]]])  # exact duplicate rows
    assert int(psd_sqrt_checked(jnp.asarray(clone))[1]) == 0
    w, V = np.linalg.eigh(S)
    w[0] = -0.1 * w[-1]
    assert int(psd_sqrt_checked(jnp.asarray(V @ np.diag(w) @ V.T))[1]) >= 1
    _, _, truth, k, i1, i2, _, _ = loop_triplet
    P = _prior(np.random.default_rng(4), 2)
    P[:27, 27:] *= 3.0
    P[27:, :27] *= 3.0
    assert np.linalg.eigvalsh(P).min() < 0
    c = _carry(truth, k, P, np.zeros(P.shape[0]), [i2, i1])
    _, info = _update(FilterConfig(updates="both"), c, loop_triplet)
    assert int(info.neg_pivots) >= 1


def test_regate_at_the_first_iterate_recovers_a_run_that_lost_track():
    """``FilterConfig.regate_below`` (the per-feature gate's breakdown point, :func:`jaxnav.gauss_newton.solve`):
    ``paper-loop`` seed 140 in loop mode loses track in the second pass (every feature of the
    later loop updates rejected at the prior's linearization; final error 22 m, measured); with
    the gate applied again at the first iterate when it keeps fewer than half the features,
    the run recovers to the loop-mode scale of error (0.12 m measured; the 200-run median is
    0.21 m), while an update whose gate keeps the majority is unchanged.  Both runs with the
    first-order loop update (``state_second_order=False``): the default's second-order term
    keeps this run on track by itself (docs/consistency.md, "Loop updates at a wide prior")."""
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.evaluate import filter_config
    from jaxnav.filter import run_filter

    cfg = get_preset("paper-loop")
    _, inputs, truth = simulated_batch(cfg, [140], "loop", independent_noise=False)
    inp = jax.tree.map(lambda x: x[0], inputs)
    final = {}
    for kw in ({}, {"regate_below": 0.5}):
        out = run_filter(inp, filter_config("trifocal", "loop", state_second_order=False, **kw), filter_noise(cfg))
        final[bool(kw)] = float(np.linalg.norm(np.asarray(out.nav.p[-1]) - np.asarray(truth.p[0, -1])))
        used = np.asarray(out.feature_used)[:, 1].sum(-1)
        if not kw:
            base_used = used
    assert final[False] > 5.0, final  # the lost run (if this fails, the case no longer exercises the re-gate)
    assert final[True] < 1.0, final
    first_loop = int(np.flatnonzero(np.asarray(inp.schedule.do_loop))[0])
    assert used[first_loop] == base_used[first_loop] > 0  # a healthy first loop update is untouched
