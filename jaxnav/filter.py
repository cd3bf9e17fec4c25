"""The whole vision-aided filter over a sequence, one compiled ``lax.scan`` (MATH.md §9-10).

Structure: an outer ``lax.scan`` over keyframes; each step propagates the INS and the
covariance over the (fixed) number of IMU steps since the previous keyframe with an inner
``lax.scan``, stores the keyframe record in a fixed-size buffer in the carry, and applies
the triplet updates that the static-shape schedule flags for this keyframe under
``lax.cond`` (the predicates are schedule entries, not batched data, so they stay real
conditionals under ``vmap``).  One update is :func:`jaxnav.update.triplet_update_carry`.

Cross-covariances between the current state and the two stored poses (MATH.md §9.3):

* ``mode="paper"``: 15-state filter; ``P21 = Φ(t2, t1) P11`` and ``P31 = P32 = 0``.
* ``mode="clone"``: stochastic cloning of the poses (δp, φ) of the last two keyframes.  Only
  the live 15×15 block and the live-clone cross terms are propagated (``P_lc ← Φ P_lc``);
  the sequential update is exact.  For loop triplets (``FilterConfig.loop_prior``, MATH.md
  §9.9) the first-pass poses that the schedule's loop triplets use are kept as Schmidt
  anchors with their cross-covariances to the live state and clones (``Carry.P_xa``,
  propagated and updated by every update) and to each other (``P_aa``), made when they leave
  the clone window (:func:`end_keyframe`, :func:`make_anchor`); ``"independent"`` uses the
  stored ``P21`` of the pair with ``P31 = P32 = 0`` instead (MATH.md §9.3, over-confident).

The defaults linearize each update at the Sampson-corrected image points (MATH.md §9.7) in
right-invariant error coordinates (§9.6), re-linearize each feature in the Gauss-Newton
iterations at the iterate without its own influence (docs/consistency.md §9.8), test every
update's joint NIS and inflate the image noise of an update the model cannot explain
(reported in ``FilterOutput.response``), and test its correction against its prior (the
state-space test of MATH.md §9.10, ``FilterOutput.P_inflation``).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.anchors import anchor_slots, keyframe_anchor_slots, no_anchors
from jaxnav.consistency import any_run
from jaxnav.discretize import DiscretizationMethod, resolve_method
from jaxnav.ins import InsCarry, ins_step_accumulate
from jaxnav.linearize import TruthPoints
from jaxnav.program_cache import is_concrete, persistent_jit
from jaxnav.types import (
    Camera,
    FilterConfig,
    FilterInputs,
    FilterNoise,
    FilterOutput,
    FilterSchedule,
    NavState,
    SmootherTape,
)
from jaxnav.update import POSE, Carry, UpdateInfo, triplet_update_carry

__all__ = [
    "TripletUpdate",
    "end_keyframe",
    "make_anchor",
    "propagate_anchors",
    "ring_slots",
    "run_filter",
    "triplet_update",
    "update_checks",
    "validate",
]


class TripletUpdate(NamedTuple):
    """Result of :func:`triplet_update`: the corrected current state, the joint posterior
    ``(27, 27)`` of ``[δx(t3), pose(t2), pose(t1)]`` (coordinates of MATH.md §2.2), the NIS
    and scalar rows of the update at the prior, ``(M,)`` the features that passed the gate,
    and the joint test's response code."""

    nav: NavState
    P: Array
    nis: Array
    dof: Array
    used: Array
    response: Array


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
    ``clone`` mode (MATH.md §9.2-9.7): for timing one update, or for checking it in isolation.

    Args:
        config: filter configuration (method, rows, gate, iterations, linearization point,
            coordinates; ``jacobians_at="truth"`` is not available here).
        camera: :class:`Camera`.  pixel_sigma: image noise, px.
        nav: the current state at t3.  P: ``(27, 27)`` joint prior of
            ``[δx(t3) (15), pose(t2) (6), pose(t1) (6)]`` (pose = δp, φ).
        past_p, past_C: ``(2, 3)`` positions and ``(2, 3, 3)`` ``C_b^n`` at ``(t1, t2)``.
        uv: ``(M, 3, 2)`` pixels in the images at ``(t1, t2, t3)``; mask: ``(M,)`` valid ones.
    """
    if config.jacobians_at == "truth":
        raise ValueError("triplet_update has no reference: use run_filter with FilterInputs.reference")
    dtype = P.dtype
    pad = lambda x: jnp.concatenate([x, jnp.zeros((1, *x.shape[1:]), x.dtype)])  # noqa: E731
    c = Carry(
        nav=nav, P_ll=P[:15, :15], P_lc=P[:15, 15:], P_cc=P[15:, 15:], Phi=jnp.eye(15, dtype=dtype),
        buf_p=pad(past_p), buf_C=pad(past_C), buf_P21=jnp.zeros((3, 6, 6), dtype), buf_Pf=jnp.zeros((3, 15, 6), dtype),
        **no_anchors(dtype),
    )  # fmt: skip
    cfg = dataclasses.replace(config, mode="clone")
    new, info = triplet_update_carry(cfg, camera, pixel_sigma, c, jnp.array([0, 1]), uv, mask, False)
    P_post = jnp.block([[new.P_ll, new.P_lc], [new.P_lc.T, new.P_cc]])
    return TripletUpdate(new.nav, P_post, info.nis, info.dof, info.used, info.response)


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
        ValueError: from :func:`validate` (before anything is compiled); when
            ``config.batch_axis`` names an axis that no enclosing ``jax.vmap`` binds.
    """
    if config.batch_axis is not None:
        try:
            jax.lax.psum(1, config.batch_axis)
        except NameError:
            raise ValueError(
                f"FilterConfig.batch_axis = {config.batch_axis!r}, but run_filter is not called under "
                f"jax.vmap(..., axis_name={config.batch_axis!r}); leave batch_axis None for runs on their own"
            ) from None
    config = validate(inputs, config, noise)
    if config.jacobians_at != "truth":
        inputs = inputs._replace(reference=None)  # not traced (and not needed) otherwise
    return _run_filter(inputs, config, noise)


def validate(inputs: FilterInputs, config: FilterConfig, noise: FilterNoise, *, batched: bool = False) -> FilterConfig:
    """Every check of the filter's inputs, before anything is traced; the config to run.

    Every entry point calls it on what the user gave: :func:`run_filter` per sequence, and
    the batched ones (``jaxnav.batch.run_many``, ``jaxnav.tune.tune``) once on the stacked
    batch (``batched=True``: a leading axis ``B`` on every input leaf, each sequence checked),
    since under their ``vmap``/``lax.map``/``jit`` the values are tracers.  Checked: the
    shapes, that sequential triplets are ``(k-2, k-1, k)``, that loop triplets come with
    ``updates="loop"``/``"both"``, that ``jacobians_at="truth"`` has a reference, that
    ``linearize_at`` holds one finite pose per keyframe, that the
    noise densities are positive and finite (the correlation times positive, ``inf`` for a
    random walk) — each only where the values are concrete.

    Returns ``config`` with ``discretization="auto"`` resolved from the noise
    (:func:`jaxnav.discretize.resolve_method`): the closed form when both correlation times are a
    concrete ``inf`` (random walks; ``jaxnav.tune.NoiseParams`` keeps them out of the traced
    leaves, so this holds under ``jax.grad``), else the series, which is right for any
    ``τ``.  ``"closed_form"`` with a finite correlation time is an error, since the closed
    form assumes random walks.

    Raises:
        ValueError: naming the field and what was expected.
    """
    b = 1 if batched else 0
    sched = inputs.schedule
    K = sched.do_seq.shape[b]
    n = inputs.dts.shape[b]
    lead = "(B, " if batched else "("
    if K < 2 or n % (K - 1):
        raise ValueError(f"dts has {n} steps, which is not a whole number of steps per keyframe interval for K = {K}")
    for name in ("gyro", "accel"):
        shape = getattr(inputs, name).shape
        if shape[b:] != (n, 3):
            raise ValueError(f"inputs.{name} must have shape {lead}{n}, 3) like dts, got {shape}")
    if inputs.P0.shape[b:] != (15, 15):
        raise ValueError(f"inputs.P0 must be {lead}15, 15), got {inputs.P0.shape}")
    if is_concrete(sched.do_seq, sched.seq_idx):
        do, idx = np.asarray(sched.do_seq, dtype=bool), np.asarray(sched.seq_idx)
        for i in range(do.shape[0]) if batched else [None]:
            _check_sequential_triplets(do if i is None else do[i], idx if i is None else idx[i], i)
    _check_loop_triplets(sched, config)
    if config.jacobians_at == "truth" and inputs.reference is None:
        raise ValueError(
            "FilterConfig.jacobians_at='truth' needs FilterInputs.reference (true keyframe poses and noise-free "
            "pixels); jaxnav.episodes.simulated.filter_inputs(..., reference=True) builds it for a simulation"
        )
    lin = inputs.linearize_at
    if lin is not None:
        p_shape, C_shape = tuple(lin.p.shape[b:]), tuple(lin.C.shape[b:])
        if p_shape != (K, 3) or C_shape != (K, 3, 3):
            raise ValueError(f"FilterInputs.linearize_at must hold p {lead}{K}, 3) and C {lead}{K}, 3, 3) (one pose "
                             f"per keyframe), got p {tuple(lin.p.shape)} and C {tuple(lin.C.shape)}")  # fmt: skip
        if is_concrete(lin.p, lin.C) and not (np.all(np.isfinite(lin.p)) and np.all(np.isfinite(lin.C))):
            raise ValueError("FilterInputs.linearize_at holds a non-finite pose")
    _check_noise(noise)
    A = anchor_slots(sched, config, batched=batched)
    if config.smoother_tape and A and config.loop_prior == "full":  # only exact anchors are taped
        _check_tape_size(K, A, int(sched.do_loop.shape[0]) if batched else 1)
    return config.replace(ring_slots=ring_slots(sched, config, batched=batched), anchor_slots=A,
                          discretization=resolve_method(noise.imu, config.discretization))  # fmt: skip


#: the largest smoother tape with anchors :func:`validate` lets a run keep, GiB (environment
#: variable ``JAXNAV_SMOOTHER_TAPE_GIB`` overrides it)
SMOOTHER_TAPE_GIB = 4.0


def _check_tape_size(K: int, A: int, runs: int) -> None:
    """Refuse, before anything is traced, a smoother tape with ``A`` anchors that would not fit:
    ``2 K (27 + 6A)²`` floats per run (the prior and posterior joint covariances of every
    keyframe, :class:`jaxnav.types.SmootherTape`), over :data:`SMOOTHER_TAPE_GIB`."""
    import os

    limit = float(os.environ.get("JAXNAV_SMOOTHER_TAPE_GIB", SMOOTHER_TAPE_GIB))
    gib = runs * 2 * K * (27 + 6 * A) ** 2 * 8 / 2**30
    if gib > limit:
        raise ValueError(
            f"the smoother's tape with loop updates would hold {gib:.1f} GiB ({runs} run(s) x {K} keyframes x the "
            f"joint covariance of 27 + 6 x {A} anchors, twice), over the limit of {limit:g} GiB "
            "(JAXNAV_SMOOTHER_TAPE_GIB): smooth a shorter stretch, or sequential updates only (--updates sequential)"
        )


def ring_slots(sched: FilterSchedule, config: FilterConfig, *, batched: bool = False) -> int | None:
    """The keyframe ring's size for loop triplets (``FilterConfig.ring_slots``), from the schedule.

    Keyframe ``k`` is stored in slot ``k % R``, so a loop triplet ``(i1, i2, k)`` finds its
    records while ``k − i1 < R``: ``R = max(k − i1) + 1`` over the triplets that run, rounded
    up to a multiple of 8 (so that schedules of similar lags share a program), at least 3 (the
    live clones) and at most ``K``.  ``None`` (the run uses ``K``) with ``updates="sequential"``
    (which keeps 3) or a traced schedule.  A given ``config.ring_slots`` is checked against
    the schedule and kept.

    Raises:
        ValueError: ``config.ring_slots`` is smaller than the schedule's longest loop lag needs.
    """
    if config.updates == "sequential" or not is_concrete(sched.do_loop, sched.loop_idx):
        return config.ring_slots
    if config.anchored:  # the loop pairs come from the anchor records: the ring holds the clones only
        return config.ring_slots or 3
    b = 1 if batched else 0
    K = sched.do_loop.shape[b]
    do = np.asarray(sched.do_loop, dtype=bool).reshape(-1, K)
    idx = np.asarray(sched.loop_idx).reshape(-1, K, 2)
    k = np.broadcast_to(np.arange(K), do.shape)
    lag = int(np.max(np.where(do, k - np.min(idx, axis=-1), 0), initial=0))
    need = lag + 1
    if config.ring_slots is not None:
        if config.ring_slots < need:
            s, j = (int(v[0]) for v in np.nonzero(do & (k - np.min(idx, axis=-1) == lag)))
            where = f"schedule.loop_idx[{j}]" if not batched else f"sequence {s}: schedule.loop_idx[{j}]"
            raise ValueError(
                f"FilterConfig.ring_slots = {config.ring_slots} is too small: {where} = {idx[s, j].tolist()} reaches "
                f"{lag} keyframes back, which needs ring_slots >= {need} (or None, derived from the schedule)"
            )
        return config.ring_slots
    return int(min(K, max(3, -(-need // 8) * 8)))


def _check_noise(noise: FilterNoise) -> None:
    """Densities and the image σ positive and finite, correlation times positive (``inf`` allowed)."""
    imu = noise.imu
    fields = [("imu.sigma_a", imu.sigma_a), ("imu.sigma_g", imu.sigma_g), ("imu.sigma_ba", imu.sigma_ba),
              ("imu.sigma_bg", imu.sigma_bg), ("pixel_sigma", noise.pixel_sigma), ("P0_scale", noise.P0_scale),
              ("imu.tau_a", imu.tau_a), ("imu.tau_g", imu.tau_g)]  # fmt: skip
    for name, x in fields:
        if not is_concrete(x):
            continue
        a = np.asarray(x, dtype=float)
        ok = (a > 0) & (np.isfinite(a) | name.startswith("imu.tau"))
        if not np.all(ok):
            what = "positive (inf for a random walk)" if name.startswith("imu.tau") else "positive and finite"
            raise ValueError(f"FilterNoise.{name} = {float(a.reshape(-1)[~ok.reshape(-1)][0])!r}: expected {what}")


def _check_loop_triplets(sched: FilterSchedule, cfg: FilterConfig) -> None:
    """Loop triplets need ``updates="loop"`` or ``"both"``: with ``"sequential"`` only the last
    three keyframes are kept (ring buffer of 3), so a loop pair's poses would not be there.
    Each loop triplet ``(i1, i2, k)`` must use two earlier keyframes, ``0 <= i1, i2 < k``."""
    if not is_concrete(sched.do_loop, sched.loop_idx):
        return
    do, idx = np.asarray(sched.do_loop, dtype=bool), np.asarray(sched.loop_idx)
    K = do.shape[-1]
    do, idx = do.reshape(-1, K), idx.reshape(-1, K, 2)
    kk = np.arange(K)[None, :, None]
    bad = do & np.any((idx < 0) | (idx >= kk), axis=-1)
    if bad.any():
        s, j = (int(v[0]) for v in np.nonzero(bad))
        where = f"schedule.loop_idx[{j}]" if bad.shape[0] == 1 else f"sequence {s}: schedule.loop_idx[{j}]"
        raise ValueError(f"{where} = {idx[s, j].tolist()}: a loop triplet ending at keyframe {j} must use two "
                         f"earlier keyframes (0 <= index < {j})")  # fmt: skip
    if cfg.updates != "sequential" or cfg.method == "ins":  # INS only makes no update, whatever the schedule
        return
    if np.any(do):
        first = int(np.flatnonzero(do.reshape(-1))[0])
        raise ValueError(
            f"schedule.do_loop is set (first at flat index {first}) but FilterConfig.updates = 'sequential', which "
            "keeps no keyframes for loop triplets; use updates='both' (or 'loop'), or clear do_loop"
        )


def _check_sequential_triplets(do: np.ndarray, idx: np.ndarray, seq: int | None) -> None:
    """Sequential triplets must be ``(k-2, k-1, k)`` (the clones and the 3-slot keyframe
    buffer rely on it); ``do (K,)``, ``idx (K, 2)`` of one sequence (``seq``: its batch index)."""
    k = np.flatnonzero(do)
    bad = k[(k < 2) | (idx[k, 0] != k - 2) | (idx[k, 1] != k - 1)]
    if len(bad):
        j = int(bad[0])
        where = f"schedule.seq_idx[{j}]" if seq is None else f"sequence {seq}: schedule.seq_idx[{j}]"
        raise ValueError(
            f"{where} = {idx[j].tolist()}: a sequential triplet ending at keyframe {j} must use "
            f"keyframes ({j - 2}, {j - 1}); put other pairs in the loop part of the schedule"
        )


def _filter_program(inputs: FilterInputs, cfg: FilterConfig, noise: FilterNoise) -> FilterOutput:
    nav0, P0, dts, gyro, accel, g_n, cam, sched, ref, lin_at = inputs
    P0 = P0 * jnp.square(jnp.asarray(noise.P0_scale, dtype=P0.dtype))  # exact for the default 1
    K = sched.do_seq.shape[0]
    L = dts.shape[0] // (K - 1)
    # keyframe records: the last 3 for sequential triplets, else the ring that validate derived
    # from the schedule's loop lags (FilterConfig.ring_slots; all K when it is not known)
    R = min(K, 3) if cfg.updates == "sequential" else min(K, cfg.ring_slots or K)
    # anchors (MATH.md §9.9): the first-pass poses that loop triplets use, A records
    n_anc = (K if cfg.anchor_slots is None else cfg.anchor_slots) if cfg.anchored else 0
    slot_of = keyframe_anchor_slots(sched.do_loop, sched.loop_idx, n_anc) if n_anc else None
    method: DiscretizationMethod = cfg.discretization  # type: ignore[assignment]
    dtype = P0.dtype
    c0 = Carry(
        nav=nav0, P_ll=P0, P_lc=jnp.zeros((15, 12), dtype), P_cc=jnp.zeros((12, 12), dtype),
        Phi=jnp.eye(15, dtype=dtype), buf_p=jnp.zeros((R, 3), dtype), buf_C=jnp.zeros((R, 3, 3), dtype),
        buf_P21=jnp.zeros((R, 6, 6), dtype),
        buf_Pf=jnp.zeros((R, 15, 6), dtype),
        **no_anchors(dtype, n_anc),
    )  # fmt: skip
    imu = (gyro.reshape(K - 1, L, 3), accel.reshape(K - 1, L, 3), dts.reshape(K - 1, L))

    def propagate(c: Carry, xs: tuple[Array, Array, Array]) -> Carry:
        # the inner scan carries only the live state, its covariance and Φ(t_k, t_k-1); the
        # keyframe buffers stay outside it, and the clone cross terms take Φ once at the end
        def step(cc: tuple[InsCarry, Array], x: tuple[Array, Array, Array]) -> tuple[tuple[InsCarry, Array], None]:
            w, f, dt = x
            return ins_step_accumulate(cc[0], cc[1], w, f, dt, noise.imu, g_n, method), None

        (ins, Phi), _ = jax.lax.scan(step, (InsCarry(c.nav, c.P_ll), jnp.eye(15, dtype=dtype)), xs)
        P_ll = 0.5 * (ins.P + ins.P.T)  # ins_step_accumulate leaves the symmetrizing to the interval's end
        return propagate_anchors(c._replace(nav=ins.nav, P_ll=P_ll, P_lc=Phi @ c.P_lc, Phi=Phi), Phi)

    def at_keyframe(c: Carry, k: Array, first: bool = False) -> tuple[Carry, tuple]:
        nav_prior = c.nav
        P_prior = augmented_covariance(c) if cfg.smoother_tape else None
        prior_anchors = (c.P_xa, c.P_aa)  # the joint prior's anchor blocks (the tape's, with anchors)
        M = sched.seq_mask.shape[1]
        none = _no_update(M, dtype)
        infos = {"seq": none, "loop": none}
        # no triplet ends at keyframe 0 (validate refuses one), so its step traces no update:
        # a second traced copy of the update would double the program (issue 15)
        if cfg.method != "ins" and not first:
            # loop update first (it resets the error to the first-pass level), then sequential;
            # with updates="sequential" the loop branch is not traced at all (no loop triplets
            # can run: run_filter refuses a schedule that has them)
            parts = [("seq", sched.do_seq, sched.seq_idx, sched.seq_uv, sched.seq_mask, False)]
            if cfg.updates != "sequential":
                parts.insert(0, ("loop", sched.do_loop, sched.loop_idx, sched.loop_uv, sched.loop_mask, True))
            for name, flag, idx, uvs, mask, loop in parts:
                ref_uv = None if ref is None else (ref.loop_uv if loop else ref.seq_uv)

                def do(cc: Carry, idx=idx, uvs=uvs, mask=mask, loop=loop, ref_uv=ref_uv) -> tuple:
                    truth = lin = None
                    views = jnp.stack([idx[k, 0], idx[k, 1], k])
                    if ref is not None and ref_uv is not None:
                        truth = TruthPoints(ref.p[views], ref.C[views], ref_uv[k])
                    if lin_at is not None:  # the iterated smoother's later passes (loop triplets too)
                        lin = (lin_at.p[views], lin_at.C[views])
                    sig = noise.pixel_sigma
                    anchors = None if slot_of is None or not loop else slot_of[idx[k, ::-1]]  # (t2, t1)
                    return triplet_update_carry(cfg, cam, sig, cc, idx[k], uvs[k], mask[k], loop, k, truth, anchors,
                                                lin)  # fmt: skip

                def skip(cc: Carry) -> tuple:
                    return cc, none

                if cfg.batch_axis is None:
                    c, infos[name] = jax.lax.cond(flag[k], do, skip, c)
                else:  # flags batched under vmap (padded sequences): update where any run has one

                    def do_where(cc: Carry, do=do, skip=skip, f=flag[k]) -> tuple:
                        return jax.tree.map(partial(jnp.where, f), do(cc), skip(cc))

                    c, infos[name] = jax.lax.cond(any_run(cfg, flag[k]), do_where, skip, c)
        # output column 0: sequential, 1: loop
        info = jax.tree.map(lambda a, b: jnp.stack([a, b]), infos["seq"], infos["loop"])
        tape = None
        if P_prior is not None:  # MATH.md §16: clones A (k−1), B (k−2) after the updates, before the shift
            R = c.buf_p.shape[0]
            slots = jnp.stack([(k - 1) % R, (k - 2) % R])
            born = jnp.stack([k >= 1, k >= 2])
            anc: dict = {}
            if slot_of is not None and cfg.loop_prior == "full":  # exact anchors: part of the smoothed chain
                made = jnp.where(k >= 2, slot_of[jnp.maximum(k - 2, 0)], -1)
                anc = {"P_prior_xa": prior_anchors[0], "P_prior_aa": prior_anchors[1], "P_post_xa": c.P_xa,
                       "P_post_aa": c.P_aa, "anc_p": c.anc_p, "anc_C": c.anc_C, "anchor_made": made}  # fmt: skip
            tape = SmootherTape(P_prior, augmented_covariance(c), c.Phi,
                                jnp.where(born[:, None], c.buf_p[slots], 0.0),
                                jnp.where(born[:, None, None], c.buf_C[slots], 0.0), **anc)  # fmt: skip
        c = end_keyframe(cfg, c, k, slot_of, first)
        fin = jnp.all(jnp.isfinite(c.P_ll)) & jnp.all(jnp.isfinite(c.nav.p))
        return c, (nav_prior, c.nav, c.P_ll, info, fin, tape)

    c, out0 = at_keyframe(c0, jnp.asarray(0), first=True)

    def body(c: Carry, xs: tuple) -> tuple[Carry, tuple]:
        k, imu_k = xs
        c = propagate(c, imu_k)
        return at_keyframe(c, k)

    if cfg.checkpoint:
        body = jax.checkpoint(body)
    _, outs = jax.lax.scan(body, c, (jnp.arange(1, K), imu))
    outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), out0, outs)
    nav_prior, nav, P, info, fin, tape = outs
    used = jnp.sum(info.used, axis=-1).astype(dtype)
    P_diag = jnp.diagonal(P, axis1=1, axis2=2)
    return FilterOutput(nav_prior, nav, P, P_diag, info.nis, info.dof, used, info.logdet, info.used, fin,
                        info.response, info.inflation, info.state_stat, info.state_dof, info.P_inflation,
                        info.neg_pivots, tape)  # fmt: skip


def augmented_covariance(c: Carry) -> Array:
    """``(27, 27)`` covariance of ``[live 15, clone A, clone B]`` (clone mode, MATH.md §9.3)."""
    return jnp.block([[c.P_ll, c.P_lc], [c.P_lc.T, c.P_cc]])


def end_keyframe(cfg: FilterConfig, c: Carry, k: Array, slot_of: Array | None, first: bool = False) -> Carry:
    """The bookkeeping at the end of keyframe ``k`` (after its updates, MATH.md §9.3, §9.9): the
    clone leaving the window (keyframe ``k − 2``) becomes an anchor when ``slot_of (K,)``
    (:func:`jaxnav.anchors.keyframe_anchor_slots`) gives it a slot (:func:`make_anchor`); the keyframe
    record of ``k`` is stored in ring slot ``k % R``; in clone mode the clones shift
    (clone A ← the live pose, clone B ← clone A) and the rows of ``P_xa`` with them."""
    R = c.buf_p.shape[0]
    if slot_of is not None and not first:
        c = jax.lax.cond((k >= 2) & (slot_of[jnp.maximum(k - 2, 0)] >= 0),
                         lambda cc: make_anchor(cc, slot_of[k - 2], (k - 2) % R), lambda cc: cc, c)  # fmt: skip
    Ppose = c.P_ll[POSE][:, POSE]
    if cfg.mode == "clone":
        P21 = c.P_lc[POSE, :6]  # live pose × clone A (= keyframe k-1)
    else:  # paper mode: P21 = Φ(t_k, t_k-1) P_k-1 (pure inertial propagation in between)
        P21 = c.Phi[POSE] @ c.buf_Pf[jnp.maximum(k - 1, 0) % R]
    c = c._replace(
        buf_p=c.buf_p.at[k % R].set(c.nav.p), buf_C=c.buf_C.at[k % R].set(c.nav.C),
        buf_P21=c.buf_P21.at[k % R].set(jnp.where(k > 0, P21, jnp.zeros_like(P21))),
        buf_Pf=c.buf_Pf.at[k % R].set(c.P_ll[:, POSE]),
    )  # fmt: skip
    if cfg.mode == "clone":
        live_pose = c.P_ll[:, POSE]  # new clone A = current pose
        P_lc = jnp.concatenate([live_pose, c.P_lc[:, :6]], axis=1)
        P_cc = jnp.block([[Ppose, c.P_lc[POSE, :6]], [c.P_lc[POSE, :6].T, c.P_cc[:6, :6]]])
        c = c._replace(P_lc=P_lc, P_cc=P_cc)
        if c.P_xa.shape[1]:  # the clone rows of P_xa shift with the clones
            c = c._replace(P_xa=jnp.concatenate([c.P_xa[:15], c.P_xa[POSE], c.P_xa[15:21]]))
    return c


def propagate_anchors(c: Carry, Phi: Array) -> Carry:
    """``P_xa ← blkdiag(Φ, I) P_xa`` over a keyframe interval of transition ``Φ (15, 15)``
    (MATH.md §9.9); the clones and anchors are constant in between."""
    if not c.P_xa.shape[1]:
        return c
    return c._replace(P_xa=c.P_xa.at[:15].set(Phi @ c.P_xa[:15]))


def update_checks(out: FilterOutput) -> dict[str, Any]:
    """The per-update consistency checks of one run, summed for ``report.json``: the joint NIS
    test's responses (image noise inflated / update skipped), the state-space test (MATH.md
    §9.10: updates whose prior it inflated, and the statistic per informed dof over every
    update, about 1 for a consistent filter and below 1 for a prior that ignores a positive
    correlation), and the updates whose joint prior had negative pivots (indefinite)."""
    ran = np.asarray(out.dof) > 0
    resp = np.asarray(out.response)[ran]
    stat, dof = np.asarray(out.state_stat)[ran], np.asarray(out.state_dof)[ran]
    return {
        "joint_test_responses": {"inflated": int(np.sum(resp == 1)), "skipped": int(np.sum(resp == 2))},
        "state_test": {"prior_inflated": int(np.sum(np.asarray(out.P_inflation)[ran] > 1.0)),
                       "statistic": float(np.sum(stat)), "informed_dof": float(np.sum(dof))},
        "negative_pivot_updates": int(np.sum(np.asarray(out.neg_pivots)[ran] > 0)),
    }  # fmt: skip


def make_anchor(c: Carry, s: Array, ring: Array) -> Carry:
    """Clone B (the keyframe leaving the clone window, ring slot ``ring``) becomes anchor ``s``
    (MATH.md §9.9): its estimate, ``P_{x,a_s} = P_{x,B}``, ``P_{a_s,a} = P_{B,a}`` and
    ``P_{a_s a_s} = P_BB``.  Called before the clone shift, so ``x = [live, clone A, clone B]``
    here; the shift that follows moves the rows of ``P_xa`` (and so the new column) with the
    clones.  Whatever slot ``s`` held before is overwritten (no later triplet needs it:
    :func:`jaxnav.anchors.anchor_slots`)."""
    row = jax.lax.dynamic_update_slice_in_dim(c.P_xa[21:27], c.P_cc[6:12, 6:12], 6 * s, axis=1)  # (6, 6 A)
    P_aa = jax.lax.dynamic_update_slice_in_dim(c.P_aa, row, 6 * s, axis=0)
    P_aa = jax.lax.dynamic_update_slice_in_dim(P_aa, row.T, 6 * s, axis=1)
    P_xB = jnp.concatenate([c.P_lc[:, 6:12], c.P_cc[0:6, 6:12], c.P_cc[6:12, 6:12]])  # (27, 6)
    P_xa = jax.lax.dynamic_update_slice_in_dim(c.P_xa, P_xB, 6 * s, axis=1)
    return c._replace(anc_p=c.anc_p.at[s].set(c.buf_p[ring]), anc_C=c.anc_C.at[s].set(c.buf_C[ring]), P_xa=P_xa,
                      P_aa=P_aa)  # fmt: skip


#: the filter's program: ``jax.jit`` of :func:`_filter_program`, traced once per config and
#: shapes across processes where a compilation cache is configured (:mod:`jaxnav.program_cache`)
_run_filter = persistent_jit(_filter_program, static_argnames=("cfg",), name="jaxnav.filter.run_filter")


def _no_update(M: int, dtype: jnp.dtype) -> UpdateInfo:
    """The :class:`~jaxnav.update.UpdateInfo` of an update that did not run."""
    zero = jnp.zeros((), dtype)
    one, none = jnp.ones((), dtype), jnp.zeros((), jnp.int32)
    return UpdateInfo(zero, zero, zero, jnp.zeros(M, dtype=bool), none, one, zero, zero, one, none)
