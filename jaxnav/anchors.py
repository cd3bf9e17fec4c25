"""Schmidt "consider" anchors of loop updates, the parts that are plain array functions
(MATH.md §9.9): which keyframes become anchors and in which slot, the anchor blocks of the
covariances, the anchors' right-invariant coordinates, and what a linear update does to the
states outside its joint state.  The carry's bookkeeping that uses them is in
:mod:`jaxnav.filter` (``make_anchor``, ``propagate_anchors``, ``end_keyframe``) and
:mod:`jaxnav.update` (the joint prior and ``inject_joint``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.iekf import Information, Spans, select
from jaxnav.program_cache import is_concrete
from jaxnav.types import FilterConfig, FilterSchedule


def no_anchors(dtype: jnp.dtype, A: int = 0) -> dict[str, Array]:
    """The anchor fields of a :class:`Carry` with ``A`` empty anchor slots (keyword arguments)."""
    return {"anc_p": jnp.zeros((A, 3), dtype), "anc_C": jnp.broadcast_to(jnp.eye(3, dtype=dtype), (A, 3, 3)),
            "P_xa": jnp.zeros((27, 6 * A), dtype), "P_aa": jnp.zeros((6 * A, 6 * A), dtype)}  # fmt: skip


def anchor_block(X: Array, a: Array, axis: int) -> Array:
    """The 6 rows (``axis=0``) or columns (``axis=1``) of anchor slot ``a`` in ``X``."""
    return jax.lax.dynamic_slice_in_dim(X, 6 * a, 6, axis=axis)


def keyframe_anchor_slots(do_loop: Array, loop_idx: Array, A: int) -> Array:
    """``(K,)`` int: the anchor slot of each keyframe (MATH.md §9.9), ``−1`` for a keyframe no
    loop triplet uses.  The keyframes that ``do_loop (K,)``'s triplets ``loop_idx (K, 2)`` use
    are numbered in time order and keyframe number ``r`` gets slot ``r % A`` (a ring of ``A``
    anchors; :func:`anchor_slots` makes ``A`` large enough that no anchor is overwritten while
    a later triplet needs it).  Pure JAX (traced and batched schedules alike)."""
    K = do_loop.shape[0]
    use = do_loop.astype(jnp.int32)
    needed = jnp.zeros(K, jnp.int32).at[loop_idx[:, 0]].max(use).at[loop_idx[:, 1]].max(use)
    rank = jnp.cumsum(needed) - 1
    return jnp.where(needed > 0, rank % A, -1).astype(jnp.int32)


def anchor_slots(sched: FilterSchedule, config: FilterConfig, *, batched: bool = False) -> int | None:
    """The number of anchor records (``FilterConfig.anchor_slots``) from the schedule.

    An anchor is made when its keyframe ``i`` leaves the clone window (at keyframe ``i + 2``,
    after that keyframe's updates).  A loop triplet ``(i1, i2, j)`` needs its two anchors
    still in the ring at ``j``: with the anchors numbered in time order (ranks), ``A`` must
    exceed the rank of the newest anchor made before ``j`` minus the rank of ``min(i1, i2)``.
    Rounded up to a multiple of 8 (fewer programs).  ``0`` when the run keeps no anchors
    (``not config.anchored``); ``K`` for a traced schedule.  A given ``config.anchor_slots``
    is checked against the schedule and kept.

    Raises:
        ValueError: a loop triplet uses a keyframe still in the clone window (``j − i < 3``),
            or ``config.anchor_slots`` is too small for the schedule.
    """
    if not config.anchored:
        return 0
    b = 1 if batched else 0
    K = sched.do_loop.shape[b]
    if not is_concrete(sched.do_loop, sched.loop_idx):
        return config.anchor_slots or K
    do = np.asarray(sched.do_loop, dtype=bool).reshape(-1, K)
    idx = np.asarray(sched.loop_idx).reshape(-1, K, 2)
    need = 1
    for s in range(do.shape[0]):
        js = np.flatnonzero(do[s])
        if not len(js):
            continue
        close = js[js - np.max(idx[s, js], axis=1) < 3]
        if len(close):
            j = int(close[0])
            where = f"schedule.loop_idx[{j}]" if not batched else f"sequence {s}: schedule.loop_idx[{j}]"
            raise ValueError(
                f"{where} = {idx[s, j].tolist()}: a loop triplet ending at keyframe {j} must use keyframes at least 3 "
                "back (the two before it are the live clones); make it a sequential triplet, or drop it"
            )
        used = np.unique(idx[s, js])
        for jj in js:
            made = int(np.searchsorted(used, jj - 3, side="right"))  # anchors with index <= j - 3
            oldest = int(np.searchsorted(used, np.min(idx[s, jj])))
            need = max(need, int(made - oldest))
    if config.anchor_slots is not None:
        if config.anchor_slots < need:
            raise ValueError(f"FilterConfig.anchor_slots = {config.anchor_slots} is too small: the schedule keeps "
                             f"{need} anchors alive at once (or None, derived from the schedule)")  # fmt: skip
        return config.anchor_slots
    return int(-(-need // 8) * 8)


def anchor_columns_invariant(X: Array, anc_p: Array, inverse: bool = False) -> Array:
    """``X T_aᵀ`` (or ``X T_a⁻ᵀ``): the columns of ``X (r, 6 A)`` over the anchors' ``(δp, φ)``
    moved to their right-invariant coordinates ``δp′ = δp + [p̂_a]× φ`` (MATH.md §9.6) at the
    anchor positions ``anc_p (A, 3)``.  A row vector times ``[p]×`` is ``x × p``."""
    Y = X.reshape(X.shape[0], -1, 6)
    turn = jnp.cross(Y[..., 3:], anc_p[None])
    Y = jnp.concatenate([Y[..., :3] + (turn if inverse else -turn), Y[..., 3:]], axis=-1)
    return Y.reshape(X.shape)


def cross_update(P_post: Array, info: Information, cross: Array, dx: Array, spans: Spans) -> tuple[Array, Array, Array]:
    """What a linear update does to states outside its joint state (MATH.md §9.9).

    ``cross (n, m)``: the prior cross-covariance of the joint state with ``m`` other states;
    ``P_post``, ``dx``: the joint posterior and correction of the information sums ``info``
    (``A``, ``b`` in the columns ``spans``).  Returns ``(G cross, δ_other, ΔP_other)``:

    * ``G cross = (I − P⁺ A) cross = (I − K H) cross``, the posterior cross-covariance of the
      joint state with the others, the same for Schmidt's update (others not corrected) and
      for the optimal one;
    * ``δ_other = crossᵀ Hᵀ S⁻¹ z = crossᵀ (b − A δ)`` (``m,``), the others' optimal correction;
    * ``ΔP_other = crossᵀ Hᵀ S⁻¹ H cross = crossᵀ A (G cross)`` (``m × m``), the decrease of
      their covariance under the optimal update.

    No ``P⁻¹`` and no innovation covariance: ``Hᵀ S⁻¹ H = A − A P⁺ A`` by Woodbury."""
    A, b = info.A, info.b
    cross_k = select(cross, spans, axis=0)  # (k, m)
    G_cross = cross - select(P_post, spans, axis=1) @ (A @ cross_k)
    d_other = cross_k.T @ (b - A @ select(dx, spans))
    dP = cross_k.T @ (A @ select(G_cross, spans, axis=0))
    return G_cross, d_other, 0.5 * (dP + dP.T)


__all__ = [
    "anchor_block",
    "anchor_columns_invariant",
    "anchor_slots",
    "cross_update",
    "keyframe_anchor_slots",
    "no_anchors",
]
