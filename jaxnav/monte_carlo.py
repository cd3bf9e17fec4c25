"""Monte Carlo experiments on simulated worlds: every method (INS only included) through
:func:`jaxnav.filter.run_filter`, one Monte Carlo (:func:`monte_carlo_filter`) for all of
them, folded into per-``(mode, method)`` statistics (:class:`FilterStats`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import jax
import numpy as np

from jaxnav.batch import WorkerPool, run_many, to_host
from jaxnav.choices import METHODS
from jaxnav.episodes.simulated import filter_inputs, filter_noise, fresh_noise_key, keyframe_truth, simulate_once
from jaxnav.error_state import nav_error
from jaxnav.evaluate import IDEAL, check_methods, filter_config
from jaxnav.filter import run_filter, update_checks
from jaxnav.program_cache import persistent_jit
from jaxnav.sim import SimConfig, cached_world
from jaxnav.tune import stack_inputs
from jaxnav.types import FilterInputs, FilterNoise, FilterOutput, NavState

#: the blocks of the error state whose NEES :class:`FilterStats` accumulates (MATH.md §2.2)
NEES_BLOCKS = {
    "15-state": slice(0, 15), "position": slice(0, 3), "velocity": slice(3, 6), "attitude": slice(6, 9),
    "yaw (φ_z)": slice(8, 9), "accel. bias": slice(9, 12), "gyro bias": slice(12, 15),
}  # fmt: skip


@dataclass
class FilterStats:
    """Accumulated Monte Carlo statistics of one method in one update mode.

    Sums run over runs; ``K`` keyframes.  ``err_sq`` ``(K, 15)`` squared errors; ``var``
    ``(K, 15)`` filter variances; ``nees``/``nees_pos``/``nees_att``/``nees_yaw`` ``(K,)`` (15,
    3, 3 and 1 dof; yaw is φ_z, the vertical axis of n); ``final_pos``, ``final_att`` (deg),
    ``final_bg`` (deg/h) and ``pos_rms`` one entry per run; ``responses`` counts the joint-test
    responses (``"inflated"``, ``"skipped"``); ``prior_inflated``, ``state_stat``/``state_dof``
    and ``negative_pivots`` the state-space test and the indefinite priors
    (:func:`jaxnav.filter.update_checks`); ``nis``/``dof`` summed over every update of every run,
    ``updates`` the number of updates; ``loop`` one ``(t, |δp| before, |δp| after)`` row per
    loop update (error vectors per axis in ``loop_axes``).
    """

    runs: int = 0
    err_sq: np.ndarray | None = None
    var: np.ndarray | None = None
    nees: np.ndarray | None = None
    nees_pos: np.ndarray | None = None
    nees_att: np.ndarray | None = None
    nees_yaw: np.ndarray | None = None
    final_pos: list = dataclasses.field(default_factory=list)
    final_att: list = dataclasses.field(default_factory=list)
    final_bg: list = dataclasses.field(default_factory=list)
    responses: dict = dataclasses.field(default_factory=dict)
    nees_blocks: dict = dataclasses.field(default_factory=dict)
    pos_rms: list = dataclasses.field(default_factory=list)
    nis: float = 0.0
    dof: float = 0.0
    updates: int = 0
    loop: list = dataclasses.field(default_factory=list)
    prior_inflated: int = 0
    state_stat: float = 0.0
    state_dof: float = 0.0
    negative_pivots: int = 0
    finite: bool = True
    first_seed: int | None = None
    first: dict | None = None
    smoothed: FilterStats | None = None  # the same statistics of the smoothed states (MATH.md §16)

    def add(self, err: np.ndarray, P: np.ndarray, out: FilterOutput) -> None:
        """Add one run: ``err (K, 15)`` (truth ⊖ estimate after updates), ``P (K, 15, 15)``."""
        Pd = np.diagonal(P, axis1=1, axis2=2)
        dof = np.asarray(out.dof)
        ran = dof > 0
        nees = np.einsum("ki,ki->k", err, np.linalg.solve(P, err[..., None])[..., 0])

        def block(a: int, b: int) -> np.ndarray:
            e = err[:, a:b]
            return np.einsum("ki,ki->k", e, np.linalg.solve(P[:, a:b, a:b], e[..., None])[..., 0])

        for name, x in (("err_sq", err**2), ("var", Pd), ("nees", nees), ("nees_pos", block(0, 3)),
                        ("nees_att", block(6, 9)), ("nees_yaw", block(8, 9))):  # fmt: skip
            cur = getattr(self, name)
            setattr(self, name, x if cur is None else cur + x)
        for name, sl in NEES_BLOCKS.items():
            x = block(sl.start, sl.stop)
            self.nees_blocks[name] = x if name not in self.nees_blocks else self.nees_blocks[name] + x
        pos = np.linalg.norm(err[:, :3], axis=1)
        self.final_pos.append(float(pos[-1]))
        self.final_att.append(float(np.degrees(np.linalg.norm(err[-1, 6:9]))))
        self.final_bg.append(float(np.degrees(np.linalg.norm(err[-1, 12:15])) * 3600.0))
        checks = update_checks(out)
        for name, v in checks["joint_test_responses"].items():
            self.responses[name] = self.responses.get(name, 0) + v
        st = checks["state_test"]
        self.prior_inflated += st["prior_inflated"]
        self.state_stat += st["statistic"]
        self.state_dof += st["informed_dof"]
        self.negative_pivots += checks["negative_pivot_updates"]
        self.pos_rms.append(float(np.sqrt(np.mean(pos**2))))
        self.nis += float(np.asarray(out.nis)[ran].sum())
        self.dof += float(dof[ran].sum())
        self.updates += int(ran.sum())
        self.finite &= bool(np.all(np.asarray(out.finite)))
        self.runs += 1

    def merge(self, other: FilterStats) -> None:
        """Fold another accumulator (from a worker) into this one."""
        for name in ("err_sq", "var", "nees", "nees_pos", "nees_att", "nees_yaw"):
            a, b = getattr(self, name), getattr(other, name)
            setattr(self, name, b if a is None else (a if b is None else a + b))
        self.final_pos += other.final_pos
        self.final_att += other.final_att
        self.final_bg += other.final_bg
        for key, v in other.responses.items():
            self.responses[key] = self.responses.get(key, 0) + v
        for key, x in other.nees_blocks.items():
            self.nees_blocks[key] = x if key not in self.nees_blocks else self.nees_blocks[key] + x
        self.pos_rms += other.pos_rms
        self.loop += other.loop
        self.nis += other.nis
        self.dof += other.dof
        self.prior_inflated += other.prior_inflated
        self.state_stat += other.state_stat
        self.state_dof += other.state_dof
        self.negative_pivots += other.negative_pivots
        self.updates += other.updates
        self.finite &= other.finite
        self.runs += other.runs
        if other.first_seed is not None and (self.first_seed is None or other.first_seed < self.first_seed):
            self.first_seed, self.first = other.first_seed, other.first
        if other.smoothed is not None:
            if self.smoothed is None:
                self.smoothed = FilterStats()
            self.smoothed.merge(other.smoothed)

    def summary(self) -> dict[str, object]:
        """The per-method entry of ``report.json`` (MATH.md §12; issue 4 item 4)."""
        r = max(self.runs, 1)
        loop = np.asarray(self.loop) if self.loop else np.zeros((0, 7))
        by_time: dict[float, list] = {}
        for row in loop:
            by_time.setdefault(round(float(row[0]), 3), []).append(row)
        loops = []
        for t, rows in sorted(by_time.items()):
            a = np.asarray(rows)
            loops.append({
                "t_s": t,
                "position_error_before_rms_m": np.sqrt(np.mean(a[:, 1:4] ** 2, axis=0)).round(5).tolist(),
                "position_error_after_rms_m": np.sqrt(np.mean(a[:, 4:7] ** 2, axis=0)).round(5).tolist(),
            })  # fmt: skip

        def mean_over_time(x: np.ndarray | None) -> float:
            """Run-averaged NEES, averaged over the keyframes after the first."""
            return float(np.mean(x[1:]) / r) if x is not None else float("nan")

        return {
            "runs": self.runs,
            "final_position_error_m": float(np.mean(self.final_pos)) if self.final_pos else float("nan"),
            "position_rmse_m": float(np.sqrt(np.mean(np.square(self.pos_rms)))) if self.pos_rms else float("nan"),
            "nees_mean": mean_over_time(self.nees),
            "nees_position_mean": mean_over_time(self.nees_pos),
            "nees_attitude_mean": mean_over_time(self.nees_att),
            "nees_yaw_mean": mean_over_time(self.nees_yaw),
            "nees_final": float(self.nees[-1] / r) if self.nees is not None else float("nan"),
            "attitude_error_final_deg": float(np.mean(self.final_att)) if self.final_att else float("nan"),
            "gyro_bias_error_final_deg_h": float(np.mean(self.final_bg)) if self.final_bg else float("nan"),
            "joint_test_responses": dict(self.responses),
            "state_test": {
                "prior_inflated": self.prior_inflated,
                "statistic_per_dof": self.state_stat / self.state_dof if self.state_dof else None,
            },
            "negative_pivot_updates": self.negative_pivots,
            "nis_mean": self.nis / self.updates if self.updates else None,
            "nis_per_dof_mean": self.nis / self.dof if self.dof else None,
            "updates": self.updates / r,
            "loop_updates": loops,
            "all_finite": self.finite,
            **({"smoothed": self.smoothed.smoothed_summary()} if self.smoothed is not None else {}),
        }

    def smoothed_summary(self) -> dict[str, object]:
        """``smoothed`` of a method's ``report.json`` entry: the error and NEES statistics of
        :meth:`summary` for the smoothed keyframe states (the filter's update counts do not apply)."""
        keys = (
            "runs",
            "final_position_error_m",
            "position_rmse_m",
            "nees_mean",
            "nees_position_mean",
            "nees_attitude_mean",
            "nees_yaw_mean",
            "nees_final",
            "attitude_error_final_deg",
            "all_finite",
        )
        full = self.summary()
        return {k: full[k] for k in keys}


def _loop_rows(err_prior: np.ndarray, err_post: np.ndarray, out: FilterOutput, kf_t: np.ndarray) -> list:
    """``(t, δp before (3), δp after (3))`` of every loop update of one run."""
    ran = np.asarray(out.dof)[:, 1] > 0
    return [[float(kf_t[k]), *err_prior[k, :3], *err_post[k, :3]] for k in np.flatnonzero(ran)]


def run_filter_seeds(
    cfg: SimConfig,
    seeds: list[int] | np.ndarray,
    methods: tuple[str, ...],
    modes: tuple[str, ...],
    *,
    independent_noise: bool = False,
    noise: FilterNoise | None = None,
    filter_kw: dict | None = None,
    batched: bool = False,
    start: int = 0,
    smooth: bool = False,
    smooth_passes: int | None = None,
) -> dict[tuple[str, str], FilterStats]:
    """Run every ``(mode, method)`` on every seed of one world in this process.

    One compile per configuration (reused across seeds: the shapes do not change).  Returns
    one :class:`FilterStats` per ``(mode, method)``.  ``noise``: the filter's noise model
    (default: the simulation's true noise, :func:`filter_noise`); ``filter_kw``: further
    :class:`FilterConfig` fields for every method; ``"<method>-ideal"`` runs the truth-Jacobian
    reference of a method (:func:`filter_config`).  ``batched``: filter the seeds of each
    configuration together with :func:`jaxnav.batch.run_many` (one program over the batch,
    sharded over every device; e.g. the host devices of ``jaxnav.batch.configure_host_devices``
    or a GPU) instead of one :func:`~jaxnav.filter.run_filter` call per seed; the statistics
    are the same.  ``start``: begin with configuration ``start`` of the ``(mode, method)`` list
    (methods outer, INS only left out: it runs first, once) and wrap around; workers that start
    at different configurations compile different programs first and later load each other's
    from the shared cache.  ``smooth``: also smooth every run that has updates, loop mode
    included (:func:`jaxnav.smooth.smooth_iterated`, ``smooth_passes`` passes, ``None``:
    :data:`jaxnav.smooth.SMOOTH_PASSES`; loop mode on exact anchors) into ``FilterStats.smoothed``.
    """
    check_methods(tuple(methods))
    filter_kw = filter_kw or {}
    need_ref = any(m.endswith(IDEAL) for m in methods) or filter_kw.get("jacobians_at") == "truth"
    world, arrays = cached_world(cfg)
    noise = filter_noise(cfg) if noise is None else noise
    kf_t = np.asarray(world.schedule.kf_t)
    stats = {(m, meth): FilterStats() for m in modes for meth in methods}
    seeds = [int(s) for s in seeds]
    runs = [simulate_once(arrays, s, cfg) for s in seeds]
    truths = [keyframe_truth(world, arrays, run) for run in runs]
    keys = [fresh_noise_key(s, independent_noise) for s in seeds]

    def add(mode: str, meth: str, seed: int, truth: NavState, out: FilterOutput, inputs: FilterInputs) -> None:
        err = np.asarray(_NAV_ERROR(truth, out.nav))
        st = stats[(mode, meth)]
        st.add(err, np.asarray(out.P), out)
        if st.first_seed is None:
            st.first_seed = seed
            st.first = {"t": kf_t, "true_p": np.asarray(truth.p), "est_p": np.asarray(out.nav.p),
                        "sigma_p": np.sqrt(np.asarray(out.P_diag)[:, :3])}  # fmt: skip
        if mode != "sequential" and meth != "ins":
            st.loop += _loop_rows(np.asarray(_NAV_ERROR(truth, out.nav_prior)), err, out, kf_t)
        if out.tape is not None:
            from jaxnav.smooth import SMOOTH_PASSES, smooth_iterated

            passes = SMOOTH_PASSES if smooth_passes is None else smooth_passes
            sm = smooth_iterated(inputs, filter_config(meth, mode, **filter_kw), noise, passes, out=out)[0]
            if st.smoothed is None:
                st.smoothed = FilterStats()
            st.smoothed.add(np.asarray(_NAV_ERROR(truth, sm.nav)), np.asarray(sm.P), out)

    # INS only does not depend on the update mode: once per seed (first, in modes[0]) for all
    # modes; the other configurations methods outer, so that when workers split them, each
    # share mixes the cheaper sequential programs with the loop-mode ones (two traced updates)
    configs = [(mode, meth) for meth in methods if meth != "ins" for mode in modes]
    r = start % len(configs) if configs else 0
    configs = configs[r:] + configs[:r]
    configs = ([(modes[0], "ins")] if "ins" in methods else []) + configs
    mode_inputs: dict[str, tuple[list[FilterInputs], FilterInputs | None]] = {}
    for mode, meth in configs:
        if mode not in mode_inputs:
            inputs = [filter_inputs(world, arrays, run, mode, fresh_noise_key=key, reference=need_ref)
                      for run, key in zip(runs, keys, strict=True)]  # fmt: skip
            mode_inputs[mode] = (inputs, stack_inputs(inputs) if batched else None)
        inputs, stacked = mode_inputs[mode]
        kw = {**filter_kw, **({"smoother_tape": True} if smooth and meth != "ins" else {})}
        if stacked is not None:
            host = to_host(run_many(stacked, filter_config(meth, mode, **kw), noise))
            outs = [jax.tree.map(lambda x, b=b: x[b], host) for b in range(len(seeds))]
        else:
            outs = [run_filter(inp, filter_config(meth, mode, **kw), noise) for inp in inputs]
        for m in modes if meth == "ins" else (mode,):
            for seed, truth, out, inp in zip(seeds, truths, outs, inputs, strict=True):
                add(m, meth, seed, truth, out, inp)
    return stats


_NAV_ERROR = persistent_jit(nav_error, name="jaxnav.error_state.nav_error")  # one program, not a dozen eager ops


def _worker(args: tuple) -> dict:
    import os

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from jaxnav.jax_setup import configure_jax

    configure_jax()  # float64 and the parent's compilation cache (JAXNAV_CACHE_DIR is inherited)
    cfg, seeds, methods, modes, indep, batched, start, smooth, passes, noise = args
    return run_filter_seeds(cfg, seeds, methods, modes, independent_noise=indep, batched=batched, start=start,
                            smooth=smooth, smooth_passes=passes, noise=noise)  # fmt: skip


def monte_carlo_filter(
    cfg: SimConfig,
    seeds: list[int] | np.ndarray,
    methods: tuple[str, ...] = METHODS,
    modes: tuple[str, ...] = ("sequential",),
    *,
    workers: int = 2,
    chunk: int = 5,
    independent_noise: bool = False,
    progress: Callable[[int, int], None] | None = None,
    batched: bool = False,
    smooth: bool = False,
    smooth_passes: int | None = None,
    noise: FilterNoise | None = None,
    pool: WorkerPool | None = None,
) -> dict[tuple[str, str], FilterStats]:
    """The Monte Carlo of the filter: every ``(mode, method)`` over ``seeds``, in ``workers``
    processes, folded into one :class:`FilterStats` per ``(mode, method)`` (``smooth``: with
    the smoothed statistics of the sequential runs, ``smooth_passes`` as in
    :func:`run_filter_seeds`; ``noise``: the filter's noise model,
    default the simulation's own: :func:`run_filter_seeds`).

    Each worker process filters its chunks of ``chunk`` seeds (:func:`run_filter_seeds`): one
    run at a time by default (a single run keeps the unbatched path, and on a CPU core
    batching runs gains 2-7 %, ``benchmarks/bench_vmap.py``), or with ``batched=True`` each
    chunk as one batch through :func:`jaxnav.batch.run_many` (sharded over the process's
    devices, vmapped on an accelerator: the way to use a GPU or several host devices).  ``workers=1``
    runs in this process.  The workers are a :class:`jaxnav.batch.WorkerPool` (the one process
    pool of the package; ``pool``: one the caller started, with ``workers`` workers, so that
    its start-up overlaps the caller's own, e.g. building the world; it stays open): spawned,
    one host device each, each pinned to one core of this process's CPU set
    (:func:`jaxnav.jax_setup.worker_cores`; two unpinned workers on 2 cores
    each ran 1.5× slower than one alone).

    A chunk runs every configuration in turn; chunk ``i`` starts at configuration
    ``i n / workers`` of the ``n``.  So at first each worker compiles its own share, and later
    loads the others' from the shared compilation cache, instead of every worker compiling
    the same programs at the same time (README, issue 15's table: ``jaxnav simulate`` cold).
    With a persistent compilation cache, the programs every worker runs first (simulator,
    keyframe truth, INS only) are run once here while the workers start.  The chunks' statistics
    are summed in chunk order, whichever worker finishes first, so a study prints the same
    digits on every run (before, the last digit of a mean moved with the finishing order).
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    if len(seeds) < 1:
        raise ValueError("need at least one run")
    check_methods(tuple(methods))
    chunks = [seeds[i : i + chunk] for i in range(0, len(seeds), chunk)]
    total: dict[tuple[str, str], FilterStats] = {(m, meth): FilterStats() for m in modes for meth in methods}
    done = 0

    def merge(res: dict[tuple[str, str], FilterStats]) -> None:
        for key, st in res.items():
            total[key].merge(st)

    def count(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, len(seeds))

    def fold(res: dict[tuple[str, str], FilterStats], n: int) -> None:
        merge(res)
        count(n)

    if workers <= 1:
        for c in chunks:
            fold(run_filter_seeds(cfg, c, methods, modes, independent_noise=independent_noise, batched=batched,
                                  smooth=smooth, smooth_passes=smooth_passes, noise=noise), len(c))  # fmt: skip
        return total
    import concurrent.futures as cf
    from contextlib import nullcontext

    with nullcontext(pool) if pool is not None else WorkerPool(workers) as pool:  # spawned, one core each
        # chunk i starts at configuration i * n / workers: at first each worker compiles its own
        # share of the configurations, and it loads the others' from the shared cache later
        n = len(modes) * sum(m != "ins" for m in methods)  # the configurations run_filter_seeds rotates
        futs = {pool.submit(_worker, (cfg, c, methods, modes, independent_noise, batched, i * n // workers, smooth,
                                      smooth_passes, noise)): (i, len(c))
                for i, c in enumerate(chunks)}  # fmt: skip
        if getattr(jax.config, "jax_compilation_cache_dir", None):  # a persistent cache in this process
            # while the workers start (spawn, imports, the world), this process runs what every
            # worker runs first: the simulator, the keyframe truth and INS only, on one seed.
            # Cold, that puts those programs in the shared cache once instead of every worker
            # compiling them at the same time; warm, it loads them.  The results are not used.
            warm = ("ins",) if "ins" in methods and not batched else ()
            run_filter_seeds(cfg, seeds[:1], warm, modes[:1], independent_noise=independent_noise, batched=batched,
                             noise=noise)  # fmt: skip
        done_chunks: dict[int, dict[tuple[str, str], FilterStats]] = {}
        for fut in cf.as_completed(futs):  # progress as chunks finish ...
            i, n_runs = futs[fut]
            done_chunks[i] = fut.result()
            count(n_runs)
    for i in sorted(done_chunks):  # ... and the sums in chunk order: the same digits on every run
        merge(done_chunks[i])
    return total


__all__ = ["NEES_BLOCKS", "FilterStats", "monte_carlo_filter", "run_filter_seeds"]
