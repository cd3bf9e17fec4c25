"""One JAX set-up for every entry point (CLI commands, worker processes, tests, benchmarks).

:func:`configure_jax` turns on float64, keeps XLA:CPU's Eigen single-threaded unless the user
set that flag (its multi-threaded pool was seen to deadlock on large vmapped scans on 2
cores), and switches on JAX's persistent compilation cache so that a second run of the same
configuration loads its programs from disk instead of compiling them.  The library itself
never calls it on import.

Cache folder: ``$JAXNAV_CACHE_DIR`` if set (``off`` or an empty value disables the cache),
else ``$XDG_CACHE_HOME/jaxnav/xla`` (default ``~/.cache/jaxnav/xla``).  The folder is shared
safely by concurrent processes (worker pools, pytest-xdist workers): a size limit is set,
which makes JAX guard every read and write with a file lock (``filelock``).  Every program is
cached, however fast it compiled (JAX's default keeps only those over 1 s): a command also
compiles many small programs (eager ``jnp`` calls, the schedule's helpers), and together they
cost seconds on every warm run otherwise (README, issue 15's goal table).
"""

from __future__ import annotations

import os
from pathlib import Path

#: the cache's size limit; JAX evicts the least recently used programs beyond it
CACHE_MAX_BYTES = 4 * 1024**3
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


def configure_jax(*, compile_cache: bool = True) -> str | None:
    """float64, single-threaded XLA:CPU Eigen (unless set) and the persistent compilation cache.

    Call before the first computation.  ``compile_cache=False`` (``--no-compile-cache``)
    leaves the cache off and sets ``JAXNAV_CACHE_DIR=off`` for child processes; otherwise the
    chosen folder is exported in ``JAXNAV_CACHE_DIR`` so that spawned workers use the same one.
    Returns the cache folder in use, or ``None``.
    """
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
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
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return str(folder)


__all__ = ["CACHE_MAX_BYTES", "cache_dir_from_env", "configure_jax", "default_cache_dir"]
