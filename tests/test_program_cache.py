"""jaxnav.program_cache: traced programs kept on disk give plain ``jax.jit``'s results and
are not traced again by a new wrapper (a new process's view of the same folder)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxnav.program_cache as pc


@dataclass(frozen=True)
class Opts:
    power: int = 2
    shift: float = 0.5


TRACES: list[int] = []


def poly(x: jax.Array, scale: jax.Array, opts: Opts) -> dict[str, jax.Array]:
    TRACES.append(1)  # runs only while tracing
    y = scale * jnp.sin(x) ** opts.power + opts.shift
    return {"y": y, "s": jnp.sum(y), "eigh": jnp.linalg.eigh(jnp.outer(x[:3], x[:3]) + jnp.eye(3))[0]}


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(pc, "program_dir", lambda: tmp_path)
    TRACES.clear()
    return tmp_path


def _same(a: dict, b: dict) -> bool:
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def test_a_second_wrapper_loads_the_program_without_tracing(folder):
    x, s = jnp.linspace(0.0, 1.0, 7), jnp.asarray(2.0, dtype=float)
    first = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    a = first(x, s, opts=Opts())
    assert len(TRACES) == 1 and len(list(folder.glob("*.jaxprog"))) == 1
    again = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")  # fresh memo: a new process
    b = again(x, scale=s, opts=Opts())
    assert len(TRACES) == 1  # loaded, not traced
    # the same call once more is served from memory: no new program, no trace
    n = again.cache_size()
    again(x, s, Opts())
    assert again.cache_size() == n and len(TRACES) == 1
    assert _same(a, b) and _same(a, jax.jit(poly, static_argnames="opts")(x, s, opts=Opts()))


def test_the_key_follows_shapes_dtypes_statics_and_tree(folder):
    f = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    x, s = jnp.linspace(0.0, 1.0, 7), jnp.asarray(2.0, dtype=float)
    f(x, s, opts=Opts())
    f(jnp.linspace(0.0, 1.0, 8), s, opts=Opts())  # shape
    f(x.astype(jnp.float32), s, opts=Opts())  # dtype
    f(x, 2.0, opts=Opts())  # a weakly typed scalar (s is a strong float64)
    f(x, s, opts=Opts(power=3))  # a static field
    assert len(TRACES) == 5 and len(list(folder.glob("*.jaxprog"))) == 5
    # each key its own program: the static field took effect (XLA's sin and NumPy's differ by rounding)
    np.testing.assert_allclose(f(x, s, opts=Opts(power=3))["y"], 2.0 * np.sin(np.asarray(x)) ** 3 + 0.5, rtol=1e-14)


def test_tracers_and_unexportable_functions_fall_back_to_plain_jit(folder):
    f = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    x = jnp.linspace(0.0, 1.0, 7)
    g = jax.grad(lambda s: f(x, s, opts=Opts())["s"])(jnp.asarray(2.0, dtype=float))  # inside grad: plain jit
    assert float(g) == pytest.approx(float(jnp.sum(jnp.sin(x) ** 2)), rel=1e-12)
    assert not list(folder.glob("*.jaxprog"))

    def with_callback(x: jax.Array) -> jax.Array:
        return jax.pure_callback(np.cos, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    h = pc.persistent_jit(with_callback, name="t.cb")
    with pytest.warns(UserWarning, match="not kept on disk"):
        np.testing.assert_allclose(h(x), np.cos(np.asarray(x)))
    with pytest.raises(TypeError):  # a bad call raises what plain jit raises, not an export error
        h(x, 1.0)


def test_a_damaged_file_is_traced_again(folder):
    f = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    x, s = jnp.linspace(0.0, 1.0, 7), jnp.asarray(2.0, dtype=float)
    a = f(x, s, opts=Opts())
    (path,) = folder.glob("*.jaxprog")
    path.write_bytes(path.read_bytes()[:100])
    g = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    with pytest.warns(UserWarning, match="could not load"):
        b = g(x, s, opts=Opts())
    assert _same(a, b) and len(TRACES) == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rewritten whole: the next wrapper loads it silently
        pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")(x, s, opts=Opts())


def test_eviction_keeps_the_most_recent_programs(tmp_path):
    import os

    for i in range(5):
        p = tmp_path / f"{i}{pc._SUFFIX}"
        p.write_bytes(b"x" * 100)
        os.utime(p, (1000 + i, 1000 + i))
    pc._evict(tmp_path, 250)
    assert sorted(p.name for p in tmp_path.glob(f"*{pc._SUFFIX}")) == [f"3{pc._SUFFIX}", f"4{pc._SUFFIX}"]


def test_no_cache_folder_means_plain_jit_and_no_files(tmp_path, monkeypatch):
    monkeypatch.setattr(pc, "program_dir", lambda: None)
    f = pc.persistent_jit(poly, static_argnames=("opts",), name="t.poly")
    x = jnp.linspace(0.0, 1.0, 7)
    out = f(x, jnp.asarray(2.0, dtype=float), opts=Opts())
    np.testing.assert_allclose(out["y"], 2.0 * np.sin(np.asarray(x)) ** 2 + 0.5, rtol=1e-15)
    assert not list(tmp_path.iterdir())


def test_the_code_digest_ignores_docstrings_and_comments_but_not_code():
    base = b'"""Module."""\n\ndef f(x):\n    """Doc."""\n    return x + 1\n'
    same = (
        b'"""Another text."""\n\n# a comment\n\n\ndef f(x):\n'
        b'    """Other doc, more lines.\n\n    """\n    return x + 1  # note\n'
    )
    d = pc._code_digest(base, "m.py")
    assert pc._code_digest(same, "m.py") == d
    assert pc._code_digest(base.replace(b"x + 1", b"x + 2"), "m.py") != d
    assert pc._code_digest(base.replace(b'    """Doc."""\n', b""), "m.py") == d


def test_source_digest_memo_parses_only_changed_files(tmp_path, monkeypatch):
    memo = tmp_path / "sources.json"
    pc.source_digest.cache_clear()
    d = pc.source_digest(memo)
    assert memo.exists()
    calls: list[str] = []
    real = pc._code_digest
    monkeypatch.setattr(pc, "_code_digest", lambda src, fn: calls.append(fn) or real(src, fn))
    pc.source_digest.cache_clear()
    assert pc.source_digest(memo) == d and not calls  # every file's digest came from the memo
    pc.source_digest.cache_clear()


def test_program_dir_follows_the_compilation_cache_and_the_switch(monkeypatch):
    folder = jax.config.jax_compilation_cache_dir  # conftest's configure_jax set it
    assert folder and pc.program_dir() == __import__("pathlib").Path(folder) / "programs"
    monkeypatch.setenv("JAXNAV_PROGRAM_CACHE", "off")
    assert pc.program_dir() is None


def _halve(x: jax.Array) -> jax.Array:
    return jnp.cos(x) * 0.5


# the same computation, defined lines further down: a code edit that only moves lines


def _halve_moved(x: jax.Array) -> jax.Array:
    return jnp.cos(x) * 0.5


def test_exported_programs_carry_no_file_lines(folder):
    """A program's locations keep op names but no file:line, so that an edit which only moves
    lines re-traces to the same module (the compilation cache then still holds its compile);
    the caller's location setting is restored."""
    limit = jax.config.jax_traceback_in_locations_limit
    x = jnp.linspace(0.0, 1.0, 5)
    in_tree = jax.tree.structure({"x": x})
    avals = [jax.ShapeDtypeStruct(x.shape, x.dtype)]
    texts = []
    for fun in (_halve, _halve_moved):
        prog, why = pc._export(fun, {}, in_tree, avals, folder / f"{fun.__name__}.jaxprog")
        assert prog is not None, why
        loaded = pc._load(folder / f"{fun.__name__}.jaxprog")
        assert loaded is not None
        np.testing.assert_array_equal(np.asarray(loaded([x])), np.asarray(_halve(x)))
        texts.append(loaded.exported.mlir_module())
    assert texts[0] == texts[1]
    assert "test_program_cache.py" not in texts[0] and "cos" in texts[0]
    assert jax.config.jax_traceback_in_locations_limit == limit


def step(x: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
    return x + 0.1 * v, 0.9 * v + jnp.sin(x)


def test_a_loop_that_feeds_outputs_back_compiles_once(folder):
    """The program's outputs are committed arrays; the first call's arguments (``jnp.asarray``)
    are not.  ``jax.jit`` lowers the two to different modules, so without committing the
    arguments a loop like the tuning step's compiled its program a second time at step 2."""
    compiles: list[str] = []

    def listen(event: str, duration: float, **kw: object) -> None:
        if "backend_compile" in event:
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    f = pc.persistent_jit(step, name="t.step")
    x, v = jnp.linspace(0.0, 1.0, 5), jnp.ones(5)
    assert not x.committed
    x, v = f(x, v)  # traced, exported and compiled
    first = len(compiles)
    assert first >= 1 and x.committed
    for _ in range(3):
        x, v = f(x, v)
    assert len(compiles) == first, compiles
    ref = jax.jit(step)
    xr, vr = jnp.linspace(0.0, 1.0, 5), jnp.ones(5)
    for _ in range(4):
        xr, vr = ref(xr, vr)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(xr))
