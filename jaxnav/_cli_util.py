"""Helpers shared by the command-line entry points (``jaxnav.cli``, ``jaxnav.pipeline``,
``jaxnav.batch``): JAX set-up, the output folder rule, JSON encoding, tables."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def configure_jax() -> None:
    """float64 on; and, unless the user set it, single-threaded Eigen in XLA:CPU, whose
    multi-threaded pool can deadlock on large vmapped scans (seen here with 200 vmapped INS
    runs on 2 cores).  Must run before JAX creates its CPU client."""
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    import jax

    jax.config.update("jax_enable_x64", True)


def prepare_out(out: Path, force: bool) -> None:
    """Create ``out``; refuse (``SystemExit`` with a message) a file, or a non-empty folder
    unless ``force``: nothing a user has is overwritten without asking."""
    if out.exists() and not out.is_dir():
        raise SystemExit(f"jaxnav: --out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise SystemExit(
            f"jaxnav: output folder {out} is not empty; choose another --out or pass --force "
            "to overwrite the files jaxnav writes there"
        )
    out.mkdir(parents=True, exist_ok=True)


def json_default(o: object) -> object:
    """``json.dump(default=...)``: NumPy scalars and arrays, tuples; anything else as text."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple | list):
        return list(o)
    return str(o)


def print_table(rows: list[tuple[str, ...]]) -> None:
    """Print rows as an aligned text table, the first row as its header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for k, r in enumerate(rows):
        print("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            print("  ".join("-" * w for w in widths))
