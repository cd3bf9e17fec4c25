"""The simulator's triplet schedule as the filter's :class:`~jaxnav.types.FilterSchedule`
(MATH.md §10): feature slots sized by the fullest triplet (:func:`slot_width`), valid features
packed first, one pixel draw per image (:func:`make_schedule`) or a fresh draw per update
(:func:`with_independent_noise`, the filter's own noise model exactly, MATH.md §13 item 15).

Moved out of :mod:`jaxnav.filter` (issue 34): the filter consumes a schedule, it does not
build the simulator's.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.program_cache import on_host
from jaxnav.types import FilterSchedule

#: the triplet slot counts are multiples of ``ceil(M / SLOT_STEPS)`` (:func:`slot_width`)
SLOT_STEPS = 8


def slot_width(M: int, counts: np.ndarray) -> int:
    """The feature slots a triplet update needs (issue 15: run time): the largest of
    ``counts`` (valid features per triplet), rounded up to a multiple of
    ``ceil(M / SLOT_STEPS)`` (so one feature more or less rarely changes the program's shapes:
    at most :data:`SLOT_STEPS` widths for ``M`` keyframe slots), at least one step, at most ``M``.

    A triplet holds only the features its three keyframes share: in ``paper-loop`` at most 105
    of the 128 keyframe slots (median 83), and every slot costs the update's per-feature work
    whether filled or not."""
    step = -(-M // SLOT_STEPS)
    top = int(np.max(counts, initial=0))
    return int(min(M, max(step, -(-top // step) * step)))


def packed_slots(mask: np.ndarray, width: int) -> np.ndarray:
    """``(K, width)`` indices of the slots of each row of ``mask (K, M)`` with the valid ones
    first, in their order (every row must have at most ``width`` valid slots)."""
    return np.argsort(~np.asarray(mask, bool), axis=1, kind="stable")[:, :width]


def _take_slots(order: np.ndarray, *xs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each ``x (K, M, ...)`` at the slots ``order (K, W)`` of its row."""
    return tuple(np.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1) for x in xs)


def make_schedule(schedule, kf_uv: Array, updates: str) -> FilterSchedule:  # noqa: ANN001
    """:class:`FilterSchedule` from a simulator :class:`~jaxnav.sim.Schedule` and the
    keyframe pixels ``kf_uv (K, M, 2)`` (pure JAX in ``kf_uv``: jit/vmap it freely; for a
    concrete ``kf_uv`` the gathers run in NumPy, :func:`on_host`).

    The triplets get :func:`slot_width` slots, valid features first, enough for the fullest
    triplet of the schedule (sequential or loop, whichever runs): the schedule is a property
    of the world, so every noisy run of one world, and every update mode, has the same shapes
    (one program).  What depends on the schedule alone (flags, masks, the packed slot order)
    is worked out once per schedule object and mode (:func:`_schedule_plan`); each run then
    only gathers its pixels (issue 15: the Monte Carlo's host work per seed)."""
    plan = _schedule_plan(schedule, updates)

    def build(xp: Any, uv: Any) -> tuple:
        a = xp.asarray
        flat = uv.reshape(-1, uv.shape[-1])  # (K M, 2): pixel [k, m] at row k M + m
        M = uv.shape[1]
        seq_uv, loop_uv = (flat[frames * M + slots] for frames, slots in (plan.seq_at, plan.loop_at))
        return (a(plan.do_seq), a(plan.seq_idx), seq_uv, a(plan.seq_mask), a(plan.do_loop), a(plan.loop_idx),
                loop_uv, a(plan.loop_mask))  # fmt: skip

    return FilterSchedule(*on_host(build, kf_uv))


class _Plan(NamedTuple):
    """The part of :func:`make_schedule` that depends on the schedule alone (NumPy):
    ``*_at = (frames (K, 1, 3), slots (K, W, 3))``, the keyframe and slot of every pixel."""

    do_seq: np.ndarray
    seq_idx: np.ndarray
    seq_mask: np.ndarray
    seq_at: tuple[np.ndarray, np.ndarray]
    do_loop: np.ndarray
    loop_idx: np.ndarray
    loop_mask: np.ndarray
    loop_at: tuple[np.ndarray, np.ndarray]


#: plans of the last few schedule objects: ``(id, updates) -> (schedule, plan)``; the entry
#: holds the schedule itself, so its id is not reused while the plan is kept
_PLANS: dict[tuple[int, str], tuple[Any, _Plan]] = {}


def _schedule_plan(schedule, updates: str) -> _Plan:  # noqa: ANN001
    key = (id(schedule), updates)
    hit = _PLANS.get(key)
    if hit is not None and hit[0] is schedule:
        return hit[1]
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
    seq_idx, loop_idx = np.asarray(schedule.seq_idx), np.asarray(schedule.loop_idx)
    seq_slots, loop_slots = np.asarray(schedule.seq_slots), np.asarray(schedule.loop_slots)
    seq_mask, loop_mask = np.asarray(schedule.seq_mask), np.asarray(schedule.loop_mask)
    # no triplet loses a feature: the width holds the fullest triplet of either kind
    W = slot_width(seq_mask.shape[1], np.concatenate([seq_mask.sum(1), loop_mask.sum(1)]))
    seq_slots, seq_mask = _take_slots(packed_slots(seq_mask, W), seq_slots, seq_mask)
    loop_slots, loop_mask = _take_slots(packed_slots(loop_mask, W), loop_slots, loop_mask)
    K = seq_idx.shape[0]

    def frames(idx: np.ndarray) -> np.ndarray:  # triplet (idx[k, 0], idx[k, 1], k): (K, 1, 3)
        return np.concatenate([idx, np.arange(K)[:, None]], axis=1)[:, None, :]

    plan = _Plan(do_seq, seq_idx, seq_mask, (frames(seq_idx), seq_slots), do_loop, loop_idx, loop_mask,
                 (frames(loop_idx), loop_slots))  # fmt: skip
    if len(_PLANS) >= 8:
        _PLANS.pop(next(iter(_PLANS)))
    _PLANS[key] = (schedule, plan)
    return plan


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


__all__ = ["SLOT_STEPS", "make_schedule", "packed_slots", "slot_width", "with_independent_noise"]
