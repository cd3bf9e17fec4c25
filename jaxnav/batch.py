"""Many filtered sequences at once, sharded over every device and host (issue 7).

:func:`run_many` filters a stacked batch of equal-shape sequences (leading axis ``B``) with
:func:`jaxnav.filter.run_filter`'s program.  The batch is split over a 1-D device mesh
(``jax.sharding.Mesh`` with axis ``"batch"``) with ``jax.shard_map``; **each device filters
its own slice one run after another with ``lax.map``** by default on CPU devices;
``strategy="vmap"``, the default on accelerators (:func:`default_strategy`), vmaps over a
device's runs instead.  Either way the
leaves that every run shares (a Monte Carlo study's schedule flags, masks and indices, the
camera, the time steps: :func:`shared_leaves`) are passed once, unbatched, and under
``vmap`` the update's data-dependent steps run while any run needs them
(``FilterConfig.batch_axis``).  Without both, ``vmap`` turned every ``lax.cond`` of the
filter into a ``select`` that ran both branches for every run: the 215 s trifocal run took
0.79 s per run at ``B = 1`` against 0.30 s alone, 0.23 against 0.09 s on 60 s in loop mode.
With them it costs what ``lax.map`` does, and no less on a CPU core: the update is
compute-bound, so ``B = 8`` runs at 0.289 s per run against 0.298 s alone
(``benchmarks/bench_vmap.py``).  A batch of one on one device keeps the plain unbatched
:func:`~jaxnav.filter.run_filter` path.

Nothing here is CPU-specific: the mesh is made of ``jax.devices()`` whatever their platform
(CPU host devices, GPUs, TPUs); only :func:`configure_host_devices` is about the CPU, and it
does nothing when another platform is in use.  (No GPU was available to test it on.)

Unequal sequences
-----------------
:func:`pad_sequences` pads sequences of different lengths to one shape — padded IMU steps
have ``dt = 0`` (they change nothing), padded keyframes run no update — and returns the mask
of the real keyframes.  Every real keyframe's output is the one of the sequence run alone.

Using every core of a CPU-only machine
--------------------------------------
XLA shows a CPU as one device unless ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
is set **before JAX starts** (:func:`configure_host_devices` does it, and ``jaxnav batch``
calls it).  The alternative is :class:`WorkerPool` (``jaxnav batch --workers N``): N spawned
processes with one device each.  ``benchmarks/bench_batch.py`` (215 s paper-loop, trifocal,
B = 32, quiet machine): one device 2.31 runs/s; two host devices 4.04 runs/s (1.75×); two
workers 4.55 runs/s (1.97×); again with the cheaper update of 2026-12-18 and the workers
pinned to their own cores: 2.63, 4.55 (1.73×) and 4.65 runs/s (1.77×).  Workers ran a
little faster, so ``jaxnav batch`` uses one per core on a CPU-only machine (``--workers 0``
for host devices); they compile once per worker and hold a copy of every program.
:func:`run_many` itself uses the devices it finds, so the same call runs on accelerators and
under ``jax.distributed``.

Several processes or hosts (``jax.distributed``)
------------------------------------------------
After ``jax.distributed.initialize`` the mesh spans every process's devices.  Each process
passes **its own** runs (the same number in every process) with ``process_local=True``; the
global batch is assembled with ``jax.make_array_from_process_local_data`` (process ``i``
holds global rows ``i·b … (i+1)·b − 1``).  The result is a global array; :func:`to_host`
gathers it on every process (``process_allgather``) and :func:`local_rows` returns this
process's rows only.  Two processes on one machine::

    # worker.py — run as: python worker.py 0 & python worker.py 1
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    import jax
    jax.config.update("jax_enable_x64", True)
    pid = int(sys.argv[1])
    jax.distributed.initialize("localhost:12355", num_processes=2, process_id=pid)
    from jaxnav.batch import run_many, to_host
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.filter import FilterConfig
    from jaxnav.sim import get_preset

    cfg = get_preset("paper-loop").replace(duration=5.0, max_features=16)
    seeds = [2 * pid, 2 * pid + 1]                  # this process's runs
    _, inputs, truth = simulated_batch(cfg, seeds)
    out = run_many(inputs, FilterConfig(), filter_noise(cfg), process_local=True)
    p = to_host(out.nav.p)                          # (4, K, 3): seeds 0, 1, 2, 3 on both
    jax.distributed.shutdown()

On a GPU cluster the same code runs with one process per GPU (or per host); drop the
``XLA_FLAGS`` line.

The ``jaxnav batch`` command
----------------------------
``jaxnav batch MANIFEST --out DIR`` (:mod:`jaxnav.cli.batch`, running
:func:`jaxnav.batch_manifest.run_manifest`) filters every sequence of a manifest and writes
``DIR/sequences/<name>.json`` per sequence (atomically: a temporary file renamed into
place, marked ``"complete": true``) and
``DIR/summary.csv`` / ``DIR/summary.md`` with each sequence's ATE (position RMSE over the
keyframes against the truth, m) and run time.  Re-running the same command skips every
sequence whose report is complete and was made from the same entry.

The manifest is a JSON list of entries, or ``{"defaults": {...}, "sequences": [...]}``
(``defaults`` fill in missing keys), or a folder: its ``manifest.json``, else every
``*.json`` in it (one entry or a list each; an entry's name defaults to the file's stem).
A simulated entry::

    {"name": "pl-3", "preset": "paper-loop", "seed": 3, "duration": 30,
     "method": "trifocal", "updates": "sequential"}

optional keys: ``"sim"`` (other :class:`~jaxnav.sim.SimConfig` fields, e.g.
``{"max_features": 32}``), ``"filter"`` (other :class:`~jaxnav.types.FilterConfig`
fields), ``"independent_noise"`` (bool, default false).  A real-data entry, e.g.

    {"name": "v101", "dataset": "euroc", "path": "V1_01", "duration": 30, "method": "trifocal"}

goes through :func:`jaxnav.episodes.real.real_episode` (``jaxnav run``'s readers and defaults; the
keys ``features``, ``start``, ``updates``, ``seed``, ``imu_noise_scale``, ``max_features``,
``pixel_sigma``, ``keyframe_every``, ``frontend`` and ``filter`` as there; ``noise``: a noise
file, :mod:`jaxnav.noise_file`, also on simulated entries, where it replaces the filter's noise;
``"smooth": true`` adds the keyframe smoother's ``smoothed`` entry to the sequence's report).  Other dataset
names need a loader registered with :func:`jaxnav.batch_manifest.register_dataset`, else
they raise :class:`~jaxnav.batch_manifest.NotSupportedError`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxnav.filter import run_filter, validate
from jaxnav.types import FilterConfig, FilterInputs, FilterNoise, FilterOutput

AXIS = "batch"
#: the ``vmap`` axis over one device's runs (``strategy="vmap"``; ``FilterConfig.batch_axis``)
RUNS = "runs"
STRATEGIES = ("map", "vmap")

# ---- devices ---------------------------------------------------------------------------------


def configure_host_devices(n: int | None = None) -> bool:
    """Ask XLA for ``n`` CPU devices (default: every core) and jaxnav's XLA:CPU flags
    (:func:`jaxnav.jax_setup.set_cpu_flags`).

    Only takes effect if JAX has not started its backends yet (returns whether it could);
    ``XLA_FLAGS`` already naming a device count is left alone.  Harmless on GPU/TPU: the
    flag only concerns the host platform.
    """
    from jaxnav.jax_setup import set_cpu_flags

    n = n or os.cpu_count() or 1
    flags = os.environ.get("XLA_FLAGS", "")
    set_cpu_flags()
    if "xla_force_host_platform_device_count" in flags:
        return True
    try:  # public since JAX 0.4.38; refuses once a backend has started
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:
        return False
    return True


def batch_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """1-D mesh with axis ``"batch"`` over ``devices`` (default ``jax.devices()``: every device
    of every process)."""
    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devs), (AXIS,))


# ---- running a batch -------------------------------------------------------------------------


def _batch_size(tree: Any) -> int:
    sizes = {int(x.shape[0]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"every leaf of the inputs needs the same leading batch axis, got sizes {sorted(sizes)}")
    return sizes.pop()


_COMPILED: dict[tuple, Callable] = {}


def shared_leaves(inputs: Any) -> tuple[bool, ...]:
    """For every leaf of a stacked batch (``jax.tree.leaves`` order): whether all its runs
    hold the same values (a Monte Carlo study's schedule flags, masks, camera, time steps).

    :func:`run_many` passes such leaves once, unbatched.  Under ``vmap`` that matters for more
    than memory: a batched schedule flag turns the filter's per-keyframe ``lax.cond`` into a
    ``select`` that runs the update at every keyframe.  Leaves that are not concrete (under
    a user's ``jit``) count as batched.
    """
    out = []
    for x in jax.tree.leaves(inputs):
        try:
            a = np.asarray(x)
        except jax.errors.TracerArrayConversionError:
            out.append(False)
            continue
        out.append(a.ndim > 0 and a.shape[0] > 1 and bool(np.array_equal(a, np.broadcast_to(a[:1], a.shape))))
    return tuple(out)


def _program(
    mesh: Mesh, config: FilterConfig, strategy: str, chunk: int | None, shared: tuple[bool, ...], treedef: Any
) -> Callable:
    """The jitted, sharded program (cached per mesh, config, strategy and which input leaves
    are shared by every run, :func:`shared_leaves`)."""
    vmapped = strategy == "vmap" or (chunk is not None and chunk > 1)
    if vmapped:  # the update's restarts run while any run needs them, not always
        config = config.replace(batch_axis=RUNS)
    key = (mesh, config, strategy, chunk, shared, treedef)
    if key not in _COMPILED:

        def per_device(batched: list, common: list, noise: FilterNoise) -> FilterOutput:
            def one(b: list) -> FilterOutput:
                it_b, it_c = iter(b), iter(common)
                leaves = [next(it_c) if s else next(it_b) for s in shared]
                return run_filter(jax.tree.unflatten(treedef, leaves), config, noise)

            if strategy == "vmap":
                return jax.vmap(one, axis_name=RUNS)(batched)
            if not vmapped:
                return jax.lax.map(one, batched)
            return _chunked_map(jax.vmap(one, axis_name=RUNS), batched, chunk)  # type: ignore[arg-type]

        # check_vma=False: the filter's lax.cond branches mix per-device and replicated values
        spec = (P(AXIS), P(), P())
        f = jax.shard_map(per_device, mesh=mesh, in_specs=spec, out_specs=P(AXIS), check_vma=False)
        _COMPILED[key] = jax.jit(f)
    return _COMPILED[key]


def _chunked_map(f: Callable, xs: list, chunk: int) -> Any:
    """``lax.map(f, xs, batch_size=chunk)`` for an ``f`` that is already vmapped (with the axis
    name :data:`RUNS`, which ``lax.map``'s own ``vmap`` of each chunk would not give): whole
    chunks one after another, then the remainder as one smaller batch."""
    B = int(xs[0].shape[0])
    n, rest = divmod(B, chunk)
    outs = []
    if n:
        head = [x[: n * chunk].reshape(n, chunk, *x.shape[1:]) for x in xs]
        outs.append(jax.tree.map(lambda y: y.reshape(n * chunk, *y.shape[2:]), jax.lax.map(f, head)))
    if rest:
        outs.append(f([x[n * chunk :] for x in xs]))
    return outs[0] if len(outs) == 1 else jax.tree.map(lambda *ys: jnp.concatenate(ys), *outs)


def default_strategy(devices: Sequence[Any] | None = None) -> str:
    """:func:`run_many`'s strategy when none is given: ``"map"`` on CPU devices, where a core
    runs the update at its arithmetic rate already and batching runs gains 2-7 %
    (``benchmarks/bench_vmap.py``), ``"vmap"`` on accelerators, where one run at a time
    would leave the device idle (not measured: no GPU was available)."""
    devs = list(jax.devices() if devices is None else devices)
    return "map" if all(d.platform == "cpu" for d in devs) else "vmap"


def _split(inputs: Any, shared: tuple[bool, ...]) -> tuple[list, list]:
    """The batched leaves and the shared ones (their first run) of ``inputs``."""
    leaves = jax.tree.leaves(inputs)
    return [x for x, s in zip(leaves, shared, strict=True) if not s], [
        x[0] for x, s in zip(leaves, shared, strict=True) if s
    ]


def _pad_batch(tree: Any, n: int) -> Any:
    """Repeat the last run so that the batch has ``n`` entries (results are sliced off)."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], axis=0)]), tree)


def run_many(
    inputs: FilterInputs,
    config: FilterConfig,
    noise: FilterNoise,
    *,
    mesh: Mesh | None = None,
    strategy: str | None = None,
    chunk: int | None = None,
    process_local: bool = False,
) -> FilterOutput:
    """Filter a batch of equal-shape sequences (leading axis ``B`` on every input leaf).

    Args:
        inputs: stacked :class:`~jaxnav.types.FilterInputs` (``jaxnav.tune.stack_inputs``,
            :func:`pad_sequences` or ``experiments.simulated_batch``).
        config: static :class:`~jaxnav.types.FilterConfig` (one for the whole batch).
        noise: :class:`~jaxnav.types.FilterNoise`, shared by every run (replicated).
        mesh: 1-D device mesh with axis ``"batch"`` (default :func:`batch_mesh`: all devices).
        strategy: ``"map"`` (each device filters its runs one after another with
            ``lax.map``) or ``"vmap"`` (each device vmaps over its runs, with
            ``FilterConfig.batch_axis`` set to :data:`RUNS`).  Leaves equal in every run
            (:func:`shared_leaves`) are passed once with either.  ``None`` (default):
            :func:`default_strategy` of the mesh's devices.
        chunk: with ``"map"``, ``lax.map``'s ``batch_size`` (vmap this many at a time, with
            ``FilterConfig.batch_axis`` as for ``"vmap"``); ``None``: strictly one at a time.
        process_local: under ``jax.distributed`` (several processes), ``inputs`` are this
            process's runs; every process passes the same number, which must be a multiple
            of its local device count.  The output is then the global batch (process ``i``'s
            runs after process ``i − 1``'s), see :func:`to_host`/:func:`local_rows`.

    Returns:
        :class:`~jaxnav.types.FilterOutput` with the leading axis ``B`` (sharded over the
        mesh when the batch was split; entries for padding runs are removed).
    """
    if strategy is not None and strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES} or None, got {strategy!r}")
    B = _batch_size(inputs)
    if B < 1:
        raise ValueError("need at least one sequence")
    config = validate(inputs, config, noise, batched=True)
    multi = jax.process_count() > 1
    if mesh is None:  # fewer runs than devices: use only B of them (no padding runs)
        devs = jax.devices()
        mesh = batch_mesh(devs if multi or B >= len(devs) else devs[:B])
    ndev = mesh.devices.size
    strategy = strategy or default_strategy(list(mesh.devices.flat))
    if not multi and B == 1 and ndev == 1:  # the unbatched path (vmap of one is ~1.5x slower)
        out = run_filter(jax.tree.map(lambda x: x[0], inputs), config, noise)
        return jax.tree.map(lambda x: x[None], out)
    treedef = jax.tree.structure(inputs)
    if multi and process_local:
        nloc = len([d for d in mesh.devices.flat if d.process_index == jax.process_index()])
        if B % nloc:
            raise ValueError(f"process_local batch of {B} is not a multiple of this process's {nloc} devices")
        # every leaf batched: a leaf equal across this process's runs may differ in another's
        shared = (False,) * len(jax.tree.leaves(inputs))
        prog = _program(mesh, config, strategy, chunk, shared, treedef)
        shard = NamedSharding(mesh, P(AXIS))
        rep = NamedSharding(mesh, P())
        g_in = [jax.make_array_from_process_local_data(shard, np.asarray(x)) for x in jax.tree.leaves(inputs)]
        g_noise = jax.tree.map(lambda x: jax.make_array_from_process_local_data(rep, np.asarray(x)), noise)
        return prog(g_in, [], g_noise)
    if multi:
        raise ValueError("under jax.distributed pass each process's own runs with process_local=True")
    shared = shared_leaves(inputs)
    if all(shared):  # identical runs: map and vmap need one batched leaf to count the runs by
        shared = (False, *shared[1:])
    prog = _program(mesh, config, strategy, chunk, shared, treedef)
    batched, common = _split(inputs, shared)
    padded = -(-B // ndev) * ndev
    if padded != B:
        batched = _pad_batch(batched, padded)
    batched = jax.device_put(batched, NamedSharding(mesh, P(AXIS)))
    common = jax.device_put(common, NamedSharding(mesh, P()))
    noise = jax.device_put(noise, NamedSharding(mesh, P()))
    out = prog(batched, common, noise)
    return out if padded == B else jax.tree.map(lambda x: x[:B], out)


def to_host(tree: Any) -> Any:
    """Every leaf as a NumPy array of the whole (global) batch, on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def local_rows(x: Array) -> np.ndarray:
    """This process's rows of a batch-sharded global array (in global order)."""
    shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
    seen, parts = set(), []
    for s in shards:
        start = s.index[0].start or 0
        if start not in seen:
            seen.add(start)
            parts.append(np.asarray(s.data))
    return np.concatenate(parts)


# ---- worker processes (the CPU alternative to host devices) ----------------------------------


def _worker_init(counter: Any = None, cores: list[int] | None = None) -> None:
    """Runs first in each spawned worker: its own core of ``cores``
    (:func:`jaxnav.jax_setup.claim_core`), one CPU device, single-threaded Eigen and BLAS."""
    from jaxnav.jax_setup import claim_core, configure_jax

    if counter is not None:
        claim_core(counter, cores)
    flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "", os.environ.get("XLA_FLAGS", ""))
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=1").strip()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    # float64, single-threaded Eigen and the parent's JAXNAV_CACHE_DIR (or "off"), inherited
    configure_jax()


def _worker_run(args: tuple) -> FilterOutput:
    inputs, config, noise = args
    return to_host(run_many(inputs, config, noise))


class WorkerPool:
    """``workers`` spawned processes with one device each; :meth:`run` splits a batch into
    contiguous parts, one per worker, and filters them at the same time (each worker
    compiles once per shape and keeps its compiled programs between calls).

    On a CPU-only machine workers were faster than host devices (README, "Many sequences";
    ``benchmarks/bench_batch.py``); host devices compile once in one process and also run on
    accelerators, so :func:`run_many` keeps using devices.  Each worker pins itself to its
    own core of this process's CPU set when there are enough
    (:func:`jaxnav.jax_setup.worker_cores`).
    """

    def __init__(self, workers: int | None = None) -> None:
        import concurrent.futures as cf
        import multiprocessing as mp

        self.workers = workers or os.cpu_count() or 1
        if self.workers < 1:
            raise ValueError("workers must be at least 1")
        from jaxnav.jax_setup import worker_cores

        ctx = mp.get_context("spawn")
        pin = (ctx.Value("i", 0), worker_cores(self.workers))  # each worker on its own core
        self._ex = cf.ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_worker_init, initargs=pin)
        self._ex.submit(os.getpid)  # start the workers now (spawn, imports, JAX): the caller's own set-up overlaps it

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` in one of the workers (a ``concurrent.futures.Future``); ``fn`` and
        ``args`` must pickle (a module-level function).  The Monte Carlo
        (:func:`jaxnav.monte_carlo.monte_carlo_filter`) sends its chunks of seeds this way."""
        return self._ex.submit(fn, *args)

    def run(self, inputs: FilterInputs, config: FilterConfig, noise: FilterNoise) -> FilterOutput:
        """Like :func:`run_many` (outputs as NumPy arrays)."""
        B = _batch_size(inputs)
        config = validate(inputs, config, noise, batched=True)
        host = jax.tree.map(np.asarray, (inputs, noise))
        parts = [p for p in np.array_split(np.arange(B), min(self.workers, B)) if len(p)]
        futs = [
            self._ex.submit(_worker_run, (jax.tree.map(lambda x: x[p[0] : p[-1] + 1], host[0]), config, host[1]))  # noqa: B023
            for p in parts
        ]
        outs = [f.result() for f in futs]
        return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)

    def close(self) -> None:
        self._ex.shutdown()

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---- unequal lengths -------------------------------------------------------------------------


def _pad_axis(x: np.ndarray, n: int, axis: int = 0, value: float = 0) -> np.ndarray:
    if x.shape[axis] == n:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, n - x.shape[axis])
    return np.pad(x, widths, constant_values=value)


def pad_sequences(seqs: Sequence[FilterInputs]) -> tuple[FilterInputs, np.ndarray]:
    """Stack sequences with different numbers of keyframes ``K_i`` (and IMU steps per interval
    ``L_i``, triplet feature slots ``M_i``) into one batch of shape ``K = max K_i``,
    ``L = max L_i``, ``M = max M_i``.

    Each keyframe interval is padded with ``dt = 0`` IMU steps (zero samples) at its end, each
    triplet with empty slots (mask false, pixels zero), and each sequence with keyframes that
    run no update (``do_seq = do_loop = False``, masks false, pixels zero) — never NaN: a
    ``dt = 0`` step changes neither state nor covariance and an empty slot enters no sum, so
    every real keyframe gives what the sequence gives alone.

    Returns:
        ``(inputs (B, ...), mask (B, K))`` with ``mask[b, k]`` true for real keyframes.
    """
    if not seqs:
        raise ValueError("need at least one sequence")
    Ks = [int(s.schedule.do_seq.shape[0]) for s in seqs]
    Ls = [int(s.dts.shape[0]) // (k - 1) for s, k in zip(seqs, Ks, strict=True)]
    for s, k, L in zip(seqs, Ks, Ls, strict=True):
        if k < 2 or s.dts.shape[0] != (k - 1) * L:
            raise ValueError(f"a sequence has {s.dts.shape[0]} IMU steps for {k} keyframes")
    K, L = max(Ks), max(Ls)
    M = max(int(s.schedule.seq_mask.shape[1]) for s in seqs)  # slots: jaxnav.sim.schedule.slot_width
    slotted = {"seq_uv", "seq_mask", "loop_uv", "loop_mask"}
    out = []
    for s, k, Li in zip(seqs, Ks, Ls, strict=True):
        s = jax.tree.map(np.asarray, s)

        def imu(x: np.ndarray, k: int = k, Li: int = Li) -> np.ndarray:
            x = x.reshape(k - 1, Li, *x.shape[1:])
            x = _pad_axis(_pad_axis(x, L, axis=1), K - 1, axis=0)
            return x.reshape((K - 1) * L, *x.shape[2:])

        sch = s.schedule
        sched = type(sch)(**{f: _pad_axis(_pad_axis(v, M, axis=1) if f in slotted else v, K)
                             for f, v in sch._asdict().items()})  # fmt: skip
        out.append(s._replace(dts=imu(s.dts), gyro=imu(s.gyro), accel=imu(s.accel), schedule=sched))
    stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *out)
    mask = np.arange(K)[None, :] < np.asarray(Ks)[:, None]
    return stacked, mask


# ---- Monte Carlo -----------------------------------------------------------------------------


__all__ = [
    "batch_mesh",
    "configure_host_devices",
    "local_rows",
    "pad_sequences",
    "run_many",
    "to_host",
    "WorkerPool",
]
