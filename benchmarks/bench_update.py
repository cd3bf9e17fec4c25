"""One IEKF update: structured (whitened information) form vs the dense innovation matrix.

n = 27 (15-state + two 6-D pose clones), r = 3 rows per feature, N = 10 ... 1000 features;
compile time, median run time of --repeats calls, and a NumPy version of the structured form.

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_update.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags  # noqa: E402

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import jax  # noqa: E402

from jaxnav.jax_setup import configure_jax  # noqa: E402

configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
import numpy as np  # noqa: E402

from jaxnav.iekf import structured_update  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tests.reference.dense import dense_update  # noqa: E402


def numpy_structured(P, H, z, R):
    L = np.linalg.cholesky(R)
    Ht = np.linalg.solve(L, H)
    zt = np.linalg.solve(L, z[..., None])[..., 0]
    A = np.einsum("fri,frj->ij", Ht, Ht)
    b = np.einsum("fri,fr->i", Ht, zt)
    n = P.shape[0]
    Pp = np.linalg.solve(np.eye(n) + P @ A, P)
    IKH = np.eye(n) - Pp @ A
    return Pp @ b, IKH @ P @ IKH.T + Pp @ A @ Pp


def timed(f, *args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    comp = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return comp, statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="10,50,100,200,500,1000")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    n, r = 27, 3
    rng = np.random.default_rng(0)
    A0 = rng.normal(size=(n, n))
    P = A0 @ A0.T / n + 0.1 * np.eye(n)
    s = jax.jit(structured_update)
    d = jax.jit(dense_update)
    print(f"IEKF update, n = {n}, r = {r}, float64, jax {jax.__version__}\n")
    print(
        f"{'N':>5s} {'struct ms':>10s} {'dense ms':>10s} {'dense/struct':>12s} "
        f"{'NumPy struct ms':>16s} {'compile s':>10s}"
    )
    print("-" * 70)
    for N in (int(x) for x in args.sizes.split(",")):
        H = rng.normal(size=(N, r, n))
        B = rng.normal(size=(N, r, r))
        R = np.einsum("fij,fkj->fik", B, B) + 0.5 * np.eye(r)
        z = rng.normal(size=(N, r))
        cs, ts = timed(s, P, H, z, R, repeats=args.repeats)
        _, td = timed(d, P, H, z, R, repeats=max(3, args.repeats // 3))
        tn = []
        for _ in range(5):
            t0 = time.perf_counter()
            numpy_structured(P, H, z, R)
            tn.append(time.perf_counter() - t0)
        print(
            f"{N:5d} {1e3 * ts:10.3f} {1e3 * td:10.3f} {td / ts:11.1f}x {1e3 * statistics.median(tn):16.3f} {cs:10.2f}"
        )


if __name__ == "__main__":
    main()
