"""Strict reader for the numeric text tables of the datasets (CSV or whitespace separated).

Every problem is a :class:`DataError` naming the file and the 1-based line: a wrong column
count, a NaN, a value that does not parse, non-increasing time, an empty file.  With
``drop_bad_rows=True`` the offending rows are dropped instead and each is reported through
``warnings``.  Non-numeric lines at the *end* of a file (the MH_01 spreadsheet copy ends in
seven such lines) are skipped with one warning.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """Malformed or missing input data; the message names the file (and line) at fault."""


@dataclass
class Table:
    """Parsed rows: ``time`` as given (int ns or float s), ``values`` float64 ``(N, C-1)``."""

    path: Path
    time: np.ndarray
    values: np.ndarray
    lines: np.ndarray
    dropped: list[str] = field(default_factory=list)


def _parse_time(tok: str, time_unit: str) -> float | int:
    if time_unit == "ns":
        try:
            return int(tok)
        except ValueError:
            f = float(tok)  # e.g. 1.40363657975856E+018 in the re-saved MH_01 copy
            if not math.isfinite(f):
                raise
            return int(round(f))
    return float(tok)


def read_table(
    path: str | Path,
    *,
    columns: int,
    time_unit: str = "s",
    delimiter: str | None = ",",
    comment: tuple[str, ...] = ("#", "%"),
    drop_bad_rows: bool = False,
    what: str = "table",
    require_increasing: bool = True,
) -> Table:
    """Read a numeric table whose first column is time.

    Args:
        path: the file.
        columns: exact number of columns expected (time included).
        time_unit: ``"ns"`` (integer nanoseconds) or ``"s"`` (float seconds).
        delimiter: ``","`` or ``None`` for whitespace.
        comment: line prefixes to ignore (after stripping).
        drop_bad_rows: drop malformed / NaN / out-of-order rows and warn about each,
            instead of raising.
        what: a name for the error messages ("EuRoC IMU", ...).
        require_increasing: time must strictly increase (checked after drops).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what}: file not found: {path}")
    text = path.read_text(encoding="utf-8", errors="replace").splitlines()
    times: list[float | int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    dropped: list[str] = []
    pending_bad: list[tuple[int, str]] = []  # non-numeric lines, maybe a trailing block

    def bad(lineno: int, msg: str) -> None:
        full = f"{path}:{lineno}: {msg}"
        if not drop_bad_rows:
            raise DataError(f"{what}: {full} (pass drop_bad_rows=True to skip such rows)")
        dropped.append(full)

    for lineno, raw in enumerate(text, start=1):
        line = raw.strip()
        if not line or line.startswith(comment):
            continue
        toks = line.split(delimiter) if delimiter else line.split()
        toks = [t.strip() for t in toks]
        if delimiter and toks and toks[-1] == "" and len(toks) == columns + 1:
            toks = toks[:-1]  # trailing delimiter
        try:
            t = _parse_time(toks[0], time_unit)
            vals = [float(x) for x in toks[1:]]
        except (ValueError, IndexError):
            pending_bad.append((lineno, raw))
            continue
        if pending_bad:  # a non-numeric line followed by numeric ones: not a trailer
            ln, content = pending_bad[0]
            bad(ln, f"cannot parse {content.strip()[:60]!r} as {columns} numbers")
            pending_bad.clear()
        if len(toks) != columns:
            bad(lineno, f"expected {columns} columns, found {len(toks)}")
            continue
        if not all(math.isfinite(v) for v in vals) or not math.isfinite(float(t)):
            bad(lineno, "NaN or infinite value")
            continue
        if require_increasing and times and t <= times[-1]:
            bad(lineno, f"time {toks[0]} does not increase (previous row: {times[-1]})")
            continue
        times.append(t)
        rows.append(vals)
        lines.append(lineno)
    if pending_bad:
        first = pending_bad[0][0]
        warnings.warn(
            f"{what}: {path}: skipped {len(pending_bad)} trailing non-numeric line(s) from line {first}",
            stacklevel=2,
        )
    for msg in dropped:
        warnings.warn(f"{what}: dropped row {msg}", stacklevel=2)
    if not rows:
        raise DataError(f"{what}: {path}: no data rows (empty file or only comments)")
    time = np.asarray(times, dtype=np.int64 if time_unit == "ns" else np.float64)
    return Table(path, time, np.asarray(rows, dtype=np.float64), np.asarray(lines), dropped)


def ns_to_s(t_ns: np.ndarray) -> np.ndarray:
    """Integer nanoseconds to float64 seconds (exact integer part, then the fraction)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    sec = t_ns // 1_000_000_000
    return sec.astype(np.float64) + (t_ns - sec * 1_000_000_000).astype(np.float64) * 1e-9
