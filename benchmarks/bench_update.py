"""One IEKF update: structured (whitened information) form vs the dense innovation matrix.

n = 27 (15-state + two 6-D pose clones), r = 3 rows per feature, N = 10 ... 1000 features;
compile time, median run time of --repeats calls, and a NumPy version of the structured form.

A second table times two per-feature products of the update written as ``jnp.einsum``
against :mod:`jaxnav.smallmat` (fused elementwise sums; what the update uses), with NumPy's
``einsum`` on the same arrays: the rows=3 projection ``Qᵀ [r | H1 | H2 | H3 | D]``
(``(M, 4, 3)ᵀ × (M, 4, 52)``, MATH.md §6.6) and ``H̃_i P H̃_iᵀ`` (``(M, 3, 27)``, ``P (27, 27)``).

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_update.py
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
import numpy as np

from jaxnav.iekf import structured_update
from jaxnav.smallmat import mmt, tmm

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tests.reference.dense import dense_update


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
    products([32, 128, 512], args.repeats)


def products(sizes: list[int], repeats: int) -> None:
    """The second table (see the module docstring)."""
    import jax.numpy as jnp

    rng = np.random.default_rng(1)
    P = rng.normal(size=(27, 27))
    P = P @ P.T
    cases = {
        "projection": (
            lambda Q, X, P: jnp.einsum("fab,fac->fbc", Q, X),
            lambda Q, X, P: tmm(Q, X),
            lambda Q, X, P: np.einsum("fab,fac->fbc", Q, X),
        ),
        "H P Ht": (
            lambda Q, X, P: jnp.einsum("fri,ij,fsj->frs", X, P, X),
            lambda Q, X, P: mmt(X @ P, X),
            lambda Q, X, P: np.einsum("fri,ij,fsj->frs", X, P, X, optimize=True),
        ),
    }
    print(f"\nper-feature products, float64 (median of {repeats} calls)\n")
    head = ("product", "M", "einsum ms", "smallmat ms", "ratio", "NumPy ms", "max diff")
    print(" ".join(f"{h:>{w}s}" for h, w in zip(head, (12, 5, 10, 12, 7, 9, 9), strict=True)))
    print("-" * 72)
    for name, (f_ein, f_small, f_np) in cases.items():
        for M in sizes:
            Q = rng.normal(size=(M, 4, 3))
            X = rng.normal(size=(M, 4, 52)) if name == "projection" else rng.normal(size=(M, 3, 27))
            e, m = jax.jit(f_ein), jax.jit(f_small)
            _, te = timed(e, Q, X, P, repeats=repeats)
            _, tm = timed(m, Q, X, P, repeats=repeats)
            tn = []
            for _ in range(5):
                t0 = time.perf_counter()
                ref = f_np(Q, X, P)
                tn.append(time.perf_counter() - t0)
            diff = float(np.max(np.abs(np.asarray(m(Q, X, P)) - ref)))
            print(f"{name:>12s} {M:5d} {1e3 * te:10.3f} {1e3 * tm:12.3f} {te / tm:6.1f}x "
                  f"{1e3 * statistics.median(tn):9.3f} {diff:9.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
