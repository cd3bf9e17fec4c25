"""One JAX set-up for every entry point (CLI commands, worker processes, tests, benchmarks).

:func:`configure_jax` turns on float64, sets jaxnav's XLA:CPU flags (:func:`set_cpu_flags`)
and switches on JAX's persistent compilation cache so that a second run of the same
configuration loads its programs from disk instead of compiling them.  The library itself
never calls it on import.

XLA:CPU flags (:data:`CPU_FLAGS`, each set only where ``XLA_FLAGS`` does not name it already):

* ``--xla_cpu_multi_thread_eigen=false``: Eigen's multi-threaded pool was seen to deadlock on
  large vmapped scans on 2 cores.
* ``--xla_cpu_use_xnnpack=false --xla_cpu_experimental_ynn_fusion_type=``: no XNNPACK/YNNPACK
  library calls for dots and elementwise fusions.  The filter's operands are tiny (3-vectors,
  15×15 and 27×27 matrices, a few hundred feature slots); a library call per such op costs
  more than XLA's own emitted loop (``benchmarks/bench_cpu_flags.py`` compares the flag
  sets; its figures are in ``docs/performance.md``).
* ``--xla_cpu_use_fusion_emitters=false``: XLA's elemental IR emitter for the loop fusions
  instead of the MLIR fusion emitters.  The filter's programs hold hundreds of small
  fusions; emitting them through MLIR took a third to a half of their compile time, and the
  run time moved by a few per cent at most, either way (``benchmarks/bench_compile.py`` and
  the same benchmark; ``docs/performance.md``).
* ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=`` :data:`SMALL_LOOP_BYTES`:
  XLA:CPU runs a program as a sequence of thunks, one per fused op, and a ``while`` loop
  dispatches its body's thunks on every iteration.  A loop that accesses fewer bytes than
  the threshold (by XLA's cost analysis) and holds no custom call (LAPACK) is instead
  compiled into one kernel.  Each IMU step of the INS loop between two keyframes is 80
  thunks of a few hundred flops each; as one kernel the INS-only run is about twice as fast.  The small
  dense loops of the update (:mod:`jaxnav.linalg`) go the same way; the INS loop stays
  below the threshold for 100 to 400 IMU steps per keyframe.  XLA's default threshold hoists
  none of them.  At 1 MB it also hoists the update's Gauss-Newton loop (its bytes grow with
  the feature slots: it stays a loop of thunks from 12 slots up), at 10 MB the keyframe scan
  as well; the 215 s filter then compiles 1.5× longer and runs 15 % slower.  A user who names
  ``xla_backend_extra_options`` in ``XLA_FLAGS`` replaces this option with theirs.

The flags take effect only before JAX starts its CPU backend, and they are part of the
persistent cache's key (programs compiled under other flags are not reused).

Worker processes (:func:`claim_core`): the Monte Carlo workers and
:class:`jaxnav.batch.WorkerPool` each pin themselves to one core of the parent's CPU set
before JAX starts (``tests/conftest.py`` pins the pytest-xdist workers the same way: the
warm suite 4 min 24 s → 3 min 38 s).  XLA:CPU sizes its thread pool by the process's CPU
affinity and runs independent thunks of a program on it; for the filter's small ops that
buys nothing and costs spinning threads.  Measured (215 s
``paper-loop`` trifocal, warm, 2 cores): one process 0.37 s wall with 0.53 s of CPU, pinned
0.366 s with 0.37 s of CPU; two processes at once 0.57 s each unpinned, 0.366 s each pinned.
A worker is pinned only when the parent's CPU set has a core for every worker;
``JAXNAV_PIN_WORKERS=0`` turns it off.  The parent process is never pinned (its compiles use
every core).

Cache folder: ``$JAXNAV_CACHE_DIR`` if set (``off`` or an empty value disables the cache),
else ``$XDG_CACHE_HOME/jaxnav/xla`` (default ``~/.cache/jaxnav/xla``).  Every program is
cached, however fast it compiled (JAX's default keeps only those over 1 s): a command also
compiles many small programs (eager ``jnp`` calls, the schedule's helpers), and together they
cost seconds on every warm run otherwise (README, issue 15's goal table).

Size limit: :func:`trim_cache` keeps the folder under :data:`CACHE_MAX_BYTES`, deleting the
least recently used programs, at most once per :data:`TRIM_INTERVAL_S` (a stamp file, shared
by every process).  JAX's own limit (``jax_compilation_cache_max_size``) is left off on
purpose: with it, JAX lists and stats every file of the folder, and reads each one's access
stamp, on *every* write, so a cold run that fills the folder with thousands of small programs
pays a quadratic cost (measured: one rotation test file's first test 7.9 s in an empty folder,
58.8 s in a folder of 8000 entries).  Without the limit JAX takes no file lock; concurrent
processes (worker pools, pytest-xdist workers) still share the folder: each entry has its own
file, and a half-written entry that another process reads is reported by JAX as a warning and
compiled again.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

#: the cache's size limit (bytes); :func:`trim_cache` deletes the least recently used programs beyond it
CACHE_MAX_BYTES = 4 * 1024**3
#: a process trims the cache folder only when no process did in this many seconds
TRIM_INTERVAL_S = 3600.0
_TRIM_STAMP = ".jaxnav-trimmed"
_DISABLED = ("", "off", "0", "none", "false")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/jaxnav/xla`` (``~/.cache/jaxnav/xla`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxnav" / "xla"


def cache_dir_from_env() -> Path | None:
    """The cache folder ``$JAXNAV_CACHE_DIR`` asks for (``None``: disabled), else the default."""
    value = os.environ.get("JAXNAV_CACHE_DIR")
    if value is None:
        return default_cache_dir()
    return None if value.strip().lower() in _DISABLED else Path(value).expanduser()


#: XLA:CPU compiles a ``while`` loop that accesses fewer bytes than this (its cost analysis)
#: and holds no custom call into one kernel (module docstring)
SMALL_LOOP_BYTES = 100_000

#: XLA:CPU flags jaxnav sets (see the module docstring): flag name -> value
CPU_FLAGS: dict[str, str] = {
    "xla_cpu_multi_thread_eigen": "false",
    "xla_cpu_use_xnnpack": "false",
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_use_fusion_emitters": "false",
    "xla_backend_extra_options": f"xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}",
}


def set_cpu_flags(flags: dict[str, str] | None = None) -> str:
    """Append ``flags`` (default :data:`CPU_FLAGS`) to ``$XLA_FLAGS``, each one only where
    ``XLA_FLAGS`` does not name it already (the user's choice wins); returns the new value.
    Call before JAX starts its backend: later, XLA does not read the variable again."""
    current = os.environ.get("XLA_FLAGS", "")
    named = {f.lstrip("-").split("=", 1)[0] for f in current.split()}
    extra = [f"--{k}={v}" for k, v in (CPU_FLAGS if flags is None else flags).items() if k not in named]
    os.environ["XLA_FLAGS"] = " ".join([current.strip(), *extra]).strip()
    return os.environ["XLA_FLAGS"]


def configure_jax(*, compile_cache: bool = True) -> str | None:
    """float64, jaxnav's XLA:CPU flags (:func:`set_cpu_flags`) and the persistent compilation
    cache.

    Call before the first computation.  ``compile_cache=False`` (``--no-compile-cache``)
    leaves the cache off and sets ``JAXNAV_CACHE_DIR=off`` for child processes; otherwise the
    chosen folder is exported in ``JAXNAV_CACHE_DIR`` so that spawned workers use the same one.
    Returns the cache folder in use, or ``None``.
    """
    set_cpu_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    folder = cache_dir_from_env() if compile_cache else None
    if folder is None:
        os.environ["JAXNAV_CACHE_DIR"] = "off"
        return None
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["JAXNAV_CACHE_DIR"] = str(folder)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", -1)  # no per-write scan (module docstring)
    trim_cache(folder)
    return str(folder)


def trim_cache(folder: Path, max_bytes: int = CACHE_MAX_BYTES, *, interval_s: float = TRIM_INTERVAL_S) -> int:
    """Delete the least recently used entries of the compilation cache ``folder`` until it
    holds at most ``max_bytes``; returns the bytes deleted.  Skipped (0) when any process
    trimmed the folder less than ``interval_s`` seconds ago (the stamp file's time).

    "Recently used" is the later of a file's access and modification times (and of JAX's
    ``-atime`` stamp, written when JAX's own size limit was on); an entry's ``-atime`` stamp
    goes with it.  Files that vanish meanwhile (another process trimming) are skipped."""
    import time

    stamp = folder / _TRIM_STAMP
    now = time.time()
    try:
        if now - stamp.stat().st_mtime < interval_s:
            return 0
    except FileNotFoundError:
        pass
    try:
        stamp.touch()
    except OSError:
        return 0  # a read-only cache: nothing to trim
    entries = []
    for p in folder.glob("*-cache"):
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        used = max(st.st_atime, st.st_mtime)
        atime = p.with_name(p.name[: -len("-cache")] + "-atime")
        try:
            used = max(used, int.from_bytes(atime.read_bytes(), "little") / 1e9)
        except (FileNotFoundError, OSError):
            pass
        entries.append((used, st.st_size, p, atime))
    total = sum(size for _, size, _, _ in entries)
    removed = 0
    for _, size, p, atime in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        p.unlink(missing_ok=True)
        atime.unlink(missing_ok=True)
        total -= size
        removed += size
    return removed


#: ``JAXNAV_PIN_WORKERS`` values that turn worker pinning off
_NO_PIN = ("0", "off", "false", "no")


def worker_cores(workers: int) -> list[int] | None:
    """The cores ``workers`` processes pin themselves to, one each: the first ``workers`` of
    this process's CPU set, or ``None`` (no pinning) when the set has fewer cores, the
    platform cannot pin (no ``os.sched_setaffinity``), or ``JAXNAV_PIN_WORKERS`` is off."""
    if os.environ.get("JAXNAV_PIN_WORKERS", "1").strip().lower() in _NO_PIN:
        return None
    if not hasattr(os, "sched_getaffinity") or not hasattr(os, "sched_setaffinity"):
        return None
    cores = sorted(os.sched_getaffinity(0))
    return cores[:workers] if workers >= 1 and len(cores) >= workers else None


def claim_core(counter: Any, cores: list[int] | None) -> int | None:
    """Pin this (spawned worker) process to the next free core of ``cores``
    (:func:`worker_cores`); ``counter`` is a ``multiprocessing`` ``Value("i")`` shared by
    the workers of one pool, which hands out the cores in turn.  Call before JAX starts its
    backend (a process pool's ``initializer``): XLA sizes its thread pool then.  Returns the
    core, or ``None`` when ``cores`` is ``None``."""
    if not cores:
        return None
    with counter.get_lock():
        i = counter.value
        counter.value = i + 1
    core = cores[i % len(cores)]
    os.sched_setaffinity(0, {core})
    return core


__all__ = [
    "CACHE_MAX_BYTES",
    "CPU_FLAGS",
    "SMALL_LOOP_BYTES",
    "TRIM_INTERVAL_S",
    "cache_dir_from_env",
    "claim_core",
    "configure_jax",
    "default_cache_dir",
    "set_cpu_flags",
    "trim_cache",
    "worker_cores",
]
