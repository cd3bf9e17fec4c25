"""Monte Carlo experiments on simulated worlds (INS-only for now; the filter plugs in here).

``monte_carlo_ins`` runs ``len(seeds)`` independent runs of one world in compiled, vmapped
batches, keeps summary statistics of every run and the full record of the first run (for
figures and the trajectory CSV).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.ins import nav_error, resolve_method, scan_ins
from jaxnav.sim import SimConfig, SimRun, World, WorldArrays, initial_covariance, simulate_run
from jaxnav.types import InsOutput, NavState


@dataclass
class InsMonteCarlo:
    """Results of an INS-only Monte Carlo study.

    Attributes:
        t: ``(N,)`` IMU times, s.
        pos_err_norm: ``(R, N)`` position-error norm of every run, m.
        err_sq_mean: ``(N, 15)`` mean over runs of the squared error components.
        sigma_mean: ``(N, 15)`` mean over runs of the filter's standard deviations.
        first: the first run's output (state, covariance diagonal, finite flags).
        first_err: ``(N, 15)`` error of the first run.
        all_finite: every run stayed finite.
    """

    t: np.ndarray
    pos_err_norm: np.ndarray
    err_sq_mean: np.ndarray
    sigma_mean: np.ndarray
    first: InsOutput
    first_err: np.ndarray
    all_finite: bool

    @property
    def runs(self) -> int:
        return int(self.pos_err_norm.shape[0])

    def summary(self) -> dict[str, float]:
        """``final_position_error_m`` (mean over runs) and ``position_rmse_m`` (runs × time)."""
        return {
            "final_position_error_m": float(np.mean(self.pos_err_norm[:, -1])),
            "position_rmse_m": float(np.sqrt(np.mean(self.pos_err_norm**2))),
        }


@partial(jax.jit, static_argnames=("cfg", "method"))
def _ins_batch(arrays: WorldArrays, keys: Array, P0: Array, cfg: SimConfig, method: str) -> tuple:
    g_n = jnp.array([0.0, 0.0, -cfg.gravity])
    dts = jnp.diff(arrays.t)

    def one(key: Array) -> tuple[SimRun, InsOutput, Array]:
        run = simulate_run(arrays, key, cfg)
        out = scan_ins(run.nav0, P0, dts, run.gyro[:-1], run.accel[:-1], cfg.imu_noise, g_n,
                       method, "diag")  # fmt: skip
        truth = NavState(arrays.p, arrays.v, arrays.C, run.ba, run.bg)
        err = nav_error(truth, out.nav)
        return run, out, err

    return jax.vmap(one)(keys)


def monte_carlo_ins(
    world: World,
    arrays: WorldArrays,
    seeds: list[int] | np.ndarray,
    *,
    batch_size: int = 8,
    progress: Callable[[int, int], None] | None = None,
) -> InsMonteCarlo:
    """Run INS-only navigation for every seed (MATH.md §3-4) and collect statistics.

    Args:
        world: the simulated world (its config sets noise, errors and gravity).
        arrays: ``world_arrays(world)``.
        seeds: one integer seed per run (``jax.random.key(seed)``).
        batch_size: runs per compiled, vmapped call (the last batch is padded by repeating
            seeds so that every call has the same shape and compiles once).
        progress: called as ``progress(done, total)`` after each batch.
    """
    cfg = world.cfg
    seeds = np.asarray(seeds, dtype=np.int64)
    total = len(seeds)
    if total < 1:
        raise ValueError("need at least one run")
    bs = min(batch_size, total)
    P0 = jnp.asarray(initial_covariance(cfg))
    method = resolve_method(cfg.imu_noise)
    pos_norms, first, first_err = [], None, None
    sq_sum = np.zeros((world.num_steps, 15))
    sig_sum = np.zeros((world.num_steps, 15))
    finite = True
    for start in range(0, total, bs):
        chunk = seeds[start : start + bs]
        n_real = len(chunk)
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], bs - n_real)])
        keys = jax.vmap(jax.random.key)(jnp.asarray(padded))
        _, out, err = _ins_batch(arrays, keys, P0, cfg, method)
        err = np.asarray(err)[:n_real]
        Pd = np.asarray(out.P)[:n_real]
        pos_norms.append(np.linalg.norm(err[:, :, 0:3], axis=-1))
        sq_sum += np.sum(err**2, axis=0)
        sig_sum += np.sum(np.sqrt(np.maximum(Pd, 0.0)), axis=0)
        finite &= bool(np.all(np.asarray(out.finite)[:n_real]))
        if first is None:
            first = jax.tree.map(lambda a: np.asarray(a[0]), out)
            first_err = err[0]
        if progress is not None:
            progress(min(start + bs, total), total)
    assert first is not None and first_err is not None
    return InsMonteCarlo(
        t=np.asarray(world.t), pos_err_norm=np.concatenate(pos_norms), err_sq_mean=sq_sum / total,
        sigma_mean=sig_sum / total, first=first, first_err=first_err, all_finite=finite,
    )  # fmt: skip


__all__ = ["InsMonteCarlo", "monte_carlo_ins"]
