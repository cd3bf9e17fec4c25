"""Where the real data lives: ``$JAXNAV_DATA``, else ``../shared/data`` beside the repository."""

from __future__ import annotations

import os
from pathlib import Path

from jaxnav.datasets._table import DataError


def data_root(root: str | Path | None = None) -> Path:
    """The data folder: ``root`` if given, else ``$JAXNAV_DATA``, else ``../shared/data``
    beside the repository root (or beside the current directory).

    Raises :class:`DataError` naming the places it looked when none exists.
    """
    if root is not None:
        cands = [Path(root)]
    elif os.environ.get("JAXNAV_DATA"):
        cands = [Path(os.environ["JAXNAV_DATA"])]
    else:
        repo = Path(__file__).resolve().parents[2]
        cands = [repo.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]
    for c in cands:
        if c.is_dir():
            return c
    raise DataError(
        "real data folder not found; looked in "
        + ", ".join(str(c) for c in cands)
        + " (set JAXNAV_DATA to the folder holding euroc_imu_groundtruth/ etc.)"
    )
