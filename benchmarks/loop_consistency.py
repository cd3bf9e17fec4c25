"""Loop-mode consistency of the filter by its loop prior (MATH.md §9.9-9.10, issue 35).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/loop_consistency.py --runs 200 --loop-prior schmidt``
(``--help`` for options; one process, so two priors can run side by side on the two cores,
each pinned with ``taskset -c``).

Scenario: ``paper-loop`` (215 s, 431 keyframes; the second pass from 107.5 s with 22 loop
triplets), seeds ``0 … runs−1``, loop mode (sequential updates in the first pass, loop triplets
in the second), the default filter with ``FilterConfig.loop_prior`` set.  It prints, per
method, the run- and time-averaged 15-state and yaw NEES, the second-pass NEES, the share of
keyframes from the first loop update on whose run-averaged NEES lies inside its per-time 99 %
band (``jaxnav.stats.nees_band``), the final position error (mean, median, runs above 1 m),
the position RMSE, the joint-test inflations, the state-space statistic per informed dof and
its prior inflations, and the updates with an indefinite joint prior; ``--json`` writes the
same with every run's final error.  Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from jaxnav.monte_carlo import run_filter_seeds
from jaxnav.sim import cached_world, get_preset
from jaxnav.stats import nees_band


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=24)
    ap.add_argument("--loop-prior", default="schmidt", choices=("schmidt", "full", "independent"))
    ap.add_argument("--methods", default="trifocal,epipolar")
    ap.add_argument("--gn-chart", default="local", choices=("local", "global"))
    ap.add_argument("--config", default="{}", help="JSON of further FilterConfig fields (regate_below, ...)")
    ap.add_argument("--json", default=None, help="write the table and every run's final error here")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    cfg = get_preset("paper-loop")
    t0 = time.perf_counter()
    kw = {**json.loads(args.config), "loop_prior": args.loop_prior, "gn_chart": args.gn_chart}
    res = run_filter_seeds(cfg, range(args.runs), tuple(args.methods.split(",")), ("loop",), filter_kw=kw)
    wall = time.perf_counter() - t0
    sch = cached_world(cfg)[0].schedule
    first = int(np.flatnonzero(np.asarray(sch.loop_valid) & (np.asarray(sch.kf_pass) > 0))[0])
    R = args.runs
    lo, hi = nees_band(15, R, 0.99)
    ylo, yhi = nees_band(1, R, 0.99)
    rows = {}
    for (_, m), st in res.items():
        nees, yaw = st.nees / R, st.nees_yaw / R
        a, ya = nees[first:], yaw[first:]
        fp = np.asarray(st.final_pos)
        rows[m] = {
            "nees": float(nees.mean()), "yaw": float(yaw.mean()), "nees_second_pass": float(a.mean()),
            "inside_band": float(np.mean((a >= lo) & (a <= hi))),
            "yaw_inside_band": float(np.mean((ya >= ylo) & (ya <= yhi))),
            "final_mean_m": float(fp.mean()), "final_median_m": float(np.median(fp)),
            "lost_runs": int(np.sum(fp > 1.0)), "pos_rmse_m": float(np.sqrt(np.mean(np.square(st.pos_rms)))),
            "joint_inflated": st.responses.get("inflated", 0),
            "state_per_dof": st.state_stat / st.state_dof if st.state_dof else float("nan"),
            "prior_inflated": st.prior_inflated, "negative_pivot_updates": st.negative_pivots,
            "final_m": [round(float(x), 4) for x in fp],
        }  # fmt: skip
    head = ("method", "NEES", "yaw", "2nd pass", "in band", "yaw band", "final mean", "median", ">1 m", "RMSE",
            "R infl.", "state/dof", "P infl.", "indef.")  # fmt: skip
    print(f"loop mode, loop_prior={args.loop_prior}, gn_chart={args.gn_chart}, {R} runs of paper-loop, {wall:.1f} s")
    print(" | ".join(head))
    for m, r in rows.items():
        print(" | ".join([m, f"{r['nees']:.2f}", f"{r['yaw']:.2f}", f"{r['nees_second_pass']:.2f}",
                          f"{100 * r['inside_band']:.0f} %", f"{100 * r['yaw_inside_band']:.0f} %",
                          f"{r['final_mean_m']:.3f}", f"{r['final_median_m']:.3f}", str(r["lost_runs"]),
                          f"{r['pos_rmse_m']:.3f}", str(r["joint_inflated"]), f"{r['state_per_dof']:.2f}",
                          str(r["prior_inflated"]), str(r["negative_pivot_updates"])]))  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"loop_prior": args.loop_prior, "gn_chart": args.gn_chart, "runs": R, "wall_s": wall,
                       "methods": rows}, f, indent=1)  # fmt: skip


if __name__ == "__main__":
    main()
