"""One triplet update of the filter, in named steps (MATH.md §9).

A triplet ``(t1, t2, t3)`` with ``t3`` the current keyframe is fused in six steps:

1. **joint prior** (:func:`joint_prior`): the covariance of the joint error state
   ``[δx(t3) (15), (live clones 12), pose(t2) (6), pose(t1) (6)]`` from the carry (clone
   cross terms; for a loop update the anchors' exact cross-covariances, MATH.md §9.9, or
   stored records with ``P31 = P32 = 0``, §9.3); its square root counts negative pivots;
2. **coordinates** (:func:`invariant_map`): with ``FilterConfig.coordinates="invariant"`` the
   joint prior is moved to right-invariant error coordinates ``δx′ = T δx``, ``T = I + N``
   (MATH.md §9.6), in which the unobservable global translation and yaw are constant
   directions;
3. **linearize** (:func:`jaxnav.linearize.linearize_features`, in its own module): residual
   ``r``, Jacobians and effective noise
   ``D R_y Dᵀ`` of every feature at the image points' linearization point: the measured
   pixels, their Sampson correction (Gauss-Helmert, MATH.md §9.7; default) or, for the
   simulation reference, the true states and pixels;
4. **solve** (:func:`jaxnav.gauss_newton.solve`): the structured information-form update
   (:func:`jaxnav.iekf.information_sums`, :func:`~jaxnav.iekf.information_posterior`) with
   the per-feature χ² gate, iterated Gauss-Newton from the prior;
5. **consensus, joint test and state test** (:func:`jaxnav.gauss_newton.solve`;
   :func:`jaxnav.consistency.joint_test`, :func:`jaxnav.consistency.state_test`): data
   snooping (one worst feature per round, leave-one-out NIS), then a joint NIS test of the
   whole update against ``χ²(dof)`` with a defined, reported response
   (:data:`jaxnav.consistency.RESPONSES`): inflate the image noise or skip the update; then
   the state-space test of the correction against ``P⁻ − P⁺`` (MATH.md §9.10), whose
   response inflates the prior;
6. **inject** (:func:`inject_joint`): apply the correction to the live state and the poses
   (the invariant retraction ``p ← Exp(φ) p + δp′`` in invariant coordinates), bring the
   posterior back to the coordinates of MATH.md §2.2 with ``T`` at the posterior estimates,
   and carry the anchors' cross-covariances through the update (:func:`jaxnav.anchors.cross_update`).

Everything is a pure function of arrays; :func:`triplet_update_carry` is what
:func:`jaxnav.filter.run_filter` calls under ``lax.cond``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.anchors import anchor_block, anchor_columns_invariant, cross_update
from jaxnav.consistency import (
    JointTest,
    joint_test,
    state_test,
)
from jaxnav.gauss_newton import solve
from jaxnav.iekf import (
    Spans,
    effective_noise,
    prior_sqrt_checked,
)
from jaxnav.linearize import (
    Features,
    TruthPoints,
    linearize_features,
    pose_offset,
    residual_rows,
    retract_pose,
    second_order_noise,
    state_second_order_noise,
)
from jaxnav.rotations import skew, so3_exp, so3_right_jacobian
from jaxnav.smallmat import gemm_nt
from jaxnav.types import Camera, FilterConfig, NavState

POSE = np.array([0, 1, 2, 6, 7, 8])  # δp and φ columns of the 15-state


class Carry(NamedTuple):
    """The filter's state between keyframes (the ``lax.scan`` carry).

    Keyframe records live in ``R`` ring slots, keyframe ``k`` in slot ``k % R``: 3 for
    sequential triplets ``(k−2, k−1, k)``, with loop updates ``FilterConfig.ring_slots``
    (derived from the schedule's longest loop lag by :func:`jaxnav.filter.ring_slots`).  A
    small carry also keeps the memory of ``jax.grad``, which saves the carry of every
    checkpointed interval.
    """

    nav: NavState
    P_ll: Array  # (15, 15) live error covariance
    P_lc: Array  # (15, 12): live × [clone A (k-1), clone B (k-2)]
    P_cc: Array  # (12, 12)
    Phi: Array  # (15, 15) transition since the previous keyframe (paper mode)
    buf_p: Array  # (R, 3) keyframe positions (clone corrections applied in clone mode)
    buf_C: Array  # (R, 3, 3)
    buf_P21: Array  # (R, 6, 6) pose cross-covariance of keyframe k with k-1
    buf_Pf: Array  # (R, 15, 6) pose columns P[:, pose] of each keyframe's covariance
    anc_p: Array  # (A, 3) anchor positions (MATH.md §9.9; A = 0 without anchors)
    anc_C: Array  # (A, 3, 3) anchor C_b^n
    P_xa: Array  # (27, 6 A): [live 15, clone A, clone B] × anchors (δp, φ)
    P_aa: Array  # (6 A, 6 A) anchor × anchor


class UpdateInfo(NamedTuple):
    """What one triplet update reports: the NIS of the update at the prior over the accepted
    features, its scalar rows, ``log det S``, the accepted features ``(M,)``, the joint-test
    response code (:data:`jaxnav.consistency.RESPONSES`) and the image-noise inflation factor applied (1 when
    none); the state-space statistic and its informed dof (:func:`~jaxnav.iekf.state_statistic`),
    the prior-covariance inflation its test applied (1 when none), and the joint prior's
    negative pivots (:func:`~jaxnav.iekf.prior_sqrt_checked`)."""

    nis: Array
    dof: Array
    logdet: Array
    used: Array
    response: Array
    inflation: Array
    state_stat: Array
    state_dof: Array
    P_inflation: Array
    neg_pivots: Array


# ---- joint state, coordinates and injection --------------------------------------------------------


def anchor_rows(c: Carry, anchors: Array) -> Array:
    """``(12, 6 A)``: the rows of ``P_aa`` of the anchor pair ``anchors = (a2, a1)``."""
    return jnp.concatenate([anchor_block(c.P_aa, anchors[0], 0), anchor_block(c.P_aa, anchors[1], 0)])


def joint_prior(cfg: FilterConfig, c: Carry, i1: Array, i2: Array, loop: bool, anchors: Array | None = None) -> Array:
    """Covariance of the joint error state (MATH.md §9.2-9.3, §9.9), in the coordinates of §2.2.

    Sequential updates in clone mode: ``[δx(t3), clone k−1 = pose(t2), clone k−2 = pose(t1)]``
    (27) from the clone cross terms.  A loop update with anchors (``anchors = (a2, a1)``,
    the anchor slots of ``(t2, t1)``, MATH.md §9.9): ``[δx(t3), clone k−1, clone k−2,
    pose(t2), pose(t1)]`` (39) with the exact cross-covariances ``P_xu`` and ``P_uu``.
    Otherwise the stored records of ``(t1, t2)`` with ``P31 = P32 = 0``; a loop update in
    clone mode also carries the live clones, the old poses uncorrelated with the rest
    (``loop_prior="independent"``: blocks of different times, which can make the joint prior
    indefinite).  ``i1``, ``i2`` are ring slots.
    """
    live = jnp.block([[c.P_ll, c.P_lc], [c.P_lc.T, c.P_cc]])
    if cfg.mode == "clone" and not loop:
        return live
    if anchors is not None:
        P_xu = jnp.concatenate([anchor_block(c.P_xa, anchors[0], 1), anchor_block(c.P_xa, anchors[1], 1)], axis=1)
        rows = anchor_rows(c, anchors)
        P_uu = jnp.concatenate([anchor_block(rows, anchors[0], 1), anchor_block(rows, anchors[1], 1)], axis=1)
        return jnp.block([[live, P_xu], [P_xu.T, P_uu]])
    P22 = c.buf_Pf[i2][POSE]
    P11 = c.buf_Pf[i1][POSE]
    P21 = c.buf_P21[i2]
    Pold = jnp.block([[P22, P21], [P21.T, P11]])
    if cfg.mode == "clone" and loop:
        return jax.scipy.linalg.block_diag(live, Pold)
    return jax.scipy.linalg.block_diag(c.P_ll, Pold)


def invariant_map(n: int, pose_positions: list[tuple[int, Array]], v: Array) -> Array:
    """``N (n, n)`` of the right-invariant coordinates ``δx′ = (I + N) δx`` (MATH.md §9.6).

    ``pose_positions``: ``(offset, p̂)`` of each pose block ``(δp, φ)`` in the joint state
    (the live 15-state has its ``δp`` at 0 and ``φ`` at 6, a pose block ``(δp, φ)`` at
    ``offset, offset + 3``); ``v`` the live velocity estimate.  ``N`` holds ``[p̂]×`` in each
    ``(δp, φ)`` block and ``[v̂]×`` in ``(δv, φ)``; ``N² = 0``, so ``(I + N)⁻¹ = I − N``.
    """
    N = jnp.zeros((n, n), dtype=v.dtype)
    for off, p in pose_positions:
        phi = 6 if off == 0 else off + 3
        N = N.at[off : off + 3, phi : phi + 3].set(skew(p))
    return N.at[3:6, 6:9].set(skew(v))


def _pose_offsets(o: int, with_clones: bool) -> list[int]:
    """Offsets of the pose blocks in the joint state: live, [clone k−1, clone k−2], t2, t1."""
    return [0, *([15, 21] if with_clones else []), o, o + 6]


def inject_live(nav: NavState, dx: Array, invariant: bool) -> NavState:
    """Apply the live 15-state correction (MATH.md §2.3, or the invariant retraction of §9.6:
    ``p ← Exp(φ) p + δp′``, ``v ← Exp(φ) v + δv′``); biases are additive in both."""
    R = so3_exp(dx[6:9])
    if invariant:
        return NavState(R @ nav.p + dx[0:3], R @ nav.v + dx[3:6], R @ nav.C, nav.ba + dx[9:12], nav.bg + dx[12:15])
    return NavState(nav.p + dx[0:3], nav.v + dx[3:6], R @ nav.C, nav.ba + dx[9:12], nav.bg + dx[12:15])


# ---- the update --------------------------------------------------------------------------------------


def joint_spans(o: int) -> tuple[tuple[int, int], ...]:
    """The columns of the joint error state that a feature's Jacobian can be nonzero in
    (:func:`joint_jacobian`): the live ``δp`` and ``φ``, pose(t2) and pose(t1) at offset ``o``
    (``jaxnav.iekf.select``)."""
    return ((0, 3), (6, 9), (o, o + 12))


def joint_jacobian(feats: Features, o: int, invariant: bool, chart: tuple[Array, Array] | None = None) -> Array:
    """``H (M, rows, 18)``: the Jacobian of one triplet's :class:`Features` in the columns
    :func:`joint_spans` of the joint error state ``[δx(t3) (15), (live clones, o − 15),
    pose(t2) (6), pose(t1) (6)]`` (the live velocity, biases and clones do not enter a
    residual).  In invariant coordinates ``H′ = H T⁻¹``, i.e. ``H′_φ = H_φ − H_p [p]×`` per
    pose at the positions ``H`` was evaluated at (MATH.md §9.6, step 2): it annihilates the
    constant directions of a global translation and a global rotation.

    ``chart = (p_chart (M, 3, 3), J_l (M, 3, 3, 3))``: the Jacobian in the prior's (global)
    chart at a Gauss-Newton iterate ``δ_j``, ``(H_φ − H_p [Exp(φ_j) p̂]×) J_l(φ_j)`` per view
    (``H_φ J_l(φ_j)`` in standard coordinates), with ``p_chart = Exp(φ_j) p̂`` and ``J_l`` the
    left Jacobian of SO(3) at ``φ_j`` (:func:`gn_chart`); ``None``: the local chart at the
    linearization point."""
    Hp = feats.Hp  # (M, rows, 3 views, 6)
    if chart is not None:
        pc, Jl = chart
        Hphi = Hp[..., 3:] - jnp.cross(Hp[..., :3], pc[:, None, :, :]) if invariant else Hp[..., 3:]
        Hphi = jnp.einsum("mrvi,mvij->mrvj", Hphi, Jl)
        Hp = jnp.concatenate([Hp[..., :3], Hphi], axis=-1)
    elif invariant:  # p_lin (3, 3) shared, or (M, 3, 3) one linearization point per feature
        pl = feats.p_lin if feats.p_lin.ndim == 3 else jnp.broadcast_to(feats.p_lin, (Hp.shape[0], 3, 3))
        # a row vector times [p]× is a cross product: h [p]× = h × p
        Hphi = Hp[..., 3:] - jnp.cross(Hp[..., :3], pl[:, None, :, :])
        Hp = jnp.concatenate([Hp[..., :3], Hphi], axis=-1)
    return jnp.concatenate([Hp[:, :, 2], Hp[:, :, 1], Hp[:, :, 0]], axis=-1)


def gn_chart(p0: Array, dphi: Array) -> tuple[Array, Array]:
    """``(p_chart (M, 3, 3), J_l (M, 3, 3, 3))`` of :func:`joint_jacobian`'s global chart for
    the prior positions ``p0 (3, 3)`` (views t1, t2, t3) and each feature's attitude
    corrections ``dphi (M, 3, 3)``: ``Exp(φ_j) p̂`` and ``J_l(φ_j) = J_r(−φ_j)``."""
    R = jax.vmap(jax.vmap(so3_exp))(dphi)
    return jnp.einsum("mvij,vj->mvi", R, p0), jax.vmap(jax.vmap(so3_right_jacobian))(-dphi)


class Layout(NamedTuple):
    """Where things are in one update's joint error state (static offsets, traced ring slots):
    ``o`` the offset of pose(t2) (15, or 27 when the live clones ride along: a loop update in
    clone mode), ``n = o + 12`` its size, the ring slots ``i1``, ``i2`` of the triplet's past
    keyframes and ``sa``, ``sb`` of the live clones (keyframes ``k − 1``, ``k − 2``);
    ``anchors = (a2, a1)`` the anchor slots of ``(t2, t1)`` for a loop update with anchors."""

    o: int
    n: int
    with_clones: bool
    i1: Array
    i2: Array
    sa: Array | int
    sb: Array | int
    anchors: Array | None = None

    @property
    def offsets(self) -> list[int]:
        """Offsets of the pose blocks: live, [clone k−1, clone k−2], t2, t1."""
        return _pose_offsets(self.o, self.with_clones)


def triplet_update_carry(
    cfg: FilterConfig,
    cam: Camera,
    pixel_sigma: Array,
    c: Carry,
    idx: Array,
    uv: Array,
    mask: Array,
    loop: bool,
    k: Array | int = 2,
    truth: TruthPoints | None = None,
    anchors: Array | None = None,
    lin: tuple[Array, Array] | None = None,
) -> tuple[Carry, UpdateInfo]:
    """One triplet update of the current state (keyframe ``k``) with past keyframes
    ``idx = (i1, i2)``; ``uv (M, 3, 2)`` the triplet's pixels, ``mask (M,)`` the valid features;
    ``anchors = (a2, a1)``: the anchor slots of ``(t2, t1)`` for a loop update with anchors
    (``cfg.anchored``, MATH.md §9.9; their estimates and covariances come from the anchor
    records, not the ring); ``lin = (p (3, 3), C (3, 3, 3))``: the IMU poses of views
    ``(t1, t2, t3)`` at which the first Gauss-Newton step linearizes (and gates) instead of
    the prior (:class:`jaxnav.types.LinearizationPoses`, the iterated smoother).

    The steps of the module docstring in order: :func:`joint_prior` (and :func:`invariant_map`),
    the linearization (:func:`jaxnav.linearize.linearize_features`), :func:`solve`,
    :func:`joint_test`, :func:`state_test` and :func:`inject_joint`.  With ``cfg.iterations > 1`` this is the
    iterated (Gauss-Newton) form of the implicit update: iterate ``j`` re-linearizes ``h``
    at ``x̂ ⊕ δ_j`` and solves with the pseudo-measurement ``z_j = −h(x̂ ⊕ δ_j) + H_j δ_j``
    (``H_j`` in the prior's chart, ``cfg.gn_chart``) against the same prior; the gate and
    the reported NIS are those of the first
    linearization (at the prior), the covariance that of the last.  The NIS, the gate and
    ``log det S`` do not depend on the error coordinates (``T`` has unit determinant and
    ``H T⁻¹ · T P Tᵀ · T⁻ᵀ Hᵀ = H P Hᵀ``).

    With anchors (``c.P_xa`` non-empty) every update also carries the cross-covariance of the
    joint state with every anchor, ``P_ja`` (``[P_xa; P_ua]``), through it: the posterior
    cross-covariance of the active state ``x`` is ``(I − K H) P_ja = (I − P⁺ A) P_ja`` for
    Schmidt's update and the optimal one alike; ``loop_prior="full"`` also corrects the
    anchors (:func:`inject_joint`).
    """
    slots = c.buf_p.shape[0]  # keyframe k is stored in slot k % slots
    with_clones = cfg.mode == "clone" and loop
    o = 27 if with_clones else 15
    use_anchors = loop and anchors is not None
    # live clones' slots: used by a loop update in clone mode
    lay = Layout(o, o + 12, with_clones, idx[0] % slots, idx[1] % slots, (k - 1) % slots, (k - 2) % slots,
                 anchors if use_anchors else None)  # fmt: skip
    i1, i2, n = lay.i1, lay.i2, lay.n
    y = jnp.stack([(uv[..., 0] - cam.cx) / cam.fx, (uv[..., 1] - cam.cy) / cam.fy], axis=-1)
    y = jnp.where(mask[:, None, None], y, 0.0)
    if use_anchors:
        assert anchors is not None
        (p1, C1), (p2, C2) = (c.anc_p[anchors[1]], c.anc_C[anchors[1]]), (c.anc_p[anchors[0]], c.anc_C[anchors[0]])
    else:
        (p1, C1), (p2, C2) = (c.buf_p[i1], c.buf_C[i1]), (c.buf_p[i2], c.buf_C[i2])
    p0 = jnp.stack([p1, p2, c.nav.p])
    C0 = jnp.stack([C1, C2, c.nav.C])
    sig = jnp.stack([pixel_sigma / cam.fx, pixel_sigma / cam.fy] * 3)
    invariant = cfg.coordinates == "invariant"
    prior_positions = [c.nav.p, *([c.buf_p[lay.sa], c.buf_p[lay.sb]] if with_clones else []), p2, p1]
    loo_points = cfg.mean_jacobian == "leave_one_out" and truth is None
    global_chart = cfg.gn_chart == "global" and truth is None

    # 1-2. joint prior, in invariant coordinates on request; the cross-covariance of the joint
    # state with every anchor (n, 6 A), when there are anchors
    P = joint_prior(cfg, c, i1, i2, loop, lay.anchors)
    has_cross = c.P_xa.shape[1] > 0 and cfg.mode == "clone"
    cross = None
    if has_cross and not loop:
        cross = c.P_xa
    elif has_cross and anchors is not None:
        cross = jnp.concatenate([c.P_xa, anchor_rows(c, anchors)])
    if invariant:
        T = jnp.eye(n, dtype=P.dtype) + invariant_map(n, list(zip(lay.offsets, prior_positions, strict=True)), c.nav.v)
        P = gemm_nt(gemm_nt(T, P), T)  # T P Tᵀ (P symmetric)
        if cross is not None:
            cross = T @ cross
            if cfg.loop_prior == "full":  # the anchors are corrected: their blocks in invariant coordinates too
                cross = anchor_columns_invariant(cross, c.anc_p)

    # 3. linearization of every feature at its own joint correction dd (M, n) (views t1, t2,
    # t3 <- blocks t1, t2, live); dd = 0 is the prior
    def view_blocks(d: Array) -> tuple[Array, Array]:
        """The ``(δp, φ)`` of views t1, t2, t3 in the joint correction ``d (..., n)``."""
        dp = jnp.stack([d[..., o + 6 : o + 9], d[..., o : o + 3], d[..., 0:3]], axis=-2)
        dphi = jnp.stack([d[..., o + 9 : o + 12], d[..., o + 3 : o + 6], d[..., 6:9]], axis=-2)
        return dp, dphi

    def poses(d: Array) -> tuple[Array, Array]:
        dp, dphi = view_blocks(d)
        return jax.vmap(partial(retract_pose, invariant=invariant))(p0, C0, dp, dphi)

    # the Gaussian second-order filter's state term ½ tr(A P A P) (cfg.state_second_order):
    # the Hessians A at the prior's poses and Sampson points, once per update; every
    # Gauss-Newton step adds the same term (the prior is the same in each)
    R_state = None
    if loop if cfg.state_second_order == "loop" else bool(cfg.state_second_order):
        sel = jnp.concatenate([jnp.arange(o + 6, o + 12), jnp.arange(o, o + 6), jnp.asarray(POSE)])  # views' poses
        pos0, rot0 = poses(jnp.zeros(n, P.dtype))
        y_prior = linearize_features(cfg, cam, sig, pos0, rot0, y, mask, truth).y_lin
        R_state = state_second_order_noise(cfg, cam, pos0, rot0, y_prior, P[sel][:, sel], invariant)

    def linearize(dd: Array) -> tuple[Array, Array, Array]:
        """``(r, H, R)`` of every feature at its row of ``dd (M, n)``."""

        def at(d: Array, yy: Array, m: Array, t: TruthPoints | None) -> tuple[Features, Array]:
            """Features ``yy (k, 3, 2)`` linearized at the joint correction ``d (n,)``."""
            positions, rotations = poses(d)
            f = linearize_features(cfg, cam, sig, positions, rotations, yy, m, t)
            R = effective_noise(f.D, sig)
            if cfg.uses_second_order_noise:
                R = R + second_order_noise(cfg, cam, positions, rotations, f, sig)
            return f, R

        if loo_points:  # one linearization point per feature (truth is None here)

            def single(d: Array, yy: Array, m: Array) -> tuple[Features, Array]:
                f, R = at(d, yy[None], m[None], None)
                return f._replace(**{k: v[0] for k, v in f._asdict().items() if k != "p_lin"}), R[0]

            feats, R = jax.vmap(single)(dd, y, mask)
        else:  # every feature at the same point: one set of poses (and tensor) for all
            feats, R = at(dd[0], y, mask, truth)
        if R_state is not None:
            R = R + R_state
        R = jnp.where(mask[:, None, None], R, jnp.eye(R.shape[-1], dtype=R.dtype))
        chart = gn_chart(p0, view_blocks(dd)[1]) if global_chart else None
        return feats.r, joint_jacobian(feats, o, invariant, chart), R

    # 4-5a. the iterated solve and the consensus rounds; 5b. the joint test; 5c. the state test
    start = None
    if lin is not None:  # the joint correction that moves the views' poses to the given ones
        dp, dphi = jax.vmap(partial(pose_offset, invariant=invariant))(p0, C0, lin[0], lin[1])
        start = jnp.zeros(n, P.dtype)
        for (a, b), view in (((o + 6, o + 9), 0), ((o, o + 3), 1), ((0, 6), 2)):  # (δp, φ) columns, view_blocks
            start = start.at[a : a + 3].set(dp[view]).at[b : b + 3].set(dphi[view])
    sqrtP, neg = prior_sqrt_checked(P)  # every solve and re-solve updates from this prior: one square root
    L = solve(cfg, P, linearize, mask, loo_points, joint_spans(o), sqrtP, start)
    test = joint_test(cfg, P, L, mask, joint_spans(o), sqrtP)
    x_dim = 27 if cfg.mode == "clone" else 15
    test = state_test(cfg, P, test, joint_spans(o), sqrtP, x_dim)
    if cross is not None:  # the x rows of the prior inflated by the state test: √λ
        cross = cross.at[:x_dim].multiply(jnp.sqrt(test.P_inflation))
    # 6. inject into the live state and the poses, and return to the coordinates of §2.2
    new = inject_joint(cfg, c, lay, test, loop, invariant, cross, joint_spans(o))
    rows = residual_rows(cfg)
    info = UpdateInfo(L.nis, (rows * jnp.sum(L.used)).astype(L.nis.dtype), L.logdet, L.used, test.response,
                      test.inflation, test.state_stat, test.state_dof, test.P_inflation, neg)  # fmt: skip
    return new, info


def inject_joint(
    cfg: FilterConfig,
    c: Carry,
    lay: Layout,
    test: JointTest,
    loop: bool,
    invariant: bool,
    cross: Array | None = None,
    spans: Spans = None,
) -> Carry:
    """Step 6: apply the correction ``test.dx (n,)`` to the live state and the triplet's poses
    (the invariant retraction ``p ← Exp(φ) p + δp′`` in invariant coordinates, MATH.md §9.6),
    bring the posterior back to the coordinates of §2.2 with ``T`` at the posterior estimates,
    and keep the clone bookkeeping: a sequential update in clone mode corrects the stored
    poses of ``t1``, ``t2`` and keeps their joint covariance; a loop update in clone mode
    corrects the live clones and drops the old poses' part (anchors, or the stored records,
    stay as they are: Schmidt's update, MATH.md §9.9).  A skipped update returns ``c``
    unchanged.

    ``cross (n, 6 A)``: the prior cross-covariance of the joint state (coordinates of the
    update) with every anchor.  The active state's posterior cross-covariance is
    ``T⁺⁻¹ (I − P⁺ A) cross`` (``A`` the information of ``test.info`` in the columns
    ``spans``); with ``loop_prior="full"`` every anchor is corrected too, by the regression
    ``δa = crossᵀ (b − A δ)`` on the same linear problem, and
    ``P_aa ← P_aa − crossᵀ A (I − P⁺ A) cross`` (the optimal update of the whole state)."""
    o, n, dx, P_post = lay.o, lay.n, test.dx, test.P
    i1, i2, sa, sb = lay.i1, lay.i2, lay.sa, lay.sb
    nav = inject_live(c.nav, dx[:15], invariant)
    if lay.anchors is not None:  # the anchors' estimates (only T⁺'s anchor rows, discarded, use them)
        old = ((c.anc_p[lay.anchors[0]], c.anc_C[lay.anchors[0]]), (c.anc_p[lay.anchors[1]], c.anc_C[lay.anchors[1]]))
    else:
        old = ((c.buf_p[i2], c.buf_C[i2]), (c.buf_p[i1], c.buf_C[i1]))
    pose_p = []
    for off, (p, C) in ((o, old[0]), (o + 6, old[1])):
        pose_p.append(retract_pose(p, C, dx[off : off + 3], dx[off + 3 : off + 6], invariant))
    for off, slot in ((15, sa), (21, sb)) if lay.with_clones else ():
        pose_p.append(retract_pose(c.buf_p[slot], c.buf_C[slot], dx[off : off + 3], dx[off + 3 : off + 6], invariant))
    Ti = None
    if invariant:
        post_positions = [nav.p, *([pose_p[2][0], pose_p[3][0]] if lay.with_clones else []), pose_p[0][0], pose_p[1][0]]
        post = list(zip(lay.offsets, post_positions, strict=True))
        Ti = jnp.eye(n, dtype=P_post.dtype) - invariant_map(n, post, nav.v)
        P_post = gemm_nt(gemm_nt(Ti, P_post), Ti)  # symmetrized below
    P_post = 0.5 * (P_post + P_post.T)
    new = c._replace(nav=nav, P_ll=P_post[:15, :15])
    if cfg.mode == "clone" and not loop:
        (p2, C2), (p1, C1) = pose_p[0], pose_p[1]
        new = new._replace(
            P_lc=P_post[:15, 15:], P_cc=P_post[15:, 15:],
            buf_p=c.buf_p.at[i2].set(p2).at[i1].set(p1), buf_C=c.buf_C.at[i2].set(C2).at[i1].set(C1),
        )  # fmt: skip
    elif lay.with_clones:
        (pa, Ca), (pb, Cb) = pose_p[2], pose_p[3]
        new = new._replace(
            P_lc=P_post[:15, 15:27], P_cc=P_post[15:27, 15:27],
            buf_p=c.buf_p.at[sa].set(pa).at[sb].set(pb), buf_C=c.buf_C.at[sa].set(Ca).at[sb].set(Cb),
        )  # fmt: skip
    if cross is not None:
        G_cross, da, dP_aa = cross_update(test.P, test.info, cross, dx, spans)
        P_xa = G_cross[:27] if Ti is None else Ti[:27, :27] @ G_cross[:27]
        new = new._replace(P_xa=P_xa)
        if cfg.loop_prior == "full":
            da = da.reshape(-1, 6)  # (A, 6), in the coordinates of the update
            anc_p, anc_C = jax.vmap(partial(retract_pose, invariant=invariant))(c.anc_p, c.anc_C, da[:, :3], da[:, 3:])
            if invariant:  # T_a P_aa T_aᵀ at the prior anchors, back with T_a⁻¹ at the corrected ones
                to = anchor_columns_invariant(anchor_columns_invariant(c.P_aa, c.anc_p).T, c.anc_p)
                P_aa = anchor_columns_invariant(anchor_columns_invariant(to - dP_aa, anc_p, True).T, anc_p, True)
                P_xa = anchor_columns_invariant(P_xa, anc_p, True)
            else:
                P_aa = c.P_aa - dP_aa
            new = new._replace(P_aa=0.5 * (P_aa + P_aa.T), anc_p=anc_p, anc_C=anc_C, P_xa=P_xa)
    if cfg.joint_gate_probability is not None and cfg.on_inconsistent == "skip":
        new = jax.tree.map(lambda a, b: jnp.where(test.apply, a, b), new, c)
    return new
