"""Which IMU-noise factor for EuRoC's ADIS16448, chosen on flights other than MH_05.

The trifocal filter (``jaxnav run``'s preparation, synthetic features on the walls of a
room around the real ground truth, 0.2 s keyframes, 48 slots) on the first 20 s after motion
onset of each named EuRoC flight, with two feature draws, and the datasheet IMU densities
of ``imu0/sensor.yaml`` multiplied by each factor (``--imu-noise-scale``).  Printed: the ATE
(m, no alignment) per run and factor, then per factor the geometric mean of the ratio to the
datasheet run and the number of runs it improves.  The real-image figure of MH_05 part 1
in the README uses the factor this study picks, so MH_05 is not among the flights.

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/imu_scale_euroc.py [--flights MH_01,V1_01]
(about 10 min here with the default seven flights).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jaxnav.jax_setup import configure_jax

configure_jax()

import numpy as np

from jaxnav.datasets import load_shared_euroc
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method

FACTORS = (1.0, 2.0, 3.0, 5.0, 10.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", default="MH_01,MH_03,MH_04,V1_01,V1_02,V2_01,V2_02")
    ap.add_argument("--seeds", default="0,1")
    args = ap.parse_args()
    rows = []
    print(f"{'flight':<6} {'seed':>4} " + " ".join(f"{'x' + format(f, 'g'):>8}" for f in FACTORS))
    for name in args.flights.split(","):
        seq = load_shared_euroc(name)
        for seed in (int(s) for s in args.seeds.split(",")):
            ate = []
            for f in FACTORS:
                prep = prepare("euroc", seq, features="synthetic", start=None, duration=20.0, max_features=48,
                               seed=seed, imu_noise_scale=f)  # fmt: skip
                r = run_method(prep, "trifocal", timing=False)
                ate.append(float(np.sqrt(np.nanmean(r.pos_err**2))))
            rows.append(ate)
            print(f"{name:<6} {seed:>4d} " + " ".join(f"{a:>8.4f}" for a in ate), flush=True)
    print(f"\n{'factor':>6} {'geo-mean ratio':>14} {'runs better':>11}")
    for j, f in enumerate(FACTORS):
        g = math.exp(sum(math.log(r[j] / r[0]) for r in rows) / len(rows))
        better = sum(r[j] < r[0] for r in rows)
        print(f"{f:>6g} {g:>14.3f} {better:>5d} / {len(rows)}")


if __name__ == "__main__":
    main()
