"""Traced programs kept on disk across processes (issue 15): ``jax.jit`` without re-tracing.

JAX's persistent compilation cache (:func:`jaxnav.jax_setup.configure_jax`) skips XLA's
compile on a warm run, but every new process still traces and lowers the Python function
again: seconds for the filter, tens of seconds for the gradient of a tuning loss.
:func:`persistent_jit` wraps a function like ``jax.jit`` and, where a compilation cache
folder is configured, also keeps the *traced* program: the first call with a given key
traces it once with :func:`jax.export.export`, writes the serialized StableHLO under
``<cache folder>/programs/``, and every later call in any process deserializes it
(milliseconds) and runs it through ``jax.jit`` (whose compile then hits the compilation
cache).

The key of a program is a SHA-256 over

* the wrapper's name and the ``repr`` of every static argument (frozen dataclasses of
  plain values: :class:`~jaxnav.types.FilterConfig`, :class:`~jaxnav.tune.TuneConfig`),
* the pytree structure and the abstract value (shape, dtype, weak type) of every other
  argument,
* the code of every module of the ``jaxnav`` package (:func:`source_digest`: editing its
  code invalidates every program; docstrings and comments do not count),
* the versions of jax and jaxlib, and the JAX options that change tracing
  (``jax_enable_x64``, default matmul precision, ...).

So the wrapped function must depend only on its arguments and on jaxnav's code: no array
values closed over, no other mutable global state.  Falls back to plain ``jax.jit``

* when no compilation cache folder is configured (the library alone writes no files), or
  ``$JAXNAV_PROGRAM_CACHE=off``,
* when an argument is a tracer (the call sits inside another ``jit``, ``grad`` or
  ``vmap``: the caller's program is traced anyway),
* when exporting or loading fails (a warning says why; the result is the same).

Concurrent processes (worker pools, pytest-xdist workers) may write the same program: each
writes a temporary file and renames it into place, so a reader sees a whole file or none.
The folder is kept under :data:`MAX_BYTES` by deleting the least recently used programs.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import json
import os
import pickle
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["MAX_BYTES", "is_concrete", "on_host", "persistent_jit", "program_dir", "source_digest"]

#: size limit of the programs folder (bytes); the least recently used programs go beyond it
MAX_BYTES = 512 * 1024**2
_SUFFIX = ".jaxprog"
_OFF = ("off", "0", "none", "false")
_MEMO_ENTRIES = 4000  # file digests kept in sources.json
#: JAX options that change what a function traces to (part of every key)
_TRACE_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                  "jax_numpy_dtype_promotion", "jax_default_prng_impl", "jax_threefry_partitionable")  # fmt: skip


def program_dir() -> Path | None:
    """``<compilation cache folder>/programs``, or ``None`` when no compilation cache folder
    is configured (``jax_compilation_cache_dir``, set by :func:`jaxnav.jax_setup.configure_jax`)
    or ``$JAXNAV_PROGRAM_CACHE`` is ``off`` (traced programs not kept; compiled ones still are)."""
    if os.environ.get("JAXNAV_PROGRAM_CACHE", "").strip().lower() in _OFF:
        return None
    folder = getattr(jax.config, "jax_compilation_cache_dir", None)
    return Path(folder) / "programs" if folder else None


def _code_digest(source: bytes, filename: str) -> str:
    """SHA-256 of a module's syntax tree without docstrings."""
    tree = ast.parse(source, filename=filename)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            if isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]  # type: ignore[attr-defined]
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest()


@functools.cache
def source_digest(memo_file: Path | None = None) -> str:
    """SHA-256 of the code of every ``.py`` file of the ``jaxnav`` package: its path and its
    syntax tree without docstrings (comments, docstrings and line numbers do not count; any
    other edit does).  ``memo_file``: a JSON file mapping each file's SHA-256 to its tree's
    digest, so that only changed files are parsed again."""
    root = Path(__file__).resolve().parent
    memo: dict[str, str] = {}
    if memo_file is not None:
        try:
            memo = json.loads(memo_file.read_text())
        except (OSError, ValueError):
            memo = {}
    h = hashlib.sha256()
    now: dict[str, str] = {}
    for p in sorted(root.rglob("*.py")):
        source = p.read_bytes()
        raw = hashlib.sha256(source).hexdigest()
        now[raw] = memo[raw] if raw in memo else _code_digest(source, str(p))
        h.update(str(p.relative_to(root)).encode())
        h.update(now[raw].encode())
    if memo_file is not None and not now.keys() <= memo.keys():
        for raw, digest in memo.items():  # other checkouts sharing the folder keep theirs, up to a bound
            if len(now) >= _MEMO_ENTRIES:
                break
            now.setdefault(raw, digest)
        try:
            _write_atomic(memo_file, json.dumps(now).encode())
        except OSError:
            pass
    return h.hexdigest()


def _environment() -> str:
    import jaxlib

    opts = ",".join(f"{k}={getattr(jax.config, k, None)!r}" for k in _TRACE_OPTIONS)
    return f"jax={jax.__version__};jaxlib={jaxlib.__version__};{opts};backend={jax.default_backend()}"


def _aval(x: Any) -> jax.ShapeDtypeStruct:
    a = jax.typeof(x)
    return jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)


def _key(folder: Path, name: str, static: dict[str, Any], in_tree: Any, avals: Sequence[jax.ShapeDtypeStruct]) -> str:
    h = hashlib.sha256()
    for part in (name, repr(sorted(static.items())), str(in_tree),
                 ";".join(f"{a.shape}{a.dtype}{'w' if a.weak_type else ''}" for a in avals),
                 source_digest(folder / "sources.json"), _environment()):  # fmt: skip
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the program from a shared cache's other users
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _evict(folder: Path, max_bytes: int) -> None:
    """Delete the least recently used programs until the folder holds at most ``max_bytes``."""
    files = []
    for p in folder.glob(f"*{_SUFFIX}"):
        try:
            st = p.stat()
        except FileNotFoundError:  # another process evicted it
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(s for _, s, _ in files)
    for _, size, p in sorted(files):
        if total <= max_bytes:
            break
        p.unlink(missing_ok=True)
        total -= size


class _Program:
    """A deserialized (or freshly exported) program: ``jax.jit`` of its ``call``."""

    def __init__(self, exported: jax.export.Exported, out_tree: Any) -> None:
        self.exported = exported
        self.call = jax.jit(exported.call)
        self.out_tree = out_tree

    def __call__(self, leaves: list[Any]) -> Any:
        return jax.tree.unflatten(self.out_tree, self.call(*_commit(leaves)))


def _commit(leaves: list[Any]) -> list[Any]:
    """Every JAX array among ``leaves`` committed to the device(s) it is on (no copy).

    The program's outputs are committed arrays (they carry the exported program's shardings),
    and ``jax.jit`` lowers a call whose arguments are committed to another module than the
    same call with uncommitted ones (``SingleDeviceSharding`` in place of an unspecified
    sharding), which the compilation cache does not match: a loop that feeds a program's
    outputs back into it (the tuning step's parameters and optimizer state) compiled its
    program twice, once for the first call and once for the second (measured 48.8 s and
    37.8 s for a 3 s ``mems-loop`` step).  NumPy leaves stay as they are (committing them
    to one device could clash with a caller's sharded arrays)."""
    return [jax.device_put(x, x.sharding) if isinstance(x, jax.Array) and not x.committed else x for x in leaves]


def persistent_jit(
    fun: Callable[..., Any], *, static_argnames: Sequence[str] = (), name: str | None = None
) -> Callable[..., Any]:
    """``jax.jit(fun, static_argnames=...)`` whose traced programs persist across processes.

    ``fun`` takes named parameters only (no ``*args``/``**kwargs``), passed positionally or
    by keyword; ``static_argnames`` are hashed by ``repr``, the others are traced.  See the
    module docstring for the key, the fall-backs and what ``fun`` may depend on.  The returned
    function has ``.plain`` (the plain ``jax.jit`` of ``fun``: ``.trace``, ``.lower``) and
    ``.cache_size()`` (programs held in this process, both paths).
    """
    static_argnames = tuple(static_argnames)
    jitted = jax.jit(fun, static_argnames=static_argnames)
    label = name or f"{fun.__module__}.{fun.__qualname__}"
    signature = inspect.signature(fun)
    memo: dict[str, _Program] = {}

    @functools.wraps(fun)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        folder = program_dir()
        if folder is None:
            return jitted(*args, **kwargs)
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        named = dict(bound.arguments)  # every argument by name (fun takes no *args/**kwargs)
        static = {k: named.pop(k) for k in static_argnames}
        leaves, in_tree = jax.tree.flatten(named)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return jitted(*args, **kwargs)
        avals = [_aval(x) for x in leaves]
        key = _key(folder, label, static, in_tree, avals)
        prog = memo.get(key)
        if prog is None:
            path = folder / f"{key}{_SUFFIX}"
            prog = _load(path)
            if prog is None:
                prog, why = _export(fun, static, in_tree, avals, path)
                if prog is None:
                    out = jitted(*args, **kwargs)  # a mistake in the call raises here, as without the cache
                    warnings.warn(f"jaxnav: the traced program of {label} is not kept on disk ({why}); "
                                  "it ran with plain jax.jit", stacklevel=2)  # fmt: skip
                    return out
            memo[key] = prog
        return prog(leaves)

    wrapper.plain = jitted  # type: ignore[attr-defined]
    wrapper.cache_size = lambda: len(memo) + jitted._cache_size()  # type: ignore[attr-defined]
    return wrapper


def _load(path: Path) -> _Program | None:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    try:
        n = int.from_bytes(data[:8], "little")
        out_tree = pickle.loads(data[8 : 8 + n])
        exported = jax.export.deserialize(bytearray(data[8 + n :]))
        os.utime(path)  # recently used: kept by the eviction
    except Exception as e:  # noqa: BLE001 - a damaged or foreign file: trace again
        warnings.warn(f"jaxnav: could not load the cached program {path} ({type(e).__name__}: {e}); "
                      "tracing it again", stacklevel=3)  # fmt: skip
        return None
    return _Program(exported, out_tree)


def _export(
    fun: Callable[..., Any], static: dict[str, Any], in_tree: Any, avals: list[jax.ShapeDtypeStruct], path: Path
) -> tuple[_Program | None, str]:
    """Trace ``fun`` with :func:`jax.export.export`, write it to ``path``; ``(program, "")``,
    or ``(None, why)`` when it cannot be exported or serialized."""
    out_trees: list[Any] = []

    def flat(*leaves: Any) -> list[Any]:
        out, tree = jax.tree.flatten(fun(**jax.tree.unflatten(in_tree, leaves), **static))
        out_trees.append(tree)
        return out

    limit = jax.config.jax_traceback_in_locations_limit  # type: ignore[attr-defined]
    try:
        # op names but no file:line in the program's locations: otherwise an edit that only
        # moves lines gives another module, whose compile the compilation cache misses
        jax.config.update("jax_traceback_in_locations_limit", 0)
        try:
            exported = jax.export.export(jax.jit(flat))(*avals)
        finally:
            jax.config.update("jax_traceback_in_locations_limit", limit)
        blob = pickle.dumps(out_trees[-1])
        data = len(blob).to_bytes(8, "little") + blob + bytes(exported.serialize())
    except Exception as e:  # noqa: BLE001 - an unexportable op, a missing serializer, or a bad call
        return None, f"{type(e).__name__}: {e}"
    try:
        _write_atomic(path, data)
        _evict(path.parent, MAX_BYTES)
    except OSError as e:
        warnings.warn(f"jaxnav: could not write the cached program {path} ({e})", stacklevel=3)
    return _Program(exported, out_trees[-1]), ""


# ---- host glue that needs no program -----------------------------------------------------


def is_concrete(*xs: object) -> bool:
    """Whether none of ``xs`` is a tracer (the caller is not inside ``jit``/``grad``/``vmap``)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def on_host(fn: Callable[..., Any], *xs: Any) -> Any:
    """``fn(np, *xs)`` in NumPy on the host, the result moved to the device in one
    ``jax.device_put``, for concrete ``xs``; ``fn(jnp, *xs)`` when any of them is a tracer or
    a typed PRNG key.

    For host glue (gathers, slices, ``diff``) in front of a compiled program: an eager ``jnp``
    op, and ``jnp.asarray`` of a NumPy array, each compile or load a small program of its own
    (in a warm process, a compilation-cache read each: issue 15); NumPy and one ``device_put``
    need none."""
    keys = any(jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key) for x in xs)
    if keys or not is_concrete(*xs):  # typed PRNG keys have no NumPy form
        return fn(jnp, *xs)
    return jax.device_put(fn(np, *(np.asarray(x) for x in xs)))
