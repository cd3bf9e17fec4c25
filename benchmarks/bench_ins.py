"""INS + 15-state covariance propagation over 43,000 steps (215 s at 200 Hz), float64.

Prints compile time, run time (median of --repeats runs) for jaxnav's scan with full and
diagonal covariance output and with the Van Loan path, a plain NumPy loop of the same
computation (closed-form Φ and Q_d, P ← Φ P Φᵀ + Q_d) in the same process, the ratio, and a
FLOP-count estimate of the physical limit from a measured single-thread DGEMM rate.

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_ins.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import jax

from jaxnav.jax_setup import configure_jax

configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
import jax.numpy as jnp
import numpy as np

from jaxnav.gravity import G0
from jaxnav.ins import run_ins
from jaxnav.types import ImuNoise, NavState


def numpy_reference(nav0, P0, t, gyro, accel, noise: ImuNoise) -> tuple[np.ndarray, np.ndarray]:
    """The same mechanization and closed-form propagation, one step at a time in NumPy."""
    g = np.array([0.0, 0.0, -G0])
    p, v, C = np.array(nav0.p), np.array(nav0.v), np.array(nav0.C)
    ba, bg = np.array(nav0.ba), np.array(nav0.bg)
    P = np.array(P0)
    qa, qg, qba, qbg = (float(s) ** 2 for s in (noise.sigma_a, noise.sigma_g, noise.sigma_ba, noise.sigma_bg))
    I3 = np.eye(3)
    out_p = np.empty((len(t), 3))
    out_P = np.empty((len(t), 15))
    out_p[0], out_P[0] = p, np.diag(P)
    for j in range(len(t) - 1):
        dt = t[j + 1] - t[j]
        w = (gyro[j] - bg) * dt
        th = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        if th > 1e-8:
            E = I3 + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        else:
            E = I3 + K + 0.5 * K @ K
        Cn = C @ E
        f = accel[j] - ba
        Cm = 0.5 * (C + Cn)
        vn = v + (Cm @ f + g) * dt
        p = p + 0.5 * (v + vn) * dt
        v, C = vn, Cn
        u = Cm @ f
        A = -np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
        AAt = u @ u * I3 - np.outer(u, u)
        AC = A @ Cm
        Z = np.zeros((3, 3))
        d2, d3, d4, d5, d6, d7 = dt**2, dt**3, dt**4, dt**5, dt**6, dt**7
        Phi = np.block([
            [I3, dt * I3, 0.5 * d2 * A, -0.5 * d2 * Cm, -(d3 / 6) * AC],
            [Z, I3, dt * A, -dt * Cm, -0.5 * d2 * AC],
            [Z, Z, I3, Z, -dt * Cm],
            [Z, Z, Z, I3, Z],
            [Z, Z, Z, Z, I3],
        ])  # fmt: skip
        pp = (qa * d3 / 3 + qba * d5 / 20) * I3 + (qg * d5 / 20 + qbg * d7 / 252) * AAt
        pv = (qa * d2 / 2 + qba * d4 / 8) * I3 + (qg * d4 / 8 + qbg * d6 / 72) * AAt
        pphi = (qg * d3 / 6 + qbg * d5 / 30) * A
        pa = -(qba * d3 / 6) * Cm
        pg = -(qbg * d4 / 24) * AC
        vv = (qa * dt + qba * d3 / 3) * I3 + (qg * d3 / 3 + qbg * d5 / 20) * AAt
        vphi = (qg * d2 / 2 + qbg * d4 / 8) * A
        va = -(qba * d2 / 2) * Cm
        vg = -(qbg * d3 / 6) * AC
        phiphi = (qg * dt + qbg * d3 / 3) * I3
        phig = -(qbg * d2 / 2) * Cm
        Qd = np.block([
            [pp, pv, pphi, pa, pg],
            [pv.T, vv, vphi, va, vg],
            [pphi.T, vphi.T, phiphi, Z, phig],
            [pa.T, va.T, Z, qba * dt * I3, Z],
            [pg.T, vg.T, phig.T, Z, qbg * dt * I3],
        ])  # fmt: skip
        P = Phi @ P @ Phi.T + Qd
        P = 0.5 * (P + P.T)
        out_p[j + 1], out_P[j + 1] = p, np.diag(P)
    return out_p, out_P


def dgemm_rate() -> float:
    """Measured single-thread float64 matmul rate, FLOP/s (NumPy/OpenBLAS, n = 512)."""
    a = np.random.default_rng(0).standard_normal((512, 512))
    a @ a
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        a @ a
        ts.append(time.perf_counter() - t0)
    return 2 * 512**3 / min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=43_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--numpy-repeats", type=int, default=3)
    args = ap.parse_args()

    n = args.steps + 1
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.005
    gyro = rng.normal(0.0, 0.1, (n, 3))
    accel = rng.normal(0.0, 0.3, (n, 3)) + [0.0, 0.0, G0]
    nav0 = NavState(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), jnp.eye(3), jnp.zeros(3), jnp.zeros(3))
    noise = ImuNoise(1e-3, 3e-5, 1e-4, 1e-6)
    P0 = jnp.diag(jnp.full(15, 1e-4))
    t_j, g_j, a_j = jnp.asarray(t), jnp.asarray(gyro), jnp.asarray(accel)

    rows = []
    results = {}
    for label, kw in (
        ("jaxnav scan, closed form, full P", dict(method="closed_form", cov_output="full")),
        ("jaxnav scan, closed form, diag P", dict(method="closed_form", cov_output="diag")),
        ("jaxnav scan, Van Loan expm, diag P", dict(method="van_loan", cov_output="diag")),
    ):
        t0 = time.perf_counter()
        out = run_ins(nav0, P0, t_j, g_j, a_j, noise, **kw)
        jax.block_until_ready(out)
        compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = run_ins(nav0, P0, t_j, g_j, a_j, noise, **kw)
            jax.block_until_ready(out)
            ts.append(time.perf_counter() - t0)
        results[label] = out
        rows.append((label, compile_s, statistics.median(ts), len(ts)))

    ts = []
    for _ in range(args.numpy_repeats):
        t0 = time.perf_counter()
        ref_p, ref_P = numpy_reference(nav0, P0, t, gyro, accel, noise)
        ts.append(time.perf_counter() - t0)
    np_time = statistics.median(ts)
    rows.append(("NumPy per-step loop (same math)", float("nan"), np_time, len(ts)))

    diag = results["jaxnav scan, closed form, diag P"]
    dp = float(np.abs(np.asarray(diag.nav.p) - ref_p).max())
    dP = float(np.abs(np.asarray(diag.P) - ref_P).max() / np.abs(ref_P).max())

    # Φ P Φᵀ by Φ's 9 × 12 coupling block (jaxnav.discretize.apply_coupling: two products of 9 × 15
    # entries, 12 multiply-adds each), assembling N and Q_d (~10 FLOP per entry), mechanization
    flops_per_step = 2 * 2 * 9 * 15 * 12 + (9 * 12 + 15**2) * 10 + 300
    peak = dgemm_rate()
    limit = flops_per_step * args.steps / peak

    print(f"\nINS + covariance propagation, {args.steps} steps, float64, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}\n")  # fmt: skip
    print(f"{'variant':40s} {'compile s':>10s} {'run s (median)':>15s} {'runs':>5s} {'vs NumPy':>9s} {'us/step':>8s}")
    print("-" * 92)
    for label, c, r, k in rows:
        ratio = np_time / r
        cs = f"{c:10.2f}" if c == c else f"{'-':>10s}"
        print(f"{label:40s} {cs} {r:15.4f} {k:5d} {ratio:8.1f}x {1e6 * r / args.steps:8.2f}")
    print(f"\nagreement with NumPy: max |Δp| = {dp:.2e} m, max rel |ΔP_diag| = {dP:.2e}")
    print(f"FLOP estimate: {flops_per_step} FLOP/step -> {flops_per_step * args.steps / 1e9:.2f} GFLOP; "
          f"measured DGEMM peak {peak / 1e9:.1f} GFLOP/s (1 thread) -> physical limit {limit:.4f} s")  # fmt: skip
    best = min(r for label, _, r, _ in rows if label.startswith("jaxnav"))
    print(
        f"best jaxnav / limit = {best / limit:.1f}x (the loop body is one XLA kernel, jaxnav.jax_setup's "
        "small-loop option; its loops over 9 x 15 and 15 x 15 entries run at about the scalar multiply-add rate)"
    )


if __name__ == "__main__":
    main()
