"""Gravity in the local-level navigation frame (MATH.md §3.4): standard gravity, the WGS-84
normal gravity at a site, and the vector ``g^n`` in ENU or NED.

Plain Python and NumPy, no JAX: the readers take each dataset's site gravity from here, and
the INS (:mod:`jaxnav.ins`) its default.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

#: Standard gravity, m/s² (MATH.md O16: used in simulation).
G0 = 9.80665


def gravity_vector(g0: float = G0, frame: Literal["ENU", "NED"] = "ENU") -> np.ndarray:
    """Gravity ``g^n`` in a local-level frame: ``(0, 0, -g0)`` in ENU, ``(0, 0, +g0)`` in NED."""
    if frame == "ENU":
        return np.array([0.0, 0.0, -g0])
    if frame == "NED":
        return np.array([0.0, 0.0, g0])
    raise ValueError(f"frame must be 'ENU' or 'NED', got {frame!r}")


def normal_gravity(latitude_deg: float, height_m: float = 0.0) -> float:
    """WGS-84 normal gravity (Somigliana) with a free-air correction, m/s² (MATH.md §3.4).

    ``γ(L) = 9.7803253359 (1 + 0.00193185265241 sin²L) / sqrt(1 − 0.00669437999 sin²L)``,
    times ``1 − 2h/R`` with ``R = 6 371 000 m``.
    """
    s2 = math.sin(math.radians(latitude_deg)) ** 2
    gamma = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / math.sqrt(1.0 - 0.00669437999 * s2)
    return gamma * (1.0 - 2.0 * height_m / 6_371_000.0)
