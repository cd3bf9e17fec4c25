"""JSON encoding of the reports every command writes (``report.json``)."""

from __future__ import annotations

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


__all__ = ["json_default"]
