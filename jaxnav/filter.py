"""The whole vision-aided filter over a sequence, one compiled ``lax.scan`` (MATH.md §9-10).

**Status: experimental (issue 4 is open).**  With noise-free image points the clone-mode
sequential filter is consistent (15-state NEES 12-16 over 10 s) for all three constraints.
With 1 px image noise it is not: a single update already leaves the posterior NEES near 75
for 27 dof although the joint prior is exact and the linearization holds; see the notes of
the session that wrote this.  Not exported from ``jaxnav`` yet.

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

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.constraints import epipolar_residual, residual_and_jacobians, threeview_residual, trifocal_residual
from jaxnav.iekf import chi2_gate, effective_noise, structured_update
from jaxnav.ins import InsCarry, inject, ins_step_with_transition, resolve_method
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
        steps_per_keyframe: IMU steps between keyframes (from the schedule).
    """

    method: str = "trifocal"
    rows: int = 3
    mode: str = "clone"
    updates: str = "sequential"
    gate_probability: float | None = 0.999
    steps_per_keyframe: int = 100

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.rows not in (3, 4):
            raise ValueError(f"rows must be 3 or 4, got {self.rows}")
        if self.mode not in ("clone", "paper"):
            raise ValueError(f"mode must be 'clone' or 'paper', got {self.mode!r}")
        if self.updates not in ("sequential", "loop", "both"):
            raise ValueError(f"updates must be 'sequential', 'loop' or 'both', got {self.updates!r}")


class Camera(NamedTuple):
    """Camera pytree for the filter: intrinsics (px), ``C_c^b``, lever arm (m), pixel σ (px)."""

    fx: Array
    fy: Array
    cx: Array
    cy: Array
    R_cb: Array
    lever_arm: Array
    pixel_sigma: Array


class FilterSchedule(NamedTuple):
    """Static-shape inputs of :func:`run_filter` (``K`` keyframes, ``M`` feature slots).

    ``do_seq``/``do_loop`` ``(K,)`` say which triplet updates run at each keyframe;
    ``*_idx (K, 2)`` are the keyframes ``(i1, i2)``; ``*_slots (K, M, 3)`` the slot of each
    matched feature in the three keyframes, ``*_mask (K, M)`` the valid ones;
    ``kf_uv (K, M, 2)`` the keyframe pixels.
    """

    do_seq: Array
    seq_idx: Array
    seq_slots: Array
    seq_mask: Array
    do_loop: Array
    loop_idx: Array
    loop_slots: Array
    loop_mask: Array
    kf_uv: Array


class FilterOutput(NamedTuple):
    """Per-keyframe outputs of :func:`run_filter` (leading axis ``K``).

    ``nav_prior``/``nav`` are the states at each keyframe before and after its updates;
    ``P_diag`` the posterior covariance diagonal ``(K, 15)``; ``P`` the full posterior
    ``(K, 15, 15)``; ``nis``, ``dof``, ``used`` ``(K, 2)`` for the (sequential, loop) updates
    (zero where none ran); ``finite`` ``(K,)``.
    """

    nav_prior: NavState
    nav: NavState
    P: Array
    P_diag: Array
    nis: Array
    dof: Array
    used: Array
    finite: Array


def make_schedule(schedule, kf_uv, updates: str) -> FilterSchedule:  # noqa: ANN001
    """:class:`FilterSchedule` from a simulator :class:`~jaxnav.sim.Schedule` and keyframe pixels."""
    first = np.asarray(schedule.kf_pass) == 0
    seq = np.asarray(schedule.seq_valid)
    loop = np.asarray(schedule.loop_valid)
    if updates == "sequential":
        do_seq, do_loop = seq, np.zeros_like(loop)
    elif updates == "loop":
        do_loop = loop & ~first
        do_seq = seq & first
    else:
        do_seq, do_loop = seq, loop
    return FilterSchedule(
        jnp.asarray(do_seq), jnp.asarray(schedule.seq_idx), jnp.asarray(schedule.seq_slots),
        jnp.asarray(schedule.seq_mask), jnp.asarray(do_loop), jnp.asarray(schedule.loop_idx),
        jnp.asarray(schedule.loop_slots), jnp.asarray(schedule.loop_mask), jnp.asarray(kf_uv),
    )  # fmt: skip


class _Carry(NamedTuple):
    nav: NavState
    P_ll: Array  # (15, 15)
    P_lc: Array  # (15, 12): live × [clone A (k-1), clone B (k-2)]
    P_cc: Array  # (12, 12)
    Phi: Array  # (15, 15) transition since the previous keyframe (paper mode)
    buf_p: Array  # (K, 3) keyframe positions (clone corrections applied in clone mode)
    buf_C: Array  # (K, 3, 3)
    buf_P21: Array  # (K, 6, 6) pose cross-covariance of keyframe k with k-1
    buf_Pf: Array  # (K, 15, 15) full covariance of each keyframe (paper mode's P21 = Φ21 P11)


def _residual_fn(cfg: FilterConfig):  # noqa: ANN202
    if cfg.method == "trifocal":
        return partial(trifocal_residual, rows=cfg.rows)
    if cfg.method == "threeview":
        return threeview_residual
    return partial(epipolar_residual, views=(1, 3))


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
    c: _Carry,
    k: Array,
    idx: Array,
    slots: Array,
    mask: Array,
    kf_uv: Array,
    loop: bool,
) -> tuple[_Carry, Array, Array, Array]:
    """One triplet update at keyframe ``k`` with past keyframes ``idx = (i1, i2)``."""
    i1, i2 = idx[0], idx[1]
    uv = jnp.stack([kf_uv[i1][slots[:, 0]], kf_uv[i2][slots[:, 1]], kf_uv[k][slots[:, 2]]], axis=1)
    y = jnp.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)
    y = jnp.where(mask[:, None, None], y, 0.0)
    positions = jnp.stack([c.buf_p[i1], c.buf_p[i2], c.nav.p])
    rotations = jnp.stack([c.buf_C[i1], c.buf_C[i2], c.nav.C])
    r, H1, H2, H3, D = residual_and_jacobians(
        _residual_fn(cfg), positions, rotations, y, mask=mask, R_cb=cam.R_cb, lever_arm=cam.lever_arm
    )
    sig = jnp.stack([cam.pixel_sigma / cam.fx, cam.pixel_sigma / cam.fy] * 3)
    R = effective_noise(D, sig) + _second_order_noise(cfg, cam, positions, rotations, y, sig)
    rows = R.shape[-1]
    R = jnp.where(mask[:, None, None], R, jnp.eye(rows, dtype=R.dtype))
    H = jnp.concatenate([H3, H2[..., POSE], H1[..., POSE]], axis=-1)  # (M, rows, 27)
    # joint prior of [δx3 (15), pose(t2) (6), pose(t1) (6)]
    P22 = c.buf_Pf[i2][POSE][:, POSE]
    P11 = c.buf_Pf[i1][POSE][:, POSE]
    P21 = c.buf_P21[i2]
    if cfg.mode == "clone" and not loop:
        P3c = c.P_lc  # live × [clone k-1 = t2, clone k-2 = t1]
        Pcc = c.P_cc
    else:
        P3c = jnp.zeros((15, 12), dtype=c.P_ll.dtype)
        Pcc = jnp.block([[P22, P21], [P21.T, P11]])
    P = jnp.block([[c.P_ll, P3c], [P3c.T, Pcc]])
    gate = None if cfg.gate_probability is None else chi2_gate(rows, cfg.gate_probability)
    res = structured_update(P, H, -r, R, mask=mask, gate=gate)
    nav = inject(c.nav, res.dx[:15])
    new = c._replace(nav=nav, P_ll=res.P[:15, :15])
    if cfg.mode == "clone" and not loop:
        # apply the clones' corrections to the stored poses and keep the joint covariance
        d2, d1 = res.dx[15:21], res.dx[21:27]
        buf_p = c.buf_p.at[i2].add(d2[:3]).at[i1].add(d1[:3])
        buf_C = c.buf_C.at[i2].set(so3_exp(d2[3:]) @ c.buf_C[i2]).at[i1].set(so3_exp(d1[3:]) @ c.buf_C[i1])
        new = new._replace(P_lc=res.P[:15, 15:], P_cc=res.P[15:, 15:], buf_p=buf_p, buf_C=buf_C)
    return new, res.nis, res.dof.astype(res.nis.dtype), jnp.sum(res.used).astype(res.nis.dtype)


@partial(jax.jit, static_argnames=("cfg",))
def run_filter(
    nav0: NavState,
    P0: Array,
    dts: Array,
    gyro: Array,
    accel: Array,
    noise: ImuNoise,
    g_n: Array,
    cam: Camera,
    sched: FilterSchedule,
    cfg: FilterConfig,
) -> FilterOutput:
    """Filter a whole sequence (see the module docstring).

    Args:
        nav0, P0: initial estimate and covariance at keyframe 0 (IMU sample 0).
        dts, gyro, accel: ``((K−1) L,)`` and ``((K−1) L, 3)``: the IMU samples integrated
            between keyframes, ``L = cfg.steps_per_keyframe``.
        noise: IMU noise (a pytree: differentiable).
        g_n: gravity in n.
        cam: camera pytree.
        sched: static-shape schedule and keyframe pixels.
        cfg: static configuration.
    """
    K = sched.do_seq.shape[0]
    L = cfg.steps_per_keyframe
    method = resolve_method(noise)
    dtype = P0.dtype
    z6 = jnp.zeros((6, 6), dtype=dtype)
    c0 = _Carry(
        nav=nav0, P_ll=P0, P_lc=jnp.zeros((15, 12), dtype), P_cc=jnp.zeros((12, 12), dtype),
        Phi=jnp.eye(15, dtype=dtype), buf_p=jnp.zeros((K, 3), dtype), buf_C=jnp.zeros((K, 3, 3), dtype),
        buf_P21=jnp.zeros((K, 6, 6), dtype),
        buf_Pf=jnp.zeros((K, 15, 15), dtype),
    )  # fmt: skip
    imu = (gyro.reshape(K - 1, L, 3), accel.reshape(K - 1, L, 3), dts.reshape(K - 1, L))

    def propagate(c: _Carry, xs: tuple[Array, Array, Array]) -> _Carry:
        def step(cc: _Carry, x: tuple[Array, Array, Array]) -> tuple[_Carry, None]:
            w, f, dt = x
            nxt, Phi = ins_step_with_transition(InsCarry(cc.nav, cc.P_ll), w, f, dt, noise, g_n, method)
            return cc._replace(nav=nxt.nav, P_ll=nxt.P, P_lc=Phi @ cc.P_lc, Phi=Phi @ cc.Phi), None

        out, _ = jax.lax.scan(step, c._replace(Phi=jnp.eye(15, dtype=dtype)), xs)
        return out

    def at_keyframe(c: _Carry, k: Array) -> tuple[_Carry, tuple]:
        nav_prior = c.nav
        nis = jnp.zeros(2, dtype)
        dof = jnp.zeros(2, dtype)
        used = jnp.zeros(2, dtype)
        if cfg.method != "ins":
            # loop update first (it resets the error to the first-pass level), then sequential
            for j, (flag, idx, slots, mask, loop) in enumerate(
                (
                    (sched.do_seq, sched.seq_idx, sched.seq_slots, sched.seq_mask, False),
                    (sched.do_loop, sched.loop_idx, sched.loop_slots, sched.loop_mask, True),
                )[::-1]
            ):
                slot = 1 - j  # output column: 0 sequential, 1 loop

                def do(cc: _Carry, idx=idx, slots=slots, mask=mask, loop=loop) -> tuple:
                    return _triplet_update(cfg, cam, cc, k, idx[k], slots[k], mask[k], sched.kf_uv, loop)

                def skip(cc: _Carry) -> tuple:
                    zero = jnp.zeros((), dtype)
                    return cc, zero, zero, zero

                c, a, b, u = jax.lax.cond(flag[k], do, skip, c)
                nis, dof, used = nis.at[slot].set(a), dof.at[slot].set(b), used.at[slot].set(u)
        # store the keyframe record (after its updates) and shift the clones
        Ppose = c.P_ll[POSE][:, POSE]
        if cfg.mode == "clone":
            P21 = c.P_lc[POSE, :6]  # live pose × clone A (= keyframe k-1)
        else:  # paper mode: P21 = Φ(t_k, t_k-1) P_k-1 (pure inertial propagation in between)
            P21 = (c.Phi @ c.buf_Pf[jnp.maximum(k - 1, 0)])[POSE][:, POSE]
        c = c._replace(
            buf_p=c.buf_p.at[k].set(c.nav.p), buf_C=c.buf_C.at[k].set(c.nav.C),
            buf_P21=c.buf_P21.at[k].set(jnp.where(k > 0, P21, z6)),
            buf_Pf=c.buf_Pf.at[k].set(c.P_ll),
        )  # fmt: skip
        if cfg.mode == "clone":
            A = c.P_ll[:, POSE]  # new clone A = current pose
            P_lc = jnp.concatenate([A, c.P_lc[:, :6]], axis=1)
            P_cc = jnp.block([[Ppose, c.P_lc[POSE, :6]], [c.P_lc[POSE, :6].T, c.P_cc[:6, :6]]])
            c = c._replace(P_lc=P_lc, P_cc=P_cc)
        fin = jnp.all(jnp.isfinite(c.P_ll)) & jnp.all(jnp.isfinite(c.nav.p))
        return c, (nav_prior, c.nav, c.P_ll, nis, dof, used, fin)

    c, out0 = at_keyframe(c0, jnp.asarray(0))

    def body(c: _Carry, xs: tuple) -> tuple[_Carry, tuple]:
        k, imu_k = xs
        c = propagate(c, imu_k)
        return at_keyframe(c, k)

    _, outs = jax.lax.scan(body, c, (jnp.arange(1, K), imu))
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), out0, outs)
    nav_prior, nav, P, nis, dof, used, fin = outs
    return FilterOutput(nav_prior, nav, P, jnp.diagonal(P, axis1=1, axis2=2), nis, dof, used, fin)
