"""Trifocal residual + H + D for N features: jitted/vmapped JAX vs vectorized NumPy (analytic).

For each N: compile time, median time per call (``--repeats`` calls), time per feature, for
``rows=4`` (the paper's rows, ``jax.jacfwd``) and ``rows=3`` (SVD projection per feature),
and the same four-row residual and analytic Jacobians of MATH.md §11 in vectorized NumPy,
plus NumPy's batched SVD projection for rows=3.

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_constraints.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import jax

from jaxnav.jax_setup import configure_jax

configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from jaxnav import measurement_jacobians, trifocal_residual
from jaxnav.constraints import residual_and_jacobians
from tests.geometry import config
from tests.reference.numpy_filter import trifocal4


def numpy_trifocal(p, C, y, R_cb, lever, rows):
    """Vectorized NumPy: residual (N, 4) and analytic H1..H3 (N, 4, 15), D (N, 4, 6) of the
    test oracle (``tests.reference.numpy_filter.trifocal4``); ``rows=3`` projects with the SVD."""
    R = C @ R_cb
    c = p + np.einsum("kij,j->ki", C, lever)
    h, Hs, D = trifocal4(R, c, C @ lever, y)
    if rows == 3:
        u, _, _ = np.linalg.svd(D, full_matrices=False)
        QT = np.swapaxes(u[..., :3], 1, 2)
        return QT @ h[..., None], [QT @ H for H in Hs], QT @ D
    return h, Hs, D


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="10,50,100,200,500,1000")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print(f"trifocal residual + H + D, float64, jax {jax.__version__}, {jax.devices()[0].platform}\n")
    print(f"{'N':>5s} {'rows':>4s} {'compile s':>9s} {'JAX ms':>9s} {'us/feat':>8s} {'NumPy ms':>9s} {'ratio':>7s}")
    print("-" * 60)
    for N in (int(s) for s in args.sizes.split(",")):
        p, C, Rcb, lev, _, y = config(0, n=N)
        y = y + np.random.default_rng(1).normal(size=y.shape) * 1e-3
        for rows in (4, 3):

            @jax.jit
            def f(p, C, y, rows=rows, Rcb=Rcb, lev=lev):
                return residual_and_jacobians(trifocal_residual, p, C, y, R_cb=Rcb, lever_arm=lev, rows=rows)

            args_j = (jnp.asarray(p), jnp.asarray(C), jnp.asarray(y))
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args_j))
            comp = time.perf_counter() - t0
            ts = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(f(*args_j))
                ts.append(time.perf_counter() - t0)
            tj = statistics.median(ts)
            tn_list = []
            for _ in range(max(3, args.repeats // 4)):
                t0 = time.perf_counter()
                numpy_trifocal(p, C, y, Rcb, lev, rows)
                tn_list.append(time.perf_counter() - t0)
            tn = statistics.median(tn_list)
            print(f"{N:5d} {rows:4d} {comp:9.2f} {1e3 * tj:9.3f} {1e6 * tj / N:8.2f} {1e3 * tn:9.3f} {tn / tj:6.1f}x")
    # correctness of the NumPy reference against jaxnav (rows=4)
    p, C, Rcb, lev, _, y = config(0, n=50)
    h, Hs, D = numpy_trifocal(p, C, y + 1e-3, Rcb, lev, 4)
    H1, H2, H3, Dj = measurement_jacobians(trifocal_residual, p, C, y + 1e-3, R_cb=Rcb, lever_arm=lev, rows=4)
    err = max(float(np.abs(np.asarray(a) - b).max()) for a, b in zip((H1, H2, H3, Dj), (*Hs, D), strict=True))
    print(f"\nNumPy analytic vs jaxnav jacfwd, rows=4, N=50: max |Δ| = {err:.1e}")


if __name__ == "__main__":
    main()
