"""Offline smoothing of the keyframe states (MATH.md §16): a Rauch-Tung-Striebel pass over the
filter's augmented (cloned) state, run backwards over a finished filter run.

The filter in clone mode (MATH.md §9.3) carries, at each keyframe ``k``, the augmented state
``z_k = [x_k (15), pose_{k−1} (6), pose_{k−2} (6)]`` (the clones: ``(δp, φ)`` of keyframes
``k−1`` and ``k−2``), and a sequential triplet update at ``k`` acts only on ``z_k``.  So ``z_k``
is a Markov chain: between keyframes

    z_{k+1} = F_k z_k + w_k,   F_k = [[Φ_{k+1}, 0, 0], [S, 0, 0], [0, I₆, 0]],   w_k ~ N(0, blkdiag(Q_d, 0, 0))

(``S`` the pose rows ``(δp, φ)`` of the 15-state: the clone shift of :func:`jaxnav.filter.end_keyframe`;
``pose_{k−2}`` leaves the window).  The filter hands over, per keyframe, its augmented prior
``P⁻_k`` (after propagation, before the updates) and posterior ``P⁺_k`` (after the updates,
before the clone shift), the transition ``Φ_k`` and the posterior clone estimates
(:class:`jaxnav.types.SmootherTape`, ``FilterConfig.smoother_tape=True``).  The RTS recursion
(error-state form, about the filter's estimates) is

    C_k = P⁺_k F_kᵀ = Cov(z_k, z_{k+1} | data ≤ k),   G_k = C_k (P⁻_{k+1})⁻¹,
    δz_k = G_k (ẑ^s_{k+1} ⊖ ẑ⁻_{k+1}),   ẑ^s_k = ẑ⁺_k ⊕ δz_k,
    P^s_k = P⁺_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ.

``P⁻_{k+1}`` is taken after the interval's propagation, so the singular covariance of the
moment of cloning (the new clone equals the live pose) never has to be inverted; ``C_k`` is
the cross-covariance form the issue asks for.  At keyframes 0 and 1 the clones that do not
exist yet carry zero covariance: they get a unit diagonal in ``P⁻`` and zero correction (their
rows and columns of ``C_k`` are zero, so their gain is zero).

``⊖``/``⊕`` are those of MATH.md §2.2 (``C = Exp(φ) Ĉ``, additive elsewhere) on the live state
and on each clone pose.  One pass is exact for a linear-Gaussian chain (tests:
``test_smooth.py``); on the navigation problem it keeps the filter's linearization points
(the extended RTS smoother of dynamax's ``extended_kalman_smoother``), and the whole pass is a
``lax.scan`` of 27 × 27 algebra (``27 + 6A`` with ``A`` anchors), differentiable with ``jax.grad``.

:func:`smooth_iterated` re-linearizes: later passes run the filter again with the triplet
factors linearized at the previous pass's smoothed poses, then this RTS pass (Gauss-Newton
steps, MATH.md §16's first route in recursive form).

Loop triplets (issue 33): the filter's default Schmidt anchors (§9.9) are never corrected,
so that posterior is not the conditional Gaussian an RTS pass needs.  With exact anchors
(``loop_prior="full"``) it is, over the state augmented by the anchors: the filter then tapes
the anchor blocks too and :func:`rts_pass_anchored` runs the same recursion over
``27 + 6A`` (tests: the dense batch solution of a linear chain with anchors).
:func:`smooth_iterated` runs its filter passes so (:func:`smoother_config`); :func:`smooth`
refuses a loop run taped without them.  The later passes relinearize the loop triplets too,
at the smoothed poses of their first-pass keyframes (left at the filter's anchors, 3 passes
over 24 runs of 215 s ended at 0.572 m ATE and NEES 21.9; relinearized, 0.380 m and 15.3).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxnav.error_state import inject, nav_error
from jaxnav.ins import mechanize_step
from jaxnav.linearize import pose_offset, retract_pose
from jaxnav.rotations import so3_exp, so3_log
from jaxnav.types import (
    FilterConfig,
    FilterInputs,
    FilterNoise,
    FilterOutput,
    LinearizationPoses,
    NavState,
    SmootherTape,
)
from jaxnav.update import POSE


class SmoothedOutput(NamedTuple):
    """The smoothed keyframe states (leading axis ``K``): ``nav`` the estimates given every
    image of the sequence, ``P (K, 15, 15)`` their marginal error covariances (MATH.md §2.2
    coordinates about ``nav``), ``P_diag (K, 15)``; ``fixed_lag_p (K, 3)`` the fixed-lag
    estimate of each keyframe's position (m, frame n) that the filter's clones already give,
    keyframe ``k`` as corrected by the updates up to ``k + 2`` (the last two keyframes: the
    filter's final clone and live estimates)."""

    nav: NavState
    P: Array
    P_diag: Array
    fixed_lag_p: Array


class SmoothingError(ValueError):
    """A filter run the smoother cannot use (the message says which field and why)."""


def smoother_config(cfg: FilterConfig) -> FilterConfig:
    """The configuration of the smoother's own filter runs: ``cfg`` with the tape, and with loop
    updates on exact anchors (``loop_prior="full"``, MATH.md §9.9): a Schmidt anchor is never
    corrected, so that filter's posterior is not the conditional Gaussian an RTS pass runs back
    over, while with ``"full"`` the anchors are states of the chain (:func:`rts_pass_anchored`)."""
    cfg = cfg.replace(smoother_tape=True)
    return cfg.replace(loop_prior="full") if cfg.updates != "sequential" and cfg.loop_prior != "full" else cfg


def check_smoothable(cfg: FilterConfig, out: FilterOutput | None) -> None:
    """Refuse a run the RTS pass is not exact for (module docstring), naming the field;
    ``out=None``: check the configuration only (before a filter run; any loop prior: the
    smoother runs its own filter with :func:`smoother_config`)."""
    if cfg.mode != "clone":
        raise SmoothingError(f"smoothing needs FilterConfig.mode='clone' (the augmented state), got {cfg.mode!r}")
    if out is None:
        return
    if out.tape is None:
        raise SmoothingError("the filter run has no smoother tape: run it with FilterConfig(smoother_tape=True)")
    if cfg.updates != "sequential" and (cfg.loop_prior != "full" or out.tape.anc_p is None):
        raise SmoothingError(
            f"smoothing loop updates (FilterConfig.updates={cfg.updates!r}) needs a filter run with "
            f"loop_prior='full', got {cfg.loop_prior!r}: a Schmidt anchor is never corrected, so that filter's "
            "posterior is not one an RTS pass can run back over (smooth_iterated runs the filter with "
            "smoother_config)"
        )


def _pose_error(p: Array, C: Array, p0: Array, C0: Array) -> Array:
    """``(δp, φ)`` with ``p = p0 + δp``, ``C = Exp(φ) C0`` (MATH.md §2.2): :func:`pose_offset`."""
    return jnp.concatenate(pose_offset(p0, C0, p, C, invariant=False))


def transition_augmented(Phi: Array) -> Array:
    """``F (27, 27)`` of the augmented state from after keyframe ``k``'s updates to the prior
    at ``k + 1`` (module docstring), ``Phi (15, 15)`` the interval's transition."""
    F = jnp.zeros((27, 27), Phi.dtype)
    F = F.at[:15, :15].set(Phi)
    F = F.at[15 + jnp.arange(6), jnp.asarray(POSE)].set(1.0)
    return F.at[21:27, 15:21].set(jnp.eye(6, dtype=Phi.dtype))


def rts_pass(nav: NavState, nav_prior: NavState, tape: SmootherTape) -> SmoothedOutput:
    """The RTS recursion of the module docstring over one run's filter outputs (``K ≥ 2``
    keyframes; ``nav``/``nav_prior`` as in :class:`~jaxnav.types.FilterOutput`), over the
    cloned state and, when the tape has them, the anchors of loop updates
    (:func:`rts_pass_anchored`, one recursion for both: a tape without anchors has ``A = 0``).
    Pure JAX: ``jax.vmap`` it over runs, differentiate it with ``jax.grad``."""
    if tape.anc_p is None:
        K, dt = tape.P_post.shape[0], tape.P_post.dtype
        tape = tape._replace(P_prior_xa=jnp.zeros((K, 27, 0), dt), P_prior_aa=jnp.zeros((K, 0, 0), dt),
                             P_post_xa=jnp.zeros((K, 27, 0), dt), P_post_aa=jnp.zeros((K, 0, 0), dt),
                             anc_p=jnp.zeros((K, 0, 3), dt), anc_C=jnp.zeros((K, 0, 3, 3), dt),
                             anchor_made=jnp.full((K,), -1, jnp.int32))  # fmt: skip
    return rts_pass_anchored(nav, nav_prior, tape)


def transition_anchored(Phi: Array, made: Array) -> Array:
    """``F (N, N)``, ``N = 27 + 6A``, of the augmented state with ``A`` anchors from after
    keyframe ``k``'s updates to the prior at ``k + 1``: :func:`transition_augmented` on
    ``[x, clone A, clone B]``; the anchors are constant, except that ``made (A,)`` (one-hot or
    zero) marks the slot that clone B (keyframe ``k − 2``, leaving the window) becomes, its old
    contents dropped (``jaxnav.filter.make_anchor``, MATH.md §9.9)."""
    A = made.shape[0]
    dtype = Phi.dtype
    m = made.astype(dtype)
    F = jnp.zeros((27 + 6 * A, 27 + 6 * A), dtype)
    F = F.at[:27, :27].set(transition_augmented(Phi))
    F = F.at[27:, 27:].set(jnp.diag(jnp.repeat(1.0 - m, 6)))
    return F.at[27:, 21:27].set(jnp.kron(m[:, None], jnp.eye(6, dtype=dtype)))


def _times_transition_t(P: Array, Phi: Array, made: Array) -> Array:
    """``P @ transition_anchored(Phi, made).T`` by blocks: ``N²·15`` multiply-adds instead of
    ``N³`` (:func:`transition_anchored`'s rows: ``Φ`` on the live state, copies elsewhere)."""
    m = jnp.repeat(made.astype(P.dtype), 6)  # (6A,)
    live = P[:, :15] @ Phi.T
    anchors = P[:, 27:] * (1.0 - m)[None, :] + jnp.tile(P[:, 21:27], (1, made.shape[0])) * m[None, :]
    return jnp.concatenate([live, P[:, jnp.asarray(POSE)], P[:, 15:21], anchors], axis=1)


def rts_pass_anchored(nav: NavState, nav_prior: NavState, tape: SmootherTape) -> SmoothedOutput:
    """:func:`rts_pass` over the state augmented by the anchors of loop updates
    (``FilterConfig.loop_prior="full"``: the filter corrects the anchors, so its posterior over
    ``z_k = [x_k, clone A, clone B, a_0 … a_{A−1}]`` is the conditional Gaussian of the data so
    far, and ``z_k`` is a Markov chain with the transition :func:`transition_anchored`).  The
    same recursion as the module docstring's, over ``N = 27 + 6A``: an anchor is the pose of a
    first-pass keyframe copied when it leaves the clone window, so the smoothed correction of
    the anchor a later loop update moved runs back through that copy into the keyframe's own
    state, and from it to its neighbours.  Anchor slots not filled yet get unit variance in
    ``P⁻`` and zero correction, like the clones not born yet.  ``tape`` needs its anchor fields
    (:class:`~jaxnav.types.SmootherTape`)."""
    nav, nav_prior, tape = jax.tree.map(jnp.asarray, (nav, nav_prior, tape))
    assert tape.anc_p is not None and tape.anc_C is not None and tape.anchor_made is not None
    assert tape.P_prior_xa is not None and tape.P_prior_aa is not None
    assert tape.P_post_xa is not None and tape.P_post_aa is not None
    K, A = tape.anc_p.shape[:2]
    dtype = tape.P_post.dtype
    eye3 = jnp.eye(3, dtype=dtype)
    # which clones exist: at keyframe k (posterior) clone A is k−1, clone B is k−2
    ks = jnp.arange(K)
    valid = jnp.stack([ks >= 1, ks >= 2], axis=1)  # (K, 2) posterior clones at k
    # invalid clones and empty anchor slots hold zeros: an identity attitude keeps Log finite
    # (and its gradient)
    clone_C = jnp.where(valid[:, :, None, None], tape.clone_C, eye3)
    made = (tape.anchor_made[:, None] == jnp.arange(A)[None]) & (tape.anchor_made[:, None] >= 0)  # (K, A)
    filled = (jnp.cumsum(made, axis=0) - made) > 0  # (K, A): slot holds an anchor at keyframe k
    anc_C = jnp.where(filled[:, :, None, None], tape.anc_C, eye3)

    def full(Pxx: Array, Pxa: Array, Paa: Array) -> Array:
        return jnp.block([[Pxx, Pxa], [Pxa.T, Paa]])

    def block_mask(v: Array, a: Array) -> Array:  # (N,) 1 on the rows of existing blocks
        return jnp.concatenate([jnp.ones(15, dtype), jnp.repeat(v.astype(dtype), 6), jnp.repeat(a.astype(dtype), 6)])

    last = jax.tree.map(lambda x: x[-1], nav)
    z_last = (last, tape.clone_p[-1], clone_C[-1], tape.anc_p[-1], anc_C[-1])
    P_last = full(tape.P_post[-1], tape.P_post_xa[-1], tape.P_post_aa[-1])
    pose_errors = jax.vmap(_pose_error)
    retract = jax.vmap(partial(retract_pose, invariant=False))

    def back(carry: tuple, k: Array) -> tuple[tuple, tuple]:
        (live_s, cp_s, cC_s, ap_s, aC_s), P_s = carry  # smoothed z_{k+1}
        nav_k = jax.tree.map(lambda a: a[k], nav)
        prior_next = jax.tree.map(lambda a: a[k + 1], nav_prior)
        # the filter's nominal of z_{k+1} before its updates: live prior, clone A = pose of
        # x_k after its updates, clone B = keyframe k's own clone A after its updates
        cp_next = jnp.stack([nav_k.p, tape.clone_p[k, 0]])
        cC_next = jnp.stack([nav_k.C, clone_C[k, 0]])
        # the anchors' nominal at k + 1 before its updates: after the updates at k, with the
        # slot made at the end of k holding clone B
        ap_next = jnp.where(made[k][:, None], tape.clone_p[k, 1][None], tape.anc_p[k])
        aC_next = jnp.where(made[k][:, None, None], clone_C[k, 1][None], anc_C[k])
        m_next = block_mask(valid[k + 1], filled[k + 1])
        e = jnp.concatenate([
            nav_error(live_s, prior_next),
            _pose_error(cp_s[0], cC_s[0], cp_next[0], cC_next[0]),
            _pose_error(cp_s[1], cC_s[1], cp_next[1], cC_next[1]),
            pose_errors(ap_s, aC_s, ap_next, aC_next).reshape(-1),
        ]) * m_next  # fmt: skip
        P_prior_next = full(tape.P_prior[k + 1], tape.P_prior_xa[k + 1], tape.P_prior_aa[k + 1])
        Pm = P_prior_next + jnp.diag(1.0 - m_next)  # unit variance on blocks not born yet
        P_post_k = full(tape.P_post[k], tape.P_post_xa[k], tape.P_post_aa[k])
        Ck = _times_transition_t(P_post_k, tape.Phi[k + 1], made[k])  # P⁺_k Fᵀ by blocks (F is sparse)
        cf = jax.scipy.linalg.cho_factor(0.5 * (Pm + Pm.T), lower=True)
        G = jax.scipy.linalg.cho_solve(cf, Ck.T).T  # C_k P⁻⁻¹ (N, N)
        dz = G @ e
        live = inject(nav_k, dz[:15])
        ca = retract_pose(tape.clone_p[k, 0], clone_C[k, 0], dz[15:18], dz[18:21], invariant=False)
        cb = retract_pose(tape.clone_p[k, 1], clone_C[k, 1], dz[21:24], dz[24:27], invariant=False)
        da = dz[27:].reshape(A, 6)
        ap, aC = retract(tape.anc_p[k], anc_C[k], da[:, :3], da[:, 3:])
        Pk = P_post_k + G @ (P_s - P_prior_next) @ G.T
        Pk = 0.5 * (Pk + Pk.T)
        z = (live, jnp.stack([ca[0], cb[0]]), jnp.stack([ca[1], cb[1]]), ap, aC)
        return (z, Pk), (live, Pk[:15, :15])

    _, (navs, Ps) = jax.lax.scan(back, (z_last, P_last), jnp.arange(K - 1), reverse=True)
    nav_s = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]], axis=0), navs, last)
    P_s = jnp.concatenate([Ps, tape.P_post[-1][None, :15, :15]], axis=0)
    # fixed lag 2: keyframe k as clone B after the updates at k + 2
    fixed = jnp.concatenate([tape.clone_p[2:, 1], tape.clone_p[-1:, 0], nav.p[-1:]], axis=0) if K >= 3 else nav.p
    return SmoothedOutput(nav_s, P_s, jnp.diagonal(P_s, axis1=-2, axis2=-1), fixed)


#: the jitted pass (one program per shapes)
_rts = jax.jit(rts_pass)


def smooth(cfg: FilterConfig, out: FilterOutput) -> SmoothedOutput:
    """Smooth one finished filter run (``run_filter(inputs, cfg, noise)`` with
    ``cfg.smoother_tape=True``): the keyframe states given every image (module docstring).
    Raises :class:`SmoothingError` for a run it cannot use."""
    check_smoothable(cfg, out)
    assert out.tape is not None
    if out.tape.P_post.shape[0] < 2:
        raise SmoothingError("smoothing needs at least 2 keyframes")
    return _rts(out.nav, out.nav_prior, out.tape)


#: the iterated smoother's default number of passes (:func:`smooth_iterated`): on the real
#: MH_05 part-1 images the third pass moved no keyframe more than 0.3 mm
SMOOTH_PASSES = 3


def smooth_iterated(
    inputs: FilterInputs,
    cfg: FilterConfig,
    noise: FilterNoise,
    passes: int = SMOOTH_PASSES,
    *,
    out: FilterOutput | None = None,
    tol_m: float = 1e-4,
    relinearized_iterations: int | None = 1,
    progress: Callable[[str], None] | None = None,
) -> tuple[SmoothedOutput, FilterOutput, list[dict]]:
    """The iterated smoother (MATH.md §16's first route, in its recursive form: the iterated
    extended Kalman smoother of Bell 1994).  Pass 1 is the filter and :func:`smooth`; every
    later pass runs the filter again with each triplet factor (sequential and loop)
    linearized (and gated) at the previous pass's smoothed poses of its three keyframes
    (:class:`~jaxnav.types.LinearizationPoses`, ``z = −r(x̄) + H(x̄)(x̄ ⊖ x̂⁻)``), then the RTS
    pass.  A filter-and-RTS pass solves the linearized batch problem exactly (the chain of
    :func:`rts_pass`), so each pass is one Gauss-Newton step on the triplet factors; the INS
    process factors keep the filter's own nominal trajectory (``Φ`` depends on the attitude,
    the specific force and the biases, not on the position, and the smoother moves the
    attitude by a fraction of a degree).  Measured (docs/consistency.md, "§16 The iterated
    smoother"): 24 runs × 100 s of ``paper-loop``, SE(3)-aligned ATE 0.310 m after one pass,
    0.288 m after three, 0.291 m for the same smoother linearized at the true poses; the
    real MH_05 part-1 images 0.0415 → 0.0389 m (IMU densities ×4).

    ``passes``: at most this many passes (1: :func:`smooth`); stops early when no keyframe
    position moves more than ``tol_m`` (m) between passes.  ``relinearized_iterations``:
    ``FilterConfig.iterations`` of the later passes (default 1: the factor is linearized at
    the smoothed point only; ``None`` keeps ``cfg.iterations``, whose later steps move the
    point back towards the filter's iterate).  ``out``: pass 1's filter run, when it has
    been run already (with ``smoother_tape=True``; a run without the tape, or a loop-mode
    run not on exact anchors, is run again with :func:`smoother_config`).  Loop updates:
    every pass runs with exact anchors.  ``progress``: called with one line per pass (pass,
    NIS/dof of its updates, the largest position step, seconds).

    Returns the last pass's smoothed states, its filter run, and one dict per pass
    (``pass``, ``nis_per_dof``, ``step_m`` (``None`` for the first), ``seconds``, and
    ``positions (K, 3)`` its smoothed keyframe positions, m, frame n)."""
    import time

    import numpy as np

    from jaxnav.filter import run_filter

    if passes < 1:
        raise SmoothingError(f"passes must be >= 1, got {passes!r}")
    check_smoothable(cfg, None)
    given = cfg
    cfg = smoother_config(cfg)
    t0 = time.perf_counter()
    if out is None or out.tape is None or cfg != given.replace(smoother_tape=True):
        out = run_filter(inputs, cfg, noise)  # the run given is not one the RTS pass can use
    sm = jax.block_until_ready(smooth(cfg, out))
    history: list[dict] = []

    def record(j: int, o: FilterOutput, s: SmoothedOutput, step: float | None, t: float) -> None:
        dof = float(np.asarray(o.dof).sum())
        entry = {"pass": j, "nis_per_dof": float(np.asarray(o.nis).sum()) / dof if dof else None,
                 "step_m": step, "seconds": t, "positions": np.asarray(s.nav.p)}  # fmt: skip
        history.append(entry)
        if progress is not None:
            nis = "n/a" if entry["nis_per_dof"] is None else f"{entry['nis_per_dof']:.3f}"
            moved = "" if step is None else f", largest position step {step:.2e} m"
            progress(f"smoother pass {j}: NIS/dof {nis}{moved}, {t:.1f} s")

    record(1, out, sm, None, time.perf_counter() - t0)
    later = cfg if relinearized_iterations is None else cfg.replace(iterations=relinearized_iterations)
    for j in range(2, passes + 1):
        t0 = time.perf_counter()
        out = run_filter(inputs._replace(linearize_at=LinearizationPoses(sm.nav.p, sm.nav.C)), later, noise)
        new = jax.block_until_ready(smooth(later, out))
        step = float(np.max(np.linalg.norm(np.asarray(new.nav.p) - np.asarray(sm.nav.p), axis=1)))
        sm = new
        record(j, out, sm, step, time.perf_counter() - t0)
        if step < tol_m:
            break
    return sm, out, history


@jax.jit
def imu_rate_trajectory(nav_s: NavState, dts: Array, gyro: Array, accel: Array, g_n: Array) -> tuple[Array, Array]:
    """The smoothed trajectory at IMU rate, ``(p ((K−1) L + 1, 3), C ((K−1) L + 1, 3, 3))``:
    each interval is integrated (MATH.md §3.3) from its smoothed keyframe state with the
    smoothed biases, and the mismatch at the interval's end with the next smoothed keyframe
    (position and attitude ``Log``) is spread linearly in time over the interval, so the
    trajectory passes through every smoothed keyframe.  ``dts``, ``gyro``, ``accel`` as in
    :class:`~jaxnav.types.FilterInputs` (``L`` IMU steps per interval, zero-length padding
    allowed)."""
    K = nav_s.p.shape[0]
    L = dts.shape[0] // (K - 1)
    imu = (gyro.reshape(K - 1, L, 3), accel.reshape(K - 1, L, 3), dts.reshape(K - 1, L))
    starts = jax.tree.map(lambda a: a[:-1], nav_s)
    ends = jax.tree.map(lambda a: a[1:], nav_s)

    def interval(n0: NavState, n1: NavState, w: Array, f: Array, dt: Array) -> tuple[Array, Array]:
        def step(n: NavState, x: tuple[Array, Array, Array]) -> tuple[NavState, tuple[Array, Array]]:
            nxt = mechanize_step(n, x[0], x[1], x[2], g_n)
            return nxt, (nxt.p, nxt.C)

        fin, (p, C) = jax.lax.scan(step, n0, (w, f, dt))  # type: ignore[arg-type, var-annotated]
        s = jnp.cumsum(dt) / jnp.maximum(jnp.sum(dt), 1e-300)  # (L,) share of the interval
        dp, dphi = n1.p - fin.p, so3_log(n1.C @ fin.C.T)
        p = p + s[:, None] * dp
        C = jax.vmap(lambda si, Ci: so3_exp(si * dphi) @ Ci)(s, C)
        return p, C

    p, C = jax.vmap(interval)(starts, ends, *imu)
    p = jnp.concatenate([nav_s.p[:1], p.reshape(-1, 3)])
    C = jnp.concatenate([nav_s.C[:1], C.reshape(-1, 3, 3)])
    return p, C
