"""Helpers shared by the ``jaxnav`` commands: JAX set-up, the output folder rule, presets,
and what a command prints (its ``[jaxnav]`` lines and tables)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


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


def smooth_passes_arg(text: str) -> int:
    """``--smooth-passes N``: an integer ≥ 1, else argparse's usage error naming the option."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 (passes of the smoother), got {text!r}")
    return n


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


def say(msg: str, *, warning: bool = False) -> None:
    """One line of a command's output: ``[jaxnav] msg`` on stdout, flushed at once (progress
    of long work must show as it happens); ``warning``: ``[jaxnav] warning: msg`` on stderr."""
    if warning:
        print(f"[jaxnav] warning: {msg}", file=sys.stderr, flush=True)
    else:
        print(f"[jaxnav] {msg}", flush=True)


def timed_say(t0: float) -> Callable[[str], None]:
    """:func:`say` with the seconds since ``t0`` (``time.perf_counter()``) after each line."""
    return lambda msg: say(f"{msg} ({time.perf_counter() - t0:.1f} s)")


def print_table(rows: Sequence[Sequence[str]]) -> None:
    """Print rows as an aligned text table, the first row as its header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for k, r in enumerate(rows):
        print("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            print("  ".join("-" * w for w in widths))


def preset(name: str, duration: float | None) -> Any:
    """The :class:`~jaxnav.sim.SimConfig` preset ``name`` with ``--duration`` applied; a clear
    exit on bad values."""
    from jaxnav.sim import get_preset

    try:
        cfg = get_preset(name)
    except ValueError as e:
        raise SystemExit(f"jaxnav: {e}") from None
    if duration is not None:
        if duration <= 0:
            raise SystemExit("jaxnav: --duration must be positive")
        cfg = cfg.replace(duration=duration)
    return cfg


def build_world(cfg: Any) -> Any:
    """The preset's :class:`~jaxnav.sim.World` (cached); a clear exit if it cannot be built."""
    from jaxnav.sim import cached_world

    try:
        return cached_world(cfg)[0]
    except ValueError as e:
        raise SystemExit(f"jaxnav: {e}") from None


def preset_names() -> str:
    """The registered presets, for help texts (:data:`jaxnav.choices.PRESET_NAMES`: no JAX)."""
    from jaxnav.choices import PRESET_NAMES

    return ", ".join(PRESET_NAMES)
