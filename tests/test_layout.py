"""The package's import rules (issue 16), read from the source with ``ast``:

* the estimator imports nothing from the sources, results or CLI above it (only itself and
  the ground floor);
* the ground floor imports only itself; readers, simulator and front end only the ground
  floor and their own package;
* no module imports a private name (``_x``) of another module, nor a private module of
  another package;
* no module re-exports another module's names (issue 34): one import path per name, so a
  module's ``__all__`` lists only what it defines, and no ``from jaxnav... import`` is kept
  unused under a ``noqa: F401``.  A package's ``__init__`` (its public face) may collect
  the names of its modules;
* no import circle between modules, counting the imports inside functions too (only
  ``TYPE_CHECKING`` blocks are left out: they never run).
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "jaxnav"
ESTIMATOR = {"choices", "types", "ins", "discretize", "error_state", "constraints", "linearize", "update", "anchors",
             "iekf", "linalg", "filter", "stats", "rotations", "camera", "smallmat", "program_cache", "gauss_newton",
             "smooth", "consistency"}  # fmt: skip
#: the ground floor (issue 34 item 3): data types, geometry and infrastructure that every room
#: may stand on; it imports only itself
GROUND = {"choices", "types", "rotations", "camera", "truth", "gravity", "error_state", "program_cache",
          "jax_setup"}  # fmt: skip
#: the rooms that make data (readers, simulator, image front end): the ground floor and their own package only
DATA_ROOMS = ("datasets", "sim", "vision")
#: the results rooms: metrics and reports, which read Episodes and filter outputs, never readers
RESULTS = ("metrics", "stats", "reports", "plots", "results", "evaluate")


def _modules() -> dict[str, tuple[ast.Module, str]]:
    """Every module of the package: its syntax tree and the package it belongs to."""
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        name = ".".join(p for p in rel.parts if p != "__init__")
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        out[name] = (ast.parse(path.read_text(), str(path)), package)
    return out


def _imports(tree: ast.Module) -> list[tuple[str, list[str], int]]:
    """``(module, names, line)`` of every ``from jaxnav... import ...`` and ``import jaxnav...``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxnav"):
            found.append((node.module, [a.name for a in node.names], node.lineno))
        elif isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("jaxnav")]
    return found


def test_the_estimator_imports_nothing_from_above():
    bad = []
    for name, (tree, _) in _modules().items():
        parts = name.split(".")
        if len(parts) < 2 or parts[1] not in ESTIMATOR:
            continue
        for mod, names, line in _imports(tree):
            targets = [mod] if mod != "jaxnav" else [f"jaxnav.{n}" for n in names]
            for t in targets:
                top = t.split(".")[1] if "." in t else ""
                if top and top not in ESTIMATOR | GROUND:
                    bad.append(f"{name}:{line} imports {t}")
    assert not bad, bad


def _top(module: str) -> str:
    """``jaxnav.x.y`` -> ``x`` (``jaxnav`` itself -> ``""``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_readers_simulator_and_front_end_stand_on_the_ground_floor():
    """No wrong-way arrow (issue 34 item 3): the ground floor imports only itself, and the
    readers, the simulator and the front end import only the ground floor and their own
    package (not the estimator, the preparation or the results rooms, nor each other); the
    results rooms import no reader, simulator or front end."""
    bad = []
    for name, (tree, _) in _modules().items():
        top = _top(name)
        for mod, names, line in _imports(tree):
            targets = [mod] if mod != "jaxnav" else [f"jaxnav.{n}" for n in names]
            for t in targets:
                if top in GROUND and _top(t) not in GROUND:
                    bad.append(f"{name}:{line} imports {t}")
                elif top in DATA_ROOMS and _top(t) not in GROUND | {top}:
                    bad.append(f"{name}:{line} imports {t}")
                elif top in RESULTS and _top(t) in DATA_ROOMS:  # results read Episodes, never readers
                    bad.append(f"{name}:{line} imports {t}")
    assert not bad, bad


def test_no_private_names_across_modules():
    bad = []
    for name, (tree, package) in _modules().items():
        for mod, names, line in _imports(tree):
            if mod == name:
                continue
            mod_package = mod.rsplit(".", 1)[0]
            if mod.split(".")[-1].startswith("_") and not package.startswith(mod_package):
                bad.append(f"{name}:{line} imports the private module {mod}")
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{name}:{line} imports the private name {mod}.{n}")
    assert not bad, bad


def _defined(tree: ast.Module) -> set[str]:
    """Names a module defines at its top level (functions, classes, assignments)."""
    out: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out.add(node.name)
        elif isinstance(node, ast.Assign):
            out |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out.add(node.target.id)
    return out


def test_no_re_export_shims():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        if path.name == "__init__.py":
            continue
        text = path.read_text()
        tree = ast.parse(text, str(path))
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
            ):
                names = [e.value for e in node.value.elts if isinstance(e, ast.Constant)]  # type: ignore[attr-defined]
                bad += [
                    f"{path.name}: __all__ lists {n!r}, defined elsewhere" for n in names if n not in _defined(tree)
                ]
        for i, line in enumerate(text.splitlines(), 1):
            if line.lstrip().startswith("from jaxnav") and "noqa: F401" in line:
                bad.append(f"{path.name}:{i}: an unused jaxnav import kept for re-export")
    assert not bad, "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    """Module → the package modules it imports (at any depth of its code, except under
    ``if TYPE_CHECKING:``)."""
    mods = _modules()
    out: dict[str, set[str]] = {}
    for name, (tree, _) in mods.items():
        skip = {id(m) for n in ast.walk(tree) if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)
                for m in ast.walk(n)}  # fmt: skip
        deps: set[str] = set()
        for n in ast.walk(tree):
            if id(n) in skip:
                continue
            if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("jaxnav") and n.level == 0:
                for a in n.names:
                    sub = f"{n.module}.{a.name}"
                    deps.add(sub if sub in mods else n.module)
            elif isinstance(n, ast.Import):
                deps |= {a.name for a in n.names if a.name.startswith("jaxnav")}
        out[name] = {d for d in deps if d in mods and d != name}
    return out


def test_no_import_circles():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycles.append([*stack[stack.index(w) :], w])
            elif w not in state:
                visit(w)
        stack.pop()
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v)
    assert not cycles, "import circles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_cli_parsers_start_no_jax():
    """``jaxnav --help`` (issue 34 item 8): building every parser imports neither JAX nor a
    module that needs it; the choices come from :mod:`jaxnav.choices`."""
    import subprocess
    import sys

    code = (
        "import sys, jaxnav.cli; jaxnav.cli.build_parser(); "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'cv2', 'optax', 'matplotlib')); "
        "print(heavy); sys.exit(1 if heavy else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_public_names_resolve_and_presets_match_their_names():
    import jaxnav
    from jaxnav.choices import PRESET_NAMES
    from jaxnav.sim.presets import PRESETS

    assert tuple(PRESETS) == PRESET_NAMES
    for name in jaxnav.__all__:
        assert getattr(jaxnav, name) is not None, name
    assert sorted(jaxnav.__all__) == sorted(set(jaxnav.__all__))


def _jaxnav_names_used(tree: ast.Module) -> list[tuple[str, str, int]]:
    """``(module, attribute, line)`` of every jaxnav name a script uses: ``from M import x``
    and ``alias.x`` where ``alias`` is a jaxnav module (``import jaxnav.m as alias``,
    ``from jaxnav import m as alias``)."""
    import importlib

    alias, used = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            alias.update({a.asname or a.name: a.name for a in node.names if a.name.startswith("jaxnav")})
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxnav"):
            for a in node.names:
                try:
                    importlib.import_module(f"{node.module}.{a.name}")
                    alias[a.asname or a.name] = f"{node.module}.{a.name}"
                except ImportError:
                    used.append((node.module, a.name, node.lineno))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in alias:
            used.append((alias[node.value.id], node.attr, node.lineno))
    return used


def test_benchmarks_and_notebooks_name_only_what_exists():
    """The scripts outside the test suite (``benchmarks/``, the notebooks' code cells) name
    only jaxnav attributes that exist: a module move (issue 34's shims) broke four benchmarks
    once, and nothing ran them."""
    import importlib
    import json

    root = PKG.parent
    sources = {p.name: p.read_text() for p in sorted((root / "benchmarks").glob("*.py"))}
    for nb in sorted((root / "notebooks").glob("*.ipynb")):
        cells = json.loads(nb.read_text())["cells"]
        code = ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]
        lines = [line for c in code for line in c.splitlines() if not line.lstrip().startswith(("%", "!"))]
        sources[nb.name] = "\n".join(lines)
    assert len(sources) > 10, sorted(sources)
    missing = []
    for name, text in sources.items():
        for module, attr, line in _jaxnav_names_used(ast.parse(text, name)):
            if not hasattr(importlib.import_module(module), attr):
                missing.append(f"{name}:{line}: {module}.{attr}")
    assert not missing, missing


def test_the_episode_type_stands_above_no_builder():
    """Issue 34 item 1: :class:`jaxnav.episodes.episode.Episode` is in a module that imports only
    the ground floor, so that the builders (``episodes.simulated``, ``episodes.real``) and the
    results that read an episode all import it, and it imports none of them."""
    tree, _ = _modules()["jaxnav.episodes.episode"]
    bad = [f"{mod}:{line}" for mod, _, line in _imports(tree) if _top(mod) not in GROUND]
    assert not bad, bad
    # and the builders of the wing are where the README's layout table says
    assert {"jaxnav.episodes.simulated", "jaxnav.episodes.real", "jaxnav.episodes.load",
            "jaxnav.episodes.keyframes", "jaxnav.episodes.features"} <= set(_modules())  # fmt: skip
