"""One real-data tuning step (issue 32 item 5): compile time, seconds per optimizer step, and a
30-step tune's wall time, by loss.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tune_real.py [--flights V1_02,V1_03]
[--segments 2] [--segment 20] [--steps 30] [--losses nll,position]`` (about 5 min here).

Data: the shared EuRoC flights named (real IMU and ground truth, synthetic features along the
truth, the datasheet noise as the start), ``--segments`` consecutive segments of
``--segment`` s each from the motion onset: the training batch of ``jaxnav tune euroc`` with
the same options, through the same functions (:func:`jaxnav.tune_real.real_segments`,
:func:`jaxnav.tune.tune`).  Per loss, one process-local program cache (no persistent cache: the
compile is a cold one) and ``--steps`` Adam steps:

* ``compile + step 1``: the first step, tracing and XLA compilation included;
* ``step (median)``: the median of the later steps' wall times (min-max beside it);
* ``tune wall``: all ``--steps`` steps, compile included: the figure the issue bounds (≤ 5 min
  for 30 steps on 4 segments of 20 s).

There is no NumPy reference: a NumPy filter has no gradient (``benchmarks/bench_filter.py``
compares the forward filter with one).  Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ["JAXNAV_CACHE_DIR"] = "off"  # every compile here is a cold one
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

from jaxnav.jax_setup import configure_jax

configure_jax()

from jaxnav.evaluate import filter_config
from jaxnav.tune import TuneConfig, trainable_mask, tune
from jaxnav.tune_real import default_trainable, intervals, pad_segments, real_segments, stack_segments, start_params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", default="V1_02,V1_03", help="shared EuRoC flights (comma list)")
    ap.add_argument("--segments", type=int, default=2, help="segments per flight")
    ap.add_argument("--segment", type=float, default=20.0, help="seconds per segment")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--losses", default="nll,position")
    a = ap.parse_args()
    t0 = time.perf_counter()
    train = [s for f in a.flights.split(",") for s in real_segments("euroc", f.strip(), segment_s=a.segment,
             count=a.segments, features="synthetic")]  # fmt: skip
    L = -(-max(intervals(s) for s in train) // 4) * 4  # as jaxnav tune pads
    inputs, truth = stack_segments(pad_segments(train, L))
    K = int(inputs.schedule.do_seq.shape[1])
    print(f"{len(train)} segments of {K} keyframes ({a.segment:g} s; IMU steps per interval padded to {L}), "
          f"prepared in {time.perf_counter() - t0:.1f} s", flush=True)  # fmt: skip
    cfg = filter_config("trifocal", "sequential")
    p0 = start_params(train)
    fixed = tuple(k for k in p0._fields if k not in default_trainable("synthetic"))
    rows = []
    for loss in a.losses.split(","):
        stamps = [time.perf_counter()]
        tc = TuneConfig(loss=loss.strip(), steps=a.steps, trainable=trainable_mask(fixed=fixed))
        res = tune(p0, inputs, cfg, tc, truth=truth, progress=lambda i, v, p, st=stamps: st.append(time.perf_counter()))
        dts = [b - c for b, c in zip(stamps[1:], stamps[:-1], strict=True)]
        later = dts[1:] or dts
        rows.append((loss, dts[0], statistics.median(later), min(later), max(later), stamps[-1] - stamps[0],
                     float(res.loss[0]), float(res.loss[-1])))  # fmt: skip
        print(f"{loss}: {len(dts)} steps, {stamps[-1] - stamps[0]:.1f} s", flush=True)
    print(f"\n| loss | compile + step 1 (s) | step, median (min-max) (s) | {a.steps}-step tune wall (s) | "
          "loss first → last |\n|---|---|---|---|---|")  # fmt: skip
    for loss, first, med, lo, hi, wall, l0, l1 in rows:
        print(f"| {loss} | {first:.1f} | {med:.2f} ({lo:.2f}-{hi:.2f}) | {wall:.1f} | {l0:.4g} → {l1:.4g} |")


if __name__ == "__main__":
    main()
