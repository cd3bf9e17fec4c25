"""Random three-view configurations for the constraint tests (NumPy, independent of jaxnav)."""

from __future__ import annotations

import numpy as np


def rot(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A random rotation matrix (Rodrigues, written out here)."""
    w = rng.normal(size=3) * scale
    th = np.linalg.norm(w)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def config(seed: int, n: int = 8, lever: bool = True, baseline: float = 1.0):
    """Three IMU poses looking roughly the same way at n points in front of all cameras.

    Returns ``(positions (3,3), C_bn (3,3,3), R_cb, lever_arm, X (n,3), y (n,3,2))`` with ``y``
    the exact normalized projections.
    """
    rng = np.random.default_rng(seed)
    R_cb = rot(rng, 0.3)
    lev = rng.normal(size=3) * 0.1 if lever else np.zeros(3)
    base_R = rot(rng)  # common camera orientation
    Rcams, cs = [], []
    for _ in range(3):
        Rc = base_R @ rot(rng, 0.05)
        cs.append(rng.normal(size=3) * baseline)
        Rcams.append(Rc)
    Rcams = np.array(Rcams)
    cs = np.array(cs)
    C = np.einsum("kij,jl->kil", Rcams, R_cb.T)  # C_k = R_k C_b^c
    p = cs - np.einsum("kij,j->ki", C, lev)
    depth = rng.uniform(4.0, 8.0, n)
    xy0 = rng.uniform(-0.4, 0.4, (n, 2))
    X = cs[0] + (Rcams[0] @ np.c_[xy0, np.ones(n)].T).T * depth[:, None]
    y = np.zeros((n, 3, 2))
    for k in range(3):
        Xc = (X - cs[k]) @ Rcams[k]
        y[:, k] = Xc[:, :2] / Xc[:, 2:3]
    return p, C, R_cb, lev, X, y
