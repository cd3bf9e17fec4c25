"""The :class:`~jaxnav.episodes.episode.Episode` of a simulated run (MATH.md §13 item 15's
simulator, :mod:`jaxnav.sim`): the filter's inputs, noise, camera and keyframe truth of one
seed of a preset, several seeds stacked for a batch, and the one jitted simulator the Monte
Carlos, episodes and manifests share."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax import Array

from jaxnav.episodes.episode import Episode
from jaxnav.program_cache import on_host, persistent_jit
from jaxnav.sim import (
    SimConfig,
    SimRun,
    World,
    WorldArrays,
    cached_world,
    simulate_run,
)
from jaxnav.sim.schedule import make_schedule, with_independent_noise
from jaxnav.tune import stack_inputs
from jaxnav.types import (
    Camera,
    FilterInputs,
    FilterNoise,
    FilterReference,
    NavState,
    filter_camera_from,
    initial_covariance,
)

# ---- the vision-aided filter ------------------------------------------------------------------


def filter_camera(world: World) -> Camera:
    """The world's camera as the filter's :class:`~jaxnav.types.Camera` pytree."""

    return filter_camera_from(world.camera, world.R_cb, world.lever_arm)


def filter_noise(cfg: SimConfig) -> FilterNoise:
    """The simulation's true noise as the filter's :class:`~jaxnav.types.FilterNoise`."""
    return FilterNoise(cfg.imu_noise, jax.device_put(cfg.pixel_sigma))


def filter_inputs(
    world: World,
    arrays: WorldArrays,
    run: SimRun,
    updates: str,
    *,
    fresh_noise_key: Array | None = None,
    reference: bool = False,
) -> FilterInputs:
    """:class:`~jaxnav.types.FilterInputs` of one simulated run (pure JAX in ``run``).

    ``fresh_noise_key``: when given, the triplets are built from the clean pixels and every
    update gets its own pixel noise (:func:`~jaxnav.sim.schedule.with_independent_noise`), so that
    the truth follows the filter's model exactly (MATH.md §13 item 15); otherwise each image
    has one noisy pixel per feature, shared by the triplets that use that image.
    ``reference``: attach the true keyframe poses and noise-free pixels
    (:class:`~jaxnav.types.FilterReference`) for ``FilterConfig(jacobians_at="truth")``.
    """
    cfg = world.cfg
    # the noise-free triplets only where they are needed (independent noise, the reference)
    clean = make_schedule(world.schedule, arrays.kf_uv, updates) if fresh_noise_key is not None or reference else None
    if clean is not None and fresh_noise_key is not None:
        sched = with_independent_noise(clean, fresh_noise_key, cfg.pixel_sigma)
    else:
        sched = make_schedule(world.schedule, run.kf_uv, updates)
    ref = None
    if clean is not None and reference:
        kf = np.asarray(world.schedule.kf_imu)
        p_kf, C_kf = on_host(lambda xp, p, C: (p[kf], C[kf]), arrays.p, arrays.C)
        ref = FilterReference(p_kf, C_kf, clean.seq_uv, clean.loop_uv)
    P0 = jax.device_put(initial_covariance(cfg.initial_sigmas()))
    dt, gyro, accel = on_host(lambda xp, t, w, f: (xp.diff(t), w[:-1], f[:-1]), arrays.t, run.gyro, run.accel)
    return FilterInputs(run.nav0, P0, dt, gyro, accel, jax.device_put(np.array([0.0, 0.0, -cfg.gravity])),
                        filter_camera(world), sched, ref)  # fmt: skip


def keyframe_truth(world: World, arrays: WorldArrays, run: SimRun) -> NavState:
    """True states (biases included) at the keyframes, leading axis ``K``."""
    kf = np.asarray(world.schedule.kf_imu)
    return NavState(*on_host(lambda xp, *xs: tuple(x[kf] for x in xs), arrays.p, arrays.v, arrays.C, run.ba, run.bg))


_SIM = persistent_jit(simulate_run, static_argnames=("cfg",), name="jaxnav.sim.simulate_run")


def simulate_once(arrays: WorldArrays, seed: int, cfg: SimConfig) -> SimRun:
    """Run ``seed`` of a world (its arrays from :func:`jaxnav.sim.cached_world`): the one jitted
    simulator the Monte Carlos, episodes and manifests share (compiled once per preset)."""
    return _SIM(arrays, jax.random.key(int(seed)), cfg=cfg)


def simulated_batch(
    cfg: SimConfig, seeds: list[int] | np.ndarray, updates: str = "sequential", *, independent_noise: bool = True
) -> tuple[World, FilterInputs, NavState]:
    """Filter inputs and keyframe truth of several runs of one world, stacked on axis 0.

    ``independent_noise``: every update gets its own pixel noise (the filter's own model,
    :func:`filter_inputs`).  Returns ``(world, inputs (B, ...), truth (B, K, ...))``.
    """
    world, _ = cached_world(cfg)
    ins, trs = zip(*(simulated_inputs(cfg, int(s), updates, independent_noise=independent_noise) for s in seeds),
                   strict=True)  # fmt: skip
    return world, stack_inputs(list(ins)), stack_inputs(list(trs))


def simulated_inputs(
    cfg: SimConfig, seed: int, updates: str = "sequential", *, independent_noise: bool = False
) -> tuple[FilterInputs, NavState]:
    """Run ``seed`` of the world of ``cfg``: its filter inputs (the triplets of ``updates``;
    ``independent_noise``: every update its own pixel noise) and its keyframe truth."""
    world, arrays = cached_world(cfg)
    run = simulate_once(arrays, seed, cfg)
    key = fresh_noise_key(seed, independent_noise)
    return filter_inputs(world, arrays, run, updates, fresh_noise_key=key), keyframe_truth(world, arrays, run)


def fresh_noise_key(seed: int, independent_noise: bool) -> Array | None:
    """The key of run ``seed``'s per-update image noise (:func:`filter_inputs`'s
    ``fresh_noise_key``), or ``None`` without ``independent_noise``."""
    return jax.random.fold_in(jax.random.key(int(seed)), 1) if independent_noise else None


def simulated_episode(
    cfg: Any, seed: int, updates: str = "sequential", *, independent_noise: bool = False, name: str | None = None
) -> Episode:
    """Run ``seed`` of the simulation preset ``cfg`` (:class:`~jaxnav.sim.SimConfig`) with the
    triplets of ``updates`` (``"sequential"``, ``"loop"`` or ``"both"``); ``independent_noise``:
    every update gets its own image noise (:func:`jaxnav.sim.schedule.with_independent_noise`)."""
    world, _ = cached_world(cfg)
    inputs, truth = simulated_inputs(cfg, int(seed), updates, independent_noise=independent_noise)
    K = int(truth.p.shape[0])
    prov = {"source": "simulated", "preset": cfg.name, "seed": int(seed), "duration_s": cfg.duration,
            "updates": updates, "independent_noise": independent_noise}  # fmt: skip
    return Episode(name or f"{cfg.name}-{seed}", inputs, filter_noise(cfg), np.asarray(world.schedule.kf_t),
                   np.asarray(truth.p), np.asarray(truth.C), np.ones(K, dtype=bool), prov)  # fmt: skip


__all__ = [
    "filter_camera",
    "filter_inputs",
    "filter_noise",
    "fresh_noise_key",
    "keyframe_truth",
    "simulate_once",
    "simulated_batch",
    "simulated_episode",
    "simulated_inputs",
]
