"""The one writer of the reports every command leaves (``report.json``, a batch's per-sequence
reports and summaries): JSON with NumPy values, written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def json_default(o: object) -> object:
    """``json.dump(default=...)``: NumPy scalars and arrays, tuples; anything else as text."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple | list):
        return list(o)
    return str(o)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename, so
    that a reader (or a resumed batch) never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    """``report`` as indented JSON at ``path`` (NumPy values by :func:`json_default`), atomically."""
    write_text_atomic(path, json.dumps(report, indent=2, default=json_default) + "\n")


__all__ = ["json_default", "write_report", "write_text_atomic"]
