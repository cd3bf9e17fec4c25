"""The package's import rules (issue 16), read from the source with ``ast``:

* the estimator imports nothing from the sources, results or CLI above it;
* no module imports a private name (``_x``) of another module, nor a private module of
  another package.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "jaxnav"
ESTIMATOR = {"types", "ins", "discretize", "error_state", "constraints", "linearize", "update", "anchors", "iekf",
             "linalg", "filter", "stats", "rotations", "camera", "smallmat", "program_cache"}  # fmt: skip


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
                if top and top not in ESTIMATOR:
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
