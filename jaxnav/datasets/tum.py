"""Reader of TUM trajectory files (``t tx ty tz qx qy qz qw``, the format of TUM RGB-D, evo
and jaxnav's own trajectory outputs, :func:`jaxnav.metrics.write_tum`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxnav.datasets._table import DataError, read_table


def read_tum(path: str | Path, *, drop_bad_rows: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM trajectory file ``t tx ty tz qx qy qz qw`` (``#`` comments allowed).

    Returns ``(t (N,) s, p (N, 3) m, q_xyzw (N, 4))``, the quaternion **scalar last** as in
    the file and normalized; ``jaxnav.rotations.quat_xyzw_to_wxyz`` gives jaxnav's order.
    Malformed input raises :class:`jaxnav.datasets.DataError` naming the file and line
    (wrong column count, NaN, time not increasing, quaternion norm not 1 within 1e-2).
    """
    tab = read_table(path, columns=8, time_unit="s", delimiter=None, drop_bad_rows=drop_bad_rows,
                     what="TUM trajectory")  # fmt: skip
    q = tab.values[:, 3:7]
    nrm = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(nrm - 1.0) > 1e-2)[0]
    if len(bad):
        raise DataError(
            f"TUM trajectory: {tab.path}:{tab.lines[bad[0]]}: quaternion norm {nrm[bad[0]]:.4f}, expected 1"
        )
    return tab.time, tab.values[:, 0:3], q / nrm[:, None]
