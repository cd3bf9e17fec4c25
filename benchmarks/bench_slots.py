"""ATE and update time against the number of feature slots on real images (EuRoC MH_05 part 1).

The shared ``euroc_MH05_images_part1`` (146 real cam0 frames, 14.5 s) through ``jaxnav run``'s
own preparation (0.2 s keyframes from the frame times, KLT front end by default, slots filled
by spatial bucketing on a 12 x 8 grid), then every filter method with ``M`` slots per update.
Printed per ``M``: features handed to the update (mean), ATE without alignment (m) per method,
and the median wall time of one jitted update (ms, after compile, per method).  INS only does
not depend on ``M`` and is printed once.  The front end runs once (its disk cache serves the
other slot counts; ``--frontend`` and ``--imu-noise-scale`` as in ``jaxnav run``).

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_slots.py [--slots 24,48,100,150,200,300]
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jaxnav.jax_setup import configure_jax

configure_jax()

from jaxnav.datasets import data_root
from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.results import summarize

METHODS = ("epipolar", "threeview", "trifocal")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slots", default="24,48,100,150,200,300")
    ap.add_argument("--frontend", default="klt", choices=("klt", "sift", "icimgp"))
    ap.add_argument("--imu-noise-scale", type=float, default=1.0)
    ap.add_argument("--pixel-sigma", type=float, default=None)
    args = ap.parse_args()
    seq, _ = load_dataset("euroc", str(data_root() / "euroc_MH05_images_part1"))
    rows = []
    ins_ate = None
    for M in (int(x) for x in args.slots.split(",")):
        prep = prepare("euroc", seq, features="images", start=None, max_features=M, frontend=args.frontend,
                       imu_noise_scale=args.imu_noise_scale, pixel_sigma=args.pixel_sigma)  # fmt: skip
        if ins_ate is None:
            ins_ate = summarize(prep, run_method(prep, "ins", timing=False))["ate_rmse_m"]
        row: dict = {"M": M}
        for m in METHODS:
            e = summarize(prep, run_method(prep, m, timing=True))
            row[m] = (e["ate_rmse_m"], e["update_time_ms_median"])
            row["features"] = e["features_per_update_mean"]
        rows.append(row)
        print(f"  M = {M}: " + ", ".join(f"{m} {row[m][0]:.3f} m / {row[m][1]:.2f} ms" for m in METHODS), flush=True)
    sigma = prep.provenance["pixel_sigma_px"]
    print(f"\nEuRoC MH_05 part 1, real images, front end {args.frontend}, pixel σ {sigma} px, "
          f"IMU noise x{args.imu_noise_scale:g}; INS only ATE {ins_ate:.3f} m")  # fmt: skip
    hdr = f"{'slots':>5} {'features':>8} " + " ".join(f"{m + ' ATE m':>14} {'ms':>6}" for m in METHODS)
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        cells = " ".join(f"{r[m][0]:>14.3f} {r[m][1]:>6.2f}" for m in METHODS)
        print(f"{r['M']:>5d} {r['features']:>8.1f} {cells}")
    print("ms: median wall time of one jitted update after compile (jaxnav.evaluate.time_updates).")


if __name__ == "__main__":
    main()
