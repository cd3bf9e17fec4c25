"""Ground truth at arbitrary times: the one place that interpolates a dataset's truth.

Readers deliver :class:`~jaxnav.types.GroundTruth` at the truth system's own times (VICON,
Leica, motion capture); keyframes, camera frames and loop checks need it at other times.
:func:`interpolate_truth` gives it there: position by a cubic spline through the truth
samples (C², so its derivative is a usable velocity where the dataset has none), attitude by
slerp between the bracketing samples (:func:`jaxnav.rotations.quat_wxyz_slerp`), velocity and
biases linearly where the dataset has them.  A time whose bracketing truth samples are more
than ``max_gap`` apart (TUM-VI occlusions) or that lies outside the truth span is flagged
invalid.  All NumPy float64; frames as in MATH.md §1 (n: navigation, b: body).

Used by real-data preparation (:mod:`jaxnav.episodes.real`, :mod:`jaxnav.episodes.features`) and the
synthetic observations along a real trajectory (:mod:`jaxnav.sim.along`); it imports only
types and rotations, so readers, the simulator and the results can all stand on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxnav.rotations import quat_wxyz_slerp, quat_wxyz_to_dcm
from jaxnav.types import GroundTruth


@dataclass
class TruthAt:
    """Ground truth interpolated at times ``t (T,)``.

    Attributes:
        t: the query times, s (dataset clock).
        p: ``(T, 3)`` position in n, m.
        v: ``(T, 3)`` velocity in n, m/s (the dataset's, else the spline derivative).
        C: ``(T, 3, 3)`` ``C_b^n``.
        ba, bg: ``(T, 3)`` biases where the dataset has them, else ``None``.
        valid: ``(T,)`` bool: inside the truth span, bracketing samples at most ``max_gap`` apart.
    """

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    C: np.ndarray
    ba: np.ndarray | None
    bg: np.ndarray | None
    valid: np.ndarray


def interpolate_truth(truth: GroundTruth, t: np.ndarray, *, max_gap: float = 0.1) -> TruthAt:
    """Ground truth at times ``t (T,)`` s (see the module docstring); ``max_gap``: s."""
    from scipy.interpolate import CubicSpline

    t = np.asarray(t, dtype=np.float64)
    tg = np.asarray(truth.t, dtype=np.float64)
    if len(tg) < 4:
        raise ValueError(f"interpolate_truth: need at least 4 ground-truth samples, got {len(tg)}")
    j = np.clip(np.searchsorted(tg, t, side="right") - 1, 0, len(tg) - 2)
    inside = (t >= tg[0] - 1e-9) & (t <= tg[-1] + 1e-9)
    valid = inside & (tg[j + 1] - tg[j] <= max_gap + 1e-9)
    s = np.clip((t - tg[j]) / (tg[j + 1] - tg[j]), 0.0, 1.0)
    tq = np.clip(t, tg[0], tg[-1])
    spline = CubicSpline(tg, truth.p, axis=0)
    p = spline(tq)
    if truth.v is not None:
        v = truth.v[j] + s[:, None] * (truth.v[j + 1] - truth.v[j])
    else:
        v = spline(tq, 1)
    q = quat_wxyz_slerp(truth.q_wxyz[j], truth.q_wxyz[j + 1], s)
    C = quat_wxyz_to_dcm(q)

    def lin(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else x[j] + s[:, None] * (x[j + 1] - x[j])

    return TruthAt(t, p, v, C, lin(truth.ba), lin(truth.bg), valid)
