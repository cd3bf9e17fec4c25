"""Smoother speed and memory against the flight length (issue 33: "215 s smoothed in ≤ 2 s
warm, excluding compile; linear in K, a table at 4 lengths").

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_smooth.py`` (``--help`` for options).

One ``paper-loop`` run (seed 0) cut to ``--durations`` seconds, sequential trifocal with the
smoother tape (``FilterConfig(smoother_tape=True)``), no persistent cache.  Per length it
prints the keyframes ``K``; the filter's warm time (median of ``--repeats`` calls); the RTS
pass (:func:`jaxnav.smooth.smooth`): compile (first call minus the warm median) and warm
median, ms per keyframe; the tape's bytes (the 27 × 27 prior and posterior covariances, Φ and
the clones per keyframe: what the smoother adds to a filter run's memory); and a plain-NumPy
RTS loop over the same tape (MATH.md §16's recursion, written here independently of
``jaxnav.smooth``) with its time and the largest difference of the smoothed positions.
Nothing is asserted; the goal is printed beside the table.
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
import numpy as np

from jaxnav.jax_setup import configure_jax

configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jaxnav.episodes.simulated import filter_inputs, filter_noise
from jaxnav.filter import run_filter
from jaxnav.rotations import so3_exp, so3_log
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.smooth import smooth
from jaxnav.types import FilterConfig
from jaxnav.update import POSE


def _median_s(fn, repeats: int) -> float:  # noqa: ANN001
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def numpy_rts(nav, nav_prior, tape) -> np.ndarray:  # noqa: ANN001
    """Smoothed keyframe positions ``(K, 3)`` by the RTS recursion of MATH.md §16 in NumPy
    (one Python loop, ``np.linalg.solve``), over the filter's tape."""
    p, C = np.asarray(nav.p), np.asarray(nav.C)
    pp, Cp = np.asarray(nav_prior.p), np.asarray(nav_prior.C)
    Pm, Pp, Phi = np.asarray(tape.P_prior), np.asarray(tape.P_post), np.asarray(tape.Phi)
    cp, cC = np.asarray(tape.clone_p), np.asarray(tape.clone_C).copy()
    K = p.shape[0]
    cC[:1] = np.eye(3)
    cC[:2, 1] = np.eye(3)
    vp = [np.array(x) for x in (nav.v, nav.ba, nav.bg)]
    vprior = [np.asarray(x) for x in (nav_prior.v, nav_prior.ba, nav_prior.bg)]
    # smoothed z_{K-1}: the filter's last posterior
    live = (p[-1], np.asarray(nav.v)[-1], C[-1], np.asarray(nav.ba)[-1], np.asarray(nav.bg)[-1])
    clones = (cp[-1].copy(), cC[-1].copy())
    P_s = Pp[-1]
    out = np.zeros((K, 3))
    out[-1] = p[-1]
    for k in range(K - 2, -1, -1):
        F = np.zeros((27, 27))
        F[:15, :15] = Phi[k + 1]
        F[15 + np.arange(6), np.asarray(POSE)] = 1.0
        F[21:27, 15:21] = np.eye(6)
        m = np.concatenate([np.ones(15), np.repeat([float(k + 1 >= 1), float(k + 1 >= 2)], 6)])
        e_live = np.concatenate([live[0] - pp[k + 1], live[1] - vprior[0][k + 1], so3_log(live[2] @ Cp[k + 1].T),
                                 live[3] - vprior[1][k + 1], live[4] - vprior[2][k + 1]])  # fmt: skip
        nxt_p = (p[k], cp[k, 0])
        nxt_C = (C[k], cC[k, 0])
        e_cl = [np.concatenate([clones[0][i] - nxt_p[i], so3_log(clones[1][i] @ nxt_C[i].T)]) for i in range(2)]
        e = np.concatenate([e_live, *e_cl]) * m
        Pmk = Pm[k + 1] + np.diag(1.0 - m)
        Pmk = 0.5 * (Pmk + Pmk.T)
        G = np.linalg.solve(Pmk, (Pp[k] @ F.T).T).T
        dz = G @ e
        live = (p[k] + dz[0:3], vp[0][k] + dz[3:6], so3_exp(dz[6:9]) @ C[k], vp[1][k] + dz[9:12], vp[2][k] + dz[12:15])
        clones = (
            np.stack([cp[k, 0] + dz[15:18], cp[k, 1] + dz[21:24]]),
            np.stack([so3_exp(dz[18:21]) @ cC[k, 0], so3_exp(dz[24:27]) @ cC[k, 1]]),
        )
        P_s = Pp[k] + G @ (P_s - Pm[k + 1]) @ G.T
        out[k] = live[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--durations", default="27,54,107.5,215", help="flight lengths, s")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    fc = FilterConfig(method="trifocal", smoother_tape=True)
    rows = []
    for dur in (float(x) for x in args.durations.split(",")):
        cfg = get_preset("paper-loop").replace(duration=dur)
        world = build_world(cfg)
        arrays = world_arrays(world)
        run = simulate_run(arrays, jax.random.PRNGKey(0), cfg)
        inputs = filter_inputs(world, arrays, run, "sequential")
        noise = filter_noise(cfg)
        out = jax.block_until_ready(run_filter(inputs, fc, noise))
        t_filter = _median_s(lambda: run_filter(inputs, fc, noise), args.repeats)  # noqa: B023
        t0 = time.perf_counter()
        sm = jax.block_until_ready(smooth(fc, out))
        first = time.perf_counter() - t0
        t_smooth = _median_s(lambda: smooth(fc, out).nav.p, args.repeats)  # noqa: B023
        assert out.tape is not None
        tape_bytes = sum(np.asarray(a).nbytes for a in jax.tree.leaves(out.tape))
        t0 = time.perf_counter()
        ref = numpy_rts(out.nav, out.nav_prior, out.tape)
        t_np = time.perf_counter() - t0
        K = int(out.nav.p.shape[0])
        diff = float(np.abs(ref - np.asarray(sm.nav.p)).max())
        rows.append((dur, K, t_filter, first - t_smooth, t_smooth, 1e3 * t_smooth / K, tape_bytes / 2**20, t_np, diff))
        print(f"{dur:g} s done", flush=True)
    print("\n| flight s | K | filter warm s | RTS compile s | RTS warm s | ms / keyframe | tape MiB | NumPy RTS s | "
          "max |Δp| m |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]:g} | {r[1]} | {r[2]:.3f} | {r[3]:.2f} | {r[4]:.4f} | {r[5]:.3f} | {r[6]:.2f} | {r[7]:.3f} | "
              f"{r[8]:.1e} |")  # fmt: skip
    print("\ngoal (issue 33): 215 s smoothed in ≤ 2 s warm, excluding compile; time and memory linear in K")


if __name__ == "__main__":
    main()
