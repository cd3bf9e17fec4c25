"""The random part of a simulation: one Monte Carlo run of a :class:`~jaxnav.sim.world.World`.

:func:`simulate_run` is a pure, jit-able function of a PRNG key, so
``jax.vmap(simulate_run, in_axes=(None, 0))(arrays, keys)`` gives a batch of independent
runs.  Each run draws (MATH.md §3.1, §4.3):

* turn-on biases ``b_a0 ~ N(0, σ_ba0² I)``, ``b_g0 ~ N(0, σ_bg0² I)`` and their random walk,
  increment std ``σ_b √Δt`` per IMU step;
* IMU white noise with per-sample std ``σ / √Δt``;
* the initial estimation error ``δx0 ~ N(0, P0)`` on position, velocity and attitude (the
  bias estimates start at zero, so their error is the turn-on bias itself);
* pixel noise ``N(0, σ_px²)`` per coordinate on the keyframe observations.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.error_state import inject
from jaxnav.sim.presets import SimConfig
from jaxnav.sim.world import World, build_world
from jaxnav.types import NavState


class WorldArrays(NamedTuple):
    """The arrays of a :class:`World` that a traced run needs (a pytree of ``jnp`` arrays)."""

    t: Array
    p: Array
    v: Array
    C: Array
    omega: Array
    f: Array
    kf_uv: Array
    kf_mask: Array


def world_arrays(world: World) -> WorldArrays:
    """Move the traced part of a world to device arrays (one ``jax.device_put``: ``jnp.asarray``
    of a NumPy array loads a small compiled program per shape)."""
    kf = world.schedule.kf_frame
    host = (world.t, world.p, world.v, world.C, world.omega, world.f, world.obs_uv[kf], world.obs_mask[kf])
    return WorldArrays(*jax.device_put(tuple(np.asarray(x) for x in host)))


@functools.lru_cache(maxsize=8)
def cached_world(cfg: SimConfig) -> tuple[World, WorldArrays]:
    """``(world, arrays)`` of ``cfg``, built once per process and configuration (the one world
    cache of the package: a 215 s world takes 2-3 s to build, and the CLI, the Monte Carlo
    workers and the batch manifest runner all ask for it).  The world is read-only by
    convention; ``build_world`` gives a private copy."""
    world = build_world(cfg)
    return world, world_arrays(world)


class SimRun(NamedTuple):
    """One Monte Carlo run; leaves get a leading batch axis under ``vmap``.

    Attributes:
        gyro, accel: measured IMU samples ``(N, 3)`` rad/s, m/s² (body frame).
        ba, bg: true biases at every sample ``(N, 3)``.
        nav0: initial *estimate* (true state ⊕ −δx0, zero bias estimates).
        dx0: the initial error ``(15,)`` (true = estimate ⊕ δx0).
        kf_uv: noisy keyframe pixels ``(K, M, 2)`` (empty slots stay 0).
    """

    gyro: Array
    accel: Array
    ba: Array
    bg: Array
    nav0: NavState
    dx0: Array
    kf_uv: Array


def true_state(arrays: WorldArrays, run: SimRun, j: int | Array) -> NavState:
    """True navigation state at IMU sample ``j`` of a run (biases included)."""
    return NavState(arrays.p[j], arrays.v[j], arrays.C[j], run.ba[j], run.bg[j])


def true_trajectory(arrays: WorldArrays, run: SimRun) -> NavState:
    """True states at every IMU sample, ``NavState`` with leading axis ``N``."""
    return NavState(arrays.p, arrays.v, arrays.C, run.ba, run.bg)


def simulate_run(arrays: WorldArrays, key: Array, cfg: SimConfig) -> SimRun:
    """Draw one run (see the module docstring).  Pure in ``key``; ``cfg`` is static."""
    n = arrays.t.shape[0]
    dtype = arrays.t.dtype
    dt = arrays.t[1] - arrays.t[0]
    k_ba, k_bg, k_rwa, k_rwg, k_na, k_ng, k_x0, k_px = jax.random.split(key, 8)
    noise = cfg.imu_noise
    ba0 = cfg.accel_bias_sigma * jax.random.normal(k_ba, (3,), dtype)
    bg0 = cfg.gyro_bias_sigma * jax.random.normal(k_bg, (3,), dtype)
    step_a = noise.sigma_ba * jnp.sqrt(dt) * jax.random.normal(k_rwa, (n - 1, 3), dtype)
    step_g = noise.sigma_bg * jnp.sqrt(dt) * jax.random.normal(k_rwg, (n - 1, 3), dtype)
    zero = jnp.zeros((1, 3), dtype)
    ba = ba0 + jnp.cumsum(jnp.concatenate([zero, step_a]), axis=0)
    bg = bg0 + jnp.cumsum(jnp.concatenate([zero, step_g]), axis=0)
    na = noise.sigma_a / jnp.sqrt(dt) * jax.random.normal(k_na, (n, 3), dtype)
    ng = noise.sigma_g / jnp.sqrt(dt) * jax.random.normal(k_ng, (n, 3), dtype)
    accel = arrays.f + ba + na
    gyro = arrays.omega + bg + ng

    sig = jnp.asarray(cfg.initial_sigmas(), dtype)
    dx_nav = sig[:9] * jax.random.normal(k_x0, (9,), dtype)
    dx0 = jnp.concatenate([dx_nav, ba0, bg0])
    truth0 = NavState(arrays.p[0], arrays.v[0], arrays.C[0], ba0, bg0)
    # estimate = truth ⊕ (−δx): p̂ = p − δp, Ĉ = Exp(−φ) C, b̂ = b − δb = 0
    nav0 = inject(truth0, -dx0)
    nav0 = nav0._replace(ba=jnp.zeros(3, dtype), bg=jnp.zeros(3, dtype))

    px = cfg.pixel_sigma * jax.random.normal(k_px, arrays.kf_uv.shape, dtype)
    kf_uv = jnp.where(arrays.kf_mask[..., None], arrays.kf_uv + px, 0.0)
    return SimRun(gyro, accel, ba, bg, nav0, dx0, kf_uv)


def simulate_runs(arrays: WorldArrays, keys: Array, cfg: SimConfig) -> SimRun:
    """``vmap`` of :func:`simulate_run` over a batch of keys ``(B, ...)``."""
    return jax.vmap(simulate_run, in_axes=(None, 0, None))(arrays, keys, cfg)
