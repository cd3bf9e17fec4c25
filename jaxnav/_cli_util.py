"""Helpers shared by the command-line entry points (``jaxnav.cli``, ``jaxnav.pipeline``,
``jaxnav.batch``): JAX set-up, the output folder rule, JSON encoding, tables."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def configure_jax(args: object | None = None) -> str | None:
    """:func:`jaxnav.jax_setup.configure_jax` with the command's ``--no-compile-cache``
    switch; returns the compilation-cache folder in use (reported in ``report.json``)."""
    from jaxnav.jax_setup import configure_jax as setup

    return setup(compile_cache=not getattr(args, "no_compile_cache", False))


def add_cache_argument(parser) -> None:  # noqa: ANN001
    """``--no-compile-cache`` (every command)."""
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use the persistent XLA compilation cache ($JAXNAV_CACHE_DIR, default ~/.cache/jaxnav/xla)",
    )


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


def print_table(rows: Sequence[Sequence[str]]) -> None:
    """Print rows as an aligned text table, the first row as its header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for k, r in enumerate(rows):
        print("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            print("  ".join("-" * w for w in widths))
