"""Whole-filter timing on one 215 s ``paper-loop`` run (issue 4): compile and run time per method.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_filter.py``.  Prints a table: compile
time (first call minus a warm call), median of 5 warm calls, and the ratio to INS only.
The NumPy reference of the whole filter is not written yet (see README); the INS part's
NumPy reference is in ``bench_ins.py``.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxnav.experiments import filter_config, filter_inputs, filter_noise  # noqa: E402
from jaxnav.filter import run_filter  # noqa: E402
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays  # noqa: E402


def main() -> None:
    cfg = get_preset("paper-loop")
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=cfg)
    noise = filter_noise(cfg)
    rows = []
    base = None
    for mode in ("sequential", "loop"):
        inputs = filter_inputs(w, arrays, run, mode)
        for method in ("ins", "epipolar", "threeview", "trifocal"):
            fc = filter_config(method, mode)
            t0 = time.perf_counter()
            jax.block_until_ready(run_filter(inputs, fc, noise))
            first = time.perf_counter() - t0
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                jax.block_until_ready(run_filter(inputs, fc, noise))
                ts.append(time.perf_counter() - t0)
            med = float(np.median(ts))
            base = med if method == "ins" and base is None else base
            rows.append((mode, method, f"{first - med:.2f}", f"{med * 1e3:.0f}", f"{med / base:.1f}"))
    head = ("mode", "method", "compile [s]", "run [ms] (median of 5)", "× INS only")
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(c).ljust(wd) for c, wd in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
