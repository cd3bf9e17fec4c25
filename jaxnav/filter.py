"""The whole vision-aided filter over a sequence, one compiled ``lax.scan`` (MATH.md §9-10).

**Status (issue 4 open).**  With scale-normalized residuals and the iterated update the
clone-mode filter is consistent where its models hold (3 mg accelerometer, independent
image noise per update: 50-run NEES inside the χ² band, NIS/dof 1.00, see
``tests/test_filter_consistency.py``); on the ``paper-loop`` preset (10 mg) it is
over-confident, 200-run NEES 28-61 for 15 dof (README).  Not exported from ``jaxnav`` yet.

Structure: an outer ``lax.scan`` over keyframes; each step propagates the INS and the
covariance over the (fixed) number of IMU steps since the previous keyframe with an inner
``lax.scan``, stores the keyframe record in a fixed-size buffer in the carry, and applies
the triplet updates that the static-shape schedule flags for this keyframe under
``lax.cond`` (the predicates are schedule entries, not batched data, so they stay real
conditionals under ``vmap``).

Cross-covariances between the current state and the two stored poses (MATH.md §9.3):

* ``mode="paper"``: 15-state filter; ``P21 = Φ(t2, t1) P11`` and ``P31 = P32 = 0``.
* ``mode="clone"``: stochastic cloning of the poses (δp, φ) of the last two keyframes.  Only
  the live 15×15 block and the live-clone cross terms are propagated (``P_lc ← Φ P_lc``);
  the sequential update is exact.  For loop triplets the stored exact ``P21`` of the
  first-pass pair is used with ``P31 = P32 = 0`` (MATH.md §9.3 default).

Measurement: ``z = −h``, ``H = [H3, H2(pose), H1(pose)]`` and ``R_i = D_i R_y D_iᵀ`` from
``residual_and_jacobians``; update with :func:`jaxnav.iekf.structured_update` (Joseph form,
per-feature χ² gate); injection and reset by MATH.md §2.3.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.constraints import epipolar_residual, residual_and_jacobians, threeview_residual, trifocal_residual
from jaxnav.constraints.common import scale_normalized
from jaxnav.iekf import UpdateResult, chi2_gate, effective_noise, leave_one_out_nis, structured_update
from jaxnav.ins import DiscretizationMethod, InsCarry, inject, ins_step_with_transition
from jaxnav.rotations import so3_exp
from jaxnav.types import ImuNoise, NavState

POSE = np.array([0, 1, 2, 6, 7, 8])  # δp and φ columns of the 15-state
METHODS = ("ins", "epipolar", "threeview", "trifocal")


@dataclass(frozen=True)
class FilterConfig:
    """Static configuration (hashable; it selects the compiled program).

    Attributes:
        method: ``"ins"``, ``"epipolar"`` (rows r_13), ``"threeview"`` or ``"trifocal"``.
        rows: trifocal rows per feature, 3 (default) or 4.
        mode: cross-covariance bookkeeping, ``"clone"`` (default) or ``"paper"``.
        updates: ``"sequential"``, ``"loop"`` (sequential in the first pass, loop triplets
            after) or ``"both"``.
        gate_probability: χ² gate per feature (``None``: no gating).
        iterations: Gauss-Newton iterations of each update (1: the plain implicit EKF).
        second_order_noise: add the second-order image-noise term to ``D R Dᵀ``
            (:func:`_second_order_noise`); ``None``: only for ``rows=4``, whose fourth row
            has nearly no first-order noise.
        discretization: ``Φ``/``Q_d`` per IMU step (:func:`jaxnav.ins.step_transition`):
            ``"closed_form"`` (exact for random-walk biases, the default) or ``"series"``
            (Gauss-Markov biases).  Static, because the noise pytree is traced.
        normalize_scale: divide each residual by the size of its camera-centre baselines,
            which makes it exactly invariant to the overall scale (see :func:`_residual_fn`).
        checkpoint: wrap the camera-interval body (propagation plus updates) in
            ``jax.checkpoint``: under ``jax.grad`` the backward pass recomputes each interval
            instead of storing every IMU step's intermediates (memory ∝ keyframes, not IMU
            steps); no effect on a forward-only run.
        consensus: rounds of the consensus re-gate after each gated update (0: off): each
            round drops the used feature with the largest leave-one-out NIS
            (:func:`~jaxnav.iekf.leave_one_out_nis`) if it exceeds the χ² gate and solves the
            update again from the prior (data snooping, MATH.md §9.4).  Catches wrong matches
            that pass the wide prior gate while ``P`` is still large.
    """

    method: str = "trifocal"
    rows: int = 3
    mode: str = "clone"
    updates: str = "sequential"
    gate_probability: float | None = 0.999
    iterations: int = 2
    normalize_scale: bool = True
    second_order_noise: bool | None = None
    discretization: str = "closed_form"
    checkpoint: bool = True
    consensus: int = 2

    @property
    def uses_second_order_noise(self) -> bool:
        """Whether the update adds :func:`_second_order_noise` (``None``: only trifocal rows=4)."""
        if self.second_order_noise is not None:
            return self.second_order_noise
        return self.method == "trifocal" and self.rows == 4

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.rows not in (3, 4):
            raise ValueError(f"rows must be 3 or 4, got {self.rows}")
        if self.mode not in ("clone", "paper"):
            raise ValueError(f"mode must be 'clone' or 'paper', got {self.mode!r}")
        if self.discretization not in ("closed_form", "series", "van_loan"):
            raise ValueError(
                f"discretization must be 'closed_form', 'series' or 'van_loan', got {self.discretization!r}"
            )
        if not isinstance(self.consensus, int) or isinstance(self.consensus, bool) or self.consensus < 0:
            raise ValueError(f"consensus must be an int >= 0 (rounds of the re-gate), got {self.consensus!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.updates not in ("sequential", "loop", "both"):
            raise ValueError(f"updates must be 'sequential', 'loop' or 'both', got {self.updates!r}")


class Camera(NamedTuple):
    """Camera pytree for the filter: intrinsics ``fx, fy, cx, cy`` (px), ``R_cb`` = ``C_c^b``
    ``(3, 3)`` and the lever arm ``(3,)`` (optical centre in b, m)."""

    fx: Array
    fy: Array
    cx: Array
    cy: Array
    R_cb: Array
    lever_arm: Array


class FilterNoise(NamedTuple):
    """The noise parameters of :func:`run_filter`, a pytree (differentiable): the IMU's
    continuous-time densities (:class:`~jaxnav.types.ImuNoise`, MATH.md §4.3 units) and the
    image noise ``pixel_sigma`` (px, 1σ per coordinate)."""

    imu: ImuNoise
    pixel_sigma: Array


class FilterInputs(NamedTuple):
    """One sequence for :func:`run_filter` (``K`` keyframes, ``L`` IMU steps between them).

    Attributes:
        nav0: initial estimate at keyframe 0.
        P0: ``(15, 15)`` initial error covariance (MATH.md §2.2 order).
        dts: ``((K−1) L,)`` IMU step lengths, s; a step with ``dt = 0`` changes nothing, so
            unequal gaps between keyframes are padded with zero steps.
        gyro, accel: ``((K−1) L, 3)`` the IMU samples integrated over those steps (rad/s, m/s²).
        g_n: ``(3,)`` gravity in n, m/s².
        camera: :class:`Camera`.
        schedule: :class:`FilterSchedule`.
    """

    nav0: NavState
    P0: Array
    dts: Array
    gyro: Array
    accel: Array
    g_n: Array
    camera: Camera
    schedule: FilterSchedule


class FilterSchedule(NamedTuple):
    """Static-shape inputs of :func:`run_filter` (``K`` keyframes, ``M`` feature slots).

    ``do_seq``/``do_loop`` ``(K,)`` say which triplet updates run at each keyframe;
    ``*_idx (K, 2)`` are the keyframes ``(i1, i2)`` of the triplet ending at keyframe ``k``;
    ``*_uv (K, M, 3, 2)`` the pixels of each matched feature in the three images (order
    ``t1, t2, t3``), ``*_mask (K, M)`` the valid ones.  Holding the triplets' pixels (not
    slots into per-keyframe arrays) lets a front end hand over chained matches directly and
    lets a simulation give every update its own image noise (:func:`with_independent_noise`).
    """

    do_seq: Array
    seq_idx: Array
    seq_uv: Array
    seq_mask: Array
    do_loop: Array
    loop_idx: Array
    loop_uv: Array
    loop_mask: Array


class FilterOutput(NamedTuple):
    """Per-keyframe outputs of :func:`run_filter` (leading axis ``K``).

    ``nav_prior``/``nav`` are the states at each keyframe before and after its updates;
    ``P_diag`` the posterior covariance diagonal ``(K, 15)``; ``P`` the full posterior
    ``(K, 15, 15)``; ``nis``, ``dof``, ``used`` ``(K, 2)`` for the (sequential, loop) updates
    (zero where none ran): NIS of the update at the prior, its scalar rows, the features that
    entered it; ``logdet`` ``(K, 2)`` the log-determinant of that update's innovation
    covariance (so ``−½ (nis + logdet + dof log 2π)`` is its log-likelihood);
    ``feature_used`` ``(K, 2, M)`` which features passed the gate; ``finite`` ``(K,)`` every
    state and covariance entry finite.
    """

    nav_prior: NavState
    nav: NavState
    P: Array
    P_diag: Array
    nis: Array
    dof: Array
    used: Array
    logdet: Array
    feature_used: Array
    finite: Array


def _gather_triplets(kf_uv: Array, idx: Array, slots: Array) -> Array:
    """``(K, M, 3, 2)`` pixels of triplets ``(idx[k, 0], idx[k, 1], k)`` from ``kf_uv (K, M, 2)``."""
    K = kf_uv.shape[0]
    frames = jnp.concatenate([idx, jnp.arange(K)[:, None]], axis=1)  # (K, 3)
    return kf_uv[frames[:, None, :], slots]


def make_schedule(schedule, kf_uv: Array, updates: str) -> FilterSchedule:  # noqa: ANN001
    """:class:`FilterSchedule` from a simulator :class:`~jaxnav.sim.Schedule` and the
    keyframe pixels ``kf_uv (K, M, 2)`` (pure JAX in ``kf_uv``: jit/vmap it freely)."""
    first = np.asarray(schedule.kf_pass) == 0
    seq = np.asarray(schedule.seq_valid)
    loop = np.asarray(schedule.loop_valid)
    if updates == "sequential":
        do_seq, do_loop = seq, np.zeros_like(loop)
    elif updates == "loop":
        do_loop = loop & ~first
        do_seq = seq & first
    elif updates == "both":
        do_seq, do_loop = seq, loop
    else:
        raise ValueError(f"updates must be 'sequential', 'loop' or 'both', got {updates!r}")
    kf_uv = jnp.asarray(kf_uv)
    seq_idx, loop_idx = jnp.asarray(schedule.seq_idx), jnp.asarray(schedule.loop_idx)
    return FilterSchedule(
        jnp.asarray(do_seq), seq_idx, _gather_triplets(kf_uv, seq_idx, jnp.asarray(schedule.seq_slots)),
        jnp.asarray(schedule.seq_mask), jnp.asarray(do_loop), loop_idx,
        _gather_triplets(kf_uv, loop_idx, jnp.asarray(schedule.loop_slots)), jnp.asarray(schedule.loop_mask),
    )  # fmt: skip


def with_independent_noise(sched: FilterSchedule, key: Array, pixel_sigma: float | Array) -> FilterSchedule:
    """Add fresh ``N(0, σ²)`` pixel noise to every triplet of ``sched`` (built from clean pixels).

    The filter treats the image noise of each update as independent of every other update's
    (MATH.md §9.1).  With one noisy pixel per image, consecutive sequential triplets
    ``(k−2, k−1, k)`` and ``(k−1, k, k+1)`` share two images and so share noise, which the
    filter does not model; this gives a simulation whose truth follows the filter's own model
    (MATH.md §13 item 15).
    """
    k1, k2 = jax.random.split(key)
    noisy = []
    for k, uv, mask in ((k1, sched.seq_uv, sched.seq_mask), (k2, sched.loop_uv, sched.loop_mask)):
        n = pixel_sigma * jax.random.normal(k, uv.shape, uv.dtype)
        noisy.append(jnp.where(mask[..., None, None], uv + n, uv))
    return sched._replace(seq_uv=noisy[0], loop_uv=noisy[1])


class _Carry(NamedTuple):
    nav: NavState
    P_ll: Array  # (15, 15)
    P_lc: Array  # (15, 12): live × [clone A (k-1), clone B (k-2)]
    P_cc: Array  # (12, 12)
    Phi: Array  # (15, 15) transition since the previous keyframe (paper mode)
    # keyframe records in R slots, keyframe k in slot k % R (R = K with loop updates, else 3:
    # sequential triplets (k-2, k-1, k) need only the last two; a small carry also keeps the
    # memory of jax.grad, which saves the carry of every checkpointed interval, O(K) not O(K²))
    buf_p: Array  # (R, 3) keyframe positions (clone corrections applied in clone mode)
    buf_C: Array  # (R, 3, 3)
    buf_P21: Array  # (R, 6, 6) pose cross-covariance of keyframe k with k-1
    buf_Pf: Array  # (R, 15, 6) pose columns P[:, pose] of each keyframe's covariance


def _residual_fn(cfg: FilterConfig):  # noqa: ANN202
    """The residual of ``cfg.method`` over views (t1, t2, t3), scale-normalized on request."""
    f: Callable[..., Array]
    views: tuple[int, ...]
    if cfg.method == "trifocal":
        f, views = partial(trifocal_residual, rows=cfg.rows), (0, 1, 2)
    elif cfg.method == "threeview":
        f, views = threeview_residual, (0, 1, 2)
    else:
        f, views = partial(epipolar_residual, views=(1, 3)), (0, 2)
    return scale_normalized(f, views) if cfg.normalize_scale else f


def _second_order_noise(
    cfg: FilterConfig, cam: Camera, positions: Array, rotations: Array, y: Array, sig: Array
) -> Array:
    """Second-order image-noise term of the effective noise, ``(M, rows, rows)``.

    ``h(y + v) ≈ h + D v + ½ vᵀ ∇²h v``; for Gaussian ``v ~ N(0, R_y)`` the quadratic part adds
    ``Cov(½ vᵀ A_a v, ½ vᵀ A_b v) = ½ tr(A_a R_y A_b R_y)`` to ``D R_y Dᵀ`` (``A_a`` the Hessian
    of row ``a``).  The trifocal rows are bilinear in the line pencils, and the row pairing two
    near-epipolar lines is second-order small (MATH.md §6.6): without this term its first-order
    noise ``D R_y Dᵀ`` nearly vanishes and the filter over-trusts it and diverges.
    """
    res = _residual_fn(cfg)

    def one(yy: Array) -> Array:
        f = lambda z: res(positions, rotations, z.reshape(1, 3, 2), R_cb=cam.R_cb, lever_arm=cam.lever_arm)[0]  # noqa: E731
        Hs = jax.hessian(f)(yy.reshape(6))  # (rows, 6, 6)
        AR = Hs * (sig * sig)[None, None, :]  # A_a R_y (R_y diagonal)
        return 0.5 * jnp.einsum("aij,bji->ab", AR, AR)

    return jax.vmap(one)(y)


def _triplet_update(
    cfg: FilterConfig,
    cam: Camera,
    pixel_sigma: Array,
    c: _Carry,
    idx: Array,
    uv: Array,
    mask: Array,
    loop: bool,
    k: Array | int = 2,
) -> tuple[_Carry, Array, Array, Array, Array]:
    """One triplet update of the current state (keyframe ``k``) with past keyframes
    ``idx = (i1, i2)``; ``uv (M, 3, 2)`` the triplet's pixels, ``mask (M,)`` the valid features.

    Joint error state ``[δx(t3) (15), pose(t2) (6), pose(t1) (6)]``.  A loop update in
    ``clone`` mode also carries the two live clones (keyframes ``k−1``, ``k−2``), which are
    correlated with ``δx(t3)`` through ``P_lc``: ``[δx(t3), clone k−1, clone k−2, pose(t2),
    pose(t1)]`` (39), the old poses uncorrelated with the rest (MATH.md §9.3), ``H`` zero in
    the clone columns.  The update then corrects the clones and keeps ``P_ll``, ``P_lc``,
    ``P_cc`` a consistent (positive semi-definite) joint covariance; updating ``P_ll`` alone
    would leave ``P_lc`` from before the update, and the sequential update that follows at
    the same keyframe would use an indefinite joint prior.  With
    ``cfg.iterations > 1`` this is the iterated (Gauss-Newton) form of the implicit update:
    iterate ``j`` re-linearizes ``h`` at ``x̂ ⊕ δ_j`` and solves with the pseudo-measurement
    ``z_j = −h(x̂ ⊕ δ_j) + H_j δ_j`` against the same prior; the gate and the reported NIS
    are those of the first linearization (at the prior), the covariance that of the last.
    """
    slots = c.buf_p.shape[0]  # keyframe k is stored in slot k % slots
    i1, i2 = idx[0] % slots, idx[1] % slots
    y = jnp.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)
    y = jnp.where(mask[:, None, None], y, 0.0)
    p0 = jnp.stack([c.buf_p[i1], c.buf_p[i2], c.nav.p])
    C0 = jnp.stack([c.buf_C[i1], c.buf_C[i2], c.nav.C])
    sig = jnp.stack([pixel_sigma / cam.fx, pixel_sigma / cam.fy] * 3)
    res_fn = _residual_fn(cfg)

    with_clones = cfg.mode == "clone" and loop
    o = 27 if with_clones else 15  # offset of pose(t2) in the joint error state

    def linearize(d: Array) -> tuple[Array, Array, Array]:
        # δ order: live 15-state, [clones 12], pose(t2), pose(t1); residual order: views t1, t2, t3
        dp = jnp.stack([d[o + 6 : o + 9], d[o : o + 3], d[0:3]])
        dphi = jnp.stack([d[o + 9 : o + 12], d[o + 3 : o + 6], d[6:9]])
        positions = p0 + dp
        rotations = jax.vmap(lambda a, C: so3_exp(a) @ C)(dphi, C0)
        r, H1, H2, H3, D = residual_and_jacobians(
            res_fn, positions, rotations, y, mask=mask, R_cb=cam.R_cb, lever_arm=cam.lever_arm
        )
        R = effective_noise(D, sig)
        if cfg.uses_second_order_noise:
            R = R + _second_order_noise(cfg, cam, positions, rotations, y, sig)
        R = jnp.where(mask[:, None, None], R, jnp.eye(R.shape[-1], dtype=R.dtype))
        zc = jnp.zeros((*H3.shape[:-1], o - 15), dtype=H3.dtype)  # clone columns (loop in clone mode)
        H = jnp.concatenate([H3, zc, H2[..., POSE], H1[..., POSE]], axis=-1)  # (M, rows, o + 12)
        return r, H, R

    # joint prior of [δx3 (15), pose(t2) (6), pose(t1) (6)]
    if cfg.mode == "clone" and not loop:
        P3c = c.P_lc  # live × [clone k-1 = t2, clone k-2 = t1]
        Pcc = c.P_cc
    else:  # stored keyframe covariances, P31 = P32 = 0 (MATH.md §9.3)
        P22 = c.buf_Pf[i2][POSE]
        P11 = c.buf_Pf[i1][POSE]
        P21 = c.buf_P21[i2]
        P3c = jnp.zeros((15, 12), dtype=c.P_ll.dtype)
        Pcc = jnp.block([[P22, P21], [P21.T, P11]])
    P = jnp.block([[c.P_ll, P3c], [P3c.T, Pcc]])
    if with_clones:
        live = jnp.block([[c.P_ll, c.P_lc], [c.P_lc.T, c.P_cc]])
        P = jax.scipy.linalg.block_diag(live, Pcc)
    r, H, R = linearize(jnp.zeros(o + 12, dtype=P.dtype))
    gate = None if cfg.gate_probability is None else chi2_gate(r.shape[-1], cfg.gate_probability)

    def solve(first: UpdateResult) -> tuple[UpdateResult, Array, Array, Array, Array, Array]:
        """Iterate from the prior with ``first.used``; returns ``(first, δx⁺, P⁺, e, H, R)``
        with ``e (M, rows)`` the post-fit residuals of the last (linear) Gauss-Newton step and
        that step's ``H``, ``R``: the linear problem ``P⁺`` solves exactly."""

        def iterate(_: int, state: tuple[Array, ...]) -> tuple[Array, ...]:
            d = state[0]
            rj, Hj, Rj = linearize(d)
            zj = -rj + jnp.einsum("frn,n->fr", Hj, d)
            res = structured_update(P, Hj, zj, Rj, mask=first.used)
            return res.dx, res.P, Hj, zj, Rj

        # covariance from the last linearization point, as in the iterated EKF
        dx, P_post, Hl, zl, Rl = jax.lax.fori_loop(1, cfg.iterations, iterate, (first.dx, first.P, H, -r, R))
        return first, dx, P_post, zl - jnp.einsum("frn,n->fr", Hl, dx), Hl, Rl

    first, dx, P_post, e, Hl, Rl = solve(structured_update(P, H, -r, R, mask=mask, gate=gate))
    if cfg.consensus and gate is not None:
        # consensus re-gate by data snooping (Baarda): a wrong match that passed the wide prior
        # gate (early, P ≈ P0) disagrees with the estimate the other features make.  Each
        # round tests the used features by the leave-one-out NIS of their post-fit residuals
        # in the last Gauss-Newton step (exact for that linear step, so χ²(rows) for a
        # feature that agrees with the rest), drops the single worst if it exceeds the gate
        # and solves again from the prior.  One at a time, because one gross error inflates
        # the others' post-fit residuals; the nonlinear residual at x̂ ⊕ δx⁺ with the
        # Jacobian there is not used: after a large correction (the first loop update) it is
        # not consistent with P⁺.
        def snoop(_: int, state: tuple) -> tuple:
            first, dx, P_post, e, Hl, Rl = state
            loo = jnp.where(first.used, leave_one_out_nis(P_post, Hl, e, Rl, first.used), -1.0)
            worst = jnp.argmax(loo)
            return jax.lax.cond(
                loo[worst] > gate,
                lambda: solve(structured_update(P, H, -r, R, mask=first.used.at[worst].set(False))),
                lambda: state,
            )

        first, dx, P_post, *_ = jax.lax.fori_loop(0, cfg.consensus, snoop, (first, dx, P_post, e, Hl, Rl))
    nav = inject(c.nav, dx[:15])
    new = c._replace(nav=nav, P_ll=P_post[:15, :15])
    if cfg.mode == "clone" and not loop:
        # apply the clones' corrections to the stored poses and keep the joint covariance
        d2, d1 = dx[15:21], dx[21:27]
        buf_p = c.buf_p.at[i2].add(d2[:3]).at[i1].add(d1[:3])
        buf_C = c.buf_C.at[i2].set(so3_exp(d2[3:]) @ c.buf_C[i2]).at[i1].set(so3_exp(d1[3:]) @ c.buf_C[i1])
        new = new._replace(P_lc=P_post[:15, 15:], P_cc=P_post[15:, 15:], buf_p=buf_p, buf_C=buf_C)
    elif with_clones:
        # the live clones' corrections and joint covariance; the old poses' part is dropped
        # (their stored records stay as they are, MATH.md §9.3)
        sa, sb = (k - 1) % slots, (k - 2) % slots
        da, db = dx[15:21], dx[21:27]
        buf_p = c.buf_p.at[sa].add(da[:3]).at[sb].add(db[:3])
        buf_C = c.buf_C.at[sa].set(so3_exp(da[3:]) @ c.buf_C[sa]).at[sb].set(so3_exp(db[3:]) @ c.buf_C[sb])
        new = new._replace(P_lc=P_post[:15, 15:27], P_cc=P_post[15:27, 15:27], buf_p=buf_p, buf_C=buf_C)
    return new, first.nis, first.dof.astype(first.nis.dtype), first.logdet, first.used


class TripletUpdate(NamedTuple):
    """Result of :func:`triplet_update`: the corrected current state, the joint posterior
    ``(27, 27)`` of ``[δx(t3), pose(t2), pose(t1)]``, the NIS and scalar rows of the update at
    the prior, and ``(M,)`` the features that passed the gate."""

    nav: NavState
    P: Array
    nis: Array
    dof: Array
    used: Array


def triplet_update(
    config: FilterConfig,
    camera: Camera,
    pixel_sigma: Array,
    nav: NavState,
    P: Array,
    past_p: Array,
    past_C: Array,
    uv: Array,
    mask: Array,
) -> TripletUpdate:
    """One sequential triplet update on its own, exactly as :func:`run_filter` does it in
    ``clone`` mode (MATH.md §9.2-9.3): for timing one update, or for checking it in isolation.

    Args:
        config: filter configuration (method, rows, gate, iterations).
        camera: :class:`Camera`.  pixel_sigma: image noise, px.
        nav: the current state at t3.  P: ``(27, 27)`` joint prior of
            ``[δx(t3) (15), pose(t2) (6), pose(t1) (6)]`` (pose = δp, φ).
        past_p, past_C: ``(2, 3)`` positions and ``(2, 3, 3)`` ``C_b^n`` at ``(t1, t2)``.
        uv: ``(M, 3, 2)`` pixels in the images at ``(t1, t2, t3)``; mask: ``(M,)`` valid ones.
    """
    dtype = P.dtype
    pad = lambda x: jnp.concatenate([x, jnp.zeros((1, *x.shape[1:]), x.dtype)])  # noqa: E731
    c = _Carry(
        nav=nav, P_ll=P[:15, :15], P_lc=P[:15, 15:], P_cc=P[15:, 15:], Phi=jnp.eye(15, dtype=dtype),
        buf_p=pad(past_p), buf_C=pad(past_C), buf_P21=jnp.zeros((3, 6, 6), dtype), buf_Pf=jnp.zeros((3, 15, 6), dtype),
    )  # fmt: skip
    cfg = dataclasses.replace(config, mode="clone")
    new, nis, dof, _, used = _triplet_update(cfg, camera, pixel_sigma, c, jnp.array([0, 1]), uv, mask, False)
    P_post = jnp.block([[new.P_ll, new.P_lc], [new.P_lc.T, new.P_cc]])
    return TripletUpdate(new.nav, P_post, nis, dof, used)


def run_filter(inputs: FilterInputs, config: FilterConfig, noise: FilterNoise) -> FilterOutput:
    """Filter a whole sequence: one compiled program per ``config`` and input shapes.

    Args:
        inputs: the sequence (:class:`FilterInputs`).
        config: static configuration (:class:`FilterConfig`).
        noise: noise parameters (:class:`FilterNoise`), traced: ``jax.grad`` may take
            derivatives with respect to them.

    Returns:
        :class:`FilterOutput`, one entry per keyframe.

    Raises:
        ValueError: for inconsistent shapes (before anything is compiled).
    """
    K = inputs.schedule.do_seq.shape[0]
    n = inputs.dts.shape[0]
    if K < 2 or n % (K - 1):
        raise ValueError(f"dts has {n} steps, which is not a whole number of steps per keyframe interval for K = {K}")
    for name in ("gyro", "accel"):
        shape = getattr(inputs, name).shape
        if shape != (n, 3):
            raise ValueError(f"inputs.{name} must have shape ({n}, 3) like dts, got {shape}")
    if inputs.P0.shape != (15, 15):
        raise ValueError(f"inputs.P0 must be (15, 15), got {inputs.P0.shape}")
    _check_sequential_triplets(inputs.schedule)
    _check_loop_triplets(inputs.schedule, config)
    return _run_filter(inputs, config, noise)


def _check_loop_triplets(sched: FilterSchedule, cfg: FilterConfig) -> None:
    """Loop triplets need ``updates="loop"`` or ``"both"``: with ``"sequential"`` only the last
    three keyframes are kept (ring buffer of 3), so a loop pair's poses would not be there."""
    if cfg.updates != "sequential" or isinstance(sched.do_loop, jax.core.Tracer):
        return
    if np.any(np.asarray(sched.do_loop)):
        k = int(np.flatnonzero(np.asarray(sched.do_loop).reshape(-1))[0])
        raise ValueError(
            f"schedule.do_loop is set (first at flat index {k}) but FilterConfig.updates = 'sequential', which keeps "
            "no keyframes for loop triplets; use updates='both' (or 'loop'), or clear do_loop"
        )


def _check_sequential_triplets(sched: FilterSchedule) -> None:
    """Sequential triplets must be ``(k-2, k-1, k)`` (the clones and the 3-slot keyframe
    buffer rely on it); checked when the schedule is concrete (not under an outer jit)."""
    if isinstance(sched.do_seq, jax.core.Tracer) or isinstance(sched.seq_idx, jax.core.Tracer):
        return
    do = np.asarray(sched.do_seq, dtype=bool)
    if do.ndim != 1:  # a batch (e.g. inside lax.map) is checked per sequence elsewhere
        return
    idx = np.asarray(sched.seq_idx)
    k = np.flatnonzero(do)
    bad = k[(idx[k, 0] != k - 2) | (idx[k, 1] != k - 1)]
    if len(bad):
        j = int(bad[0])
        raise ValueError(
            f"schedule.seq_idx[{j}] = {idx[j].tolist()}: a sequential triplet ending at keyframe {j} must use "
            f"keyframes ({j - 2}, {j - 1}); put other pairs in the loop part of the schedule"
        )


@partial(jax.jit, static_argnames=("cfg",))
def _run_filter(inputs: FilterInputs, cfg: FilterConfig, noise: FilterNoise) -> FilterOutput:
    nav0, P0, dts, gyro, accel, g_n, cam, sched = inputs
    K = sched.do_seq.shape[0]
    L = dts.shape[0] // (K - 1)
    R = K if cfg.updates != "sequential" else min(K, 3)
    method: DiscretizationMethod = cfg.discretization  # type: ignore[assignment]
    dtype = P0.dtype
    z6 = jnp.zeros((6, 6), dtype=dtype)
    c0 = _Carry(
        nav=nav0, P_ll=P0, P_lc=jnp.zeros((15, 12), dtype), P_cc=jnp.zeros((12, 12), dtype),
        Phi=jnp.eye(15, dtype=dtype), buf_p=jnp.zeros((R, 3), dtype), buf_C=jnp.zeros((R, 3, 3), dtype),
        buf_P21=jnp.zeros((R, 6, 6), dtype),
        buf_Pf=jnp.zeros((R, 15, 6), dtype),
    )  # fmt: skip
    imu = (gyro.reshape(K - 1, L, 3), accel.reshape(K - 1, L, 3), dts.reshape(K - 1, L))

    def propagate(c: _Carry, xs: tuple[Array, Array, Array]) -> _Carry:
        # the inner scan carries only the live state, its covariance and Φ(t_k, t_k-1); the
        # keyframe buffers stay outside it, and the clone cross terms take Φ once at the end
        def step(cc: tuple[InsCarry, Array], x: tuple[Array, Array, Array]) -> tuple[tuple[InsCarry, Array], None]:
            w, f, dt = x
            nxt, Phi = ins_step_with_transition(cc[0], w, f, dt, noise.imu, g_n, method)
            return (nxt, Phi @ cc[1]), None

        (ins, Phi), _ = jax.lax.scan(step, (InsCarry(c.nav, c.P_ll), jnp.eye(15, dtype=dtype)), xs)
        return c._replace(nav=ins.nav, P_ll=ins.P, P_lc=Phi @ c.P_lc, Phi=Phi)

    def at_keyframe(c: _Carry, k: Array) -> tuple[_Carry, tuple]:
        nav_prior = c.nav
        nis = jnp.zeros(2, dtype)
        dof = jnp.zeros(2, dtype)
        logdet = jnp.zeros(2, dtype)
        M = sched.seq_mask.shape[1]
        used = jnp.zeros((2, M), dtype=bool)
        if cfg.method != "ins":
            # loop update first (it resets the error to the first-pass level), then sequential
            for j, (flag, idx, uvs, mask, loop) in enumerate(
                (
                    (sched.do_seq, sched.seq_idx, sched.seq_uv, sched.seq_mask, False),
                    (sched.do_loop, sched.loop_idx, sched.loop_uv, sched.loop_mask, True),
                )[::-1]
            ):
                slot = 1 - j  # output column: 0 sequential, 1 loop

                def do(cc: _Carry, idx=idx, uvs=uvs, mask=mask, loop=loop) -> tuple:
                    return _triplet_update(cfg, cam, noise.pixel_sigma, cc, idx[k], uvs[k], mask[k], loop, k)

                def skip(cc: _Carry) -> tuple:
                    zero = jnp.zeros((), dtype)
                    return cc, zero, zero, zero, jnp.zeros(M, dtype=bool)

                c, a, b, ld, u = jax.lax.cond(flag[k], do, skip, c)
                nis, dof, used = nis.at[slot].set(a), dof.at[slot].set(b), used.at[slot].set(u)
                logdet = logdet.at[slot].set(ld)
        # store the keyframe record (after its updates) and shift the clones
        Ppose = c.P_ll[POSE][:, POSE]
        if cfg.mode == "clone":
            P21 = c.P_lc[POSE, :6]  # live pose × clone A (= keyframe k-1)
        else:  # paper mode: P21 = Φ(t_k, t_k-1) P_k-1 (pure inertial propagation in between)
            P21 = c.Phi[POSE] @ c.buf_Pf[jnp.maximum(k - 1, 0) % R]
        c = c._replace(
            buf_p=c.buf_p.at[k % R].set(c.nav.p), buf_C=c.buf_C.at[k % R].set(c.nav.C),
            buf_P21=c.buf_P21.at[k % R].set(jnp.where(k > 0, P21, z6)),
            buf_Pf=c.buf_Pf.at[k % R].set(c.P_ll[:, POSE]),
        )  # fmt: skip
        if cfg.mode == "clone":
            A = c.P_ll[:, POSE]  # new clone A = current pose
            P_lc = jnp.concatenate([A, c.P_lc[:, :6]], axis=1)
            P_cc = jnp.block([[Ppose, c.P_lc[POSE, :6]], [c.P_lc[POSE, :6].T, c.P_cc[:6, :6]]])
            c = c._replace(P_lc=P_lc, P_cc=P_cc)
        fin = jnp.all(jnp.isfinite(c.P_ll)) & jnp.all(jnp.isfinite(c.nav.p))
        return c, (nav_prior, c.nav, c.P_ll, nis, dof, logdet, used, fin)

    c, out0 = at_keyframe(c0, jnp.asarray(0))

    def body(c: _Carry, xs: tuple) -> tuple[_Carry, tuple]:
        k, imu_k = xs
        c = propagate(c, imu_k)
        return at_keyframe(c, k)

    if cfg.checkpoint:
        body = jax.checkpoint(body)
    _, outs = jax.lax.scan(body, c, (jnp.arange(1, K), imu))
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), out0, outs)
    nav_prior, nav, P, nis, dof, logdet, feature_used, fin = outs
    used = jnp.sum(feature_used, axis=-1).astype(dtype)
    P_diag = jnp.diagonal(P, axis1=1, axis2=2)
    return FilterOutput(nav_prior, nav, P, P_diag, nis, dof, used, logdet, feature_used, fin)
