"""Monte Carlo runs batched with ``vmap`` on one core, against one run at a time (issue 15).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_vmap.py`` (``--help`` for options).

Scenario: ``paper-loop`` (default 215 s, 431 keyframes), the default trifocal filter
(``FilterConfig()``, sequential updates), seeds ``0 … B−1`` of one world, float64, the
process pinned to one core.  For every batch size ``B`` it prints compile time (first call
minus the median warm call), the median of ``--repeats`` warm calls, the time per run, the
throughput against one :func:`~jaxnav.filter.run_filter` call per run, and the largest
position difference from those single runs:

* ``run_filter``: one run at a time, the reference;
* ``run_many map``: :func:`jaxnav.batch.run_many`, ``strategy="map"`` (``lax.map`` over the runs);
* ``run_many vmap``: ``strategy="vmap"``: the leaves every run shares (schedule, camera, time
  steps: :func:`jaxnav.batch.shared_leaves`) passed once, and ``FilterConfig.batch_axis``, so
  that the update's consensus restarts and inflation run only while a run of the batch needs
  them;
* ``plain vmap``: ``jax.vmap(run_filter)`` over the stacked inputs, every leaf batched and no
  ``batch_axis``: each ``lax.cond`` becomes a ``select`` that runs both branches for every run.

The last table row is the NumPy reference (``tests/reference/numpy_filter.py``) on one run of
``--np-duration`` seconds, scaled linearly to ``--duration`` when shorter (labelled so).
Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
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

from benchmarks.bench_filter import _time_jax
from jaxnav.batch import run_many
from jaxnav.episodes.simulated import filter_noise, simulated_batch
from jaxnav.filter import run_filter, validate
from jaxnav.sim import get_preset
from jaxnav.types import FilterConfig
from tests.reference import numpy_filter as nf


def _timed(f, repeats: int) -> tuple[float, float, object]:  # noqa: ANN001
    """(compile s = first call − median, median of ``repeats`` warm calls, output)."""
    first, med, out, _ = _time_jax(f, repeats)
    return first - med, med, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=215.0, help="paper-loop duration, s (default 215)")
    ap.add_argument("--batches", default="4,8", help="batch sizes B (default 4,8)")
    ap.add_argument("--repeats", type=int, default=3, help="warm calls per setting (median; default 3)")
    np_help = "duration of the NumPy reference run, s (default 30, scaled to --duration; 0: none)"
    ap.add_argument("--np-duration", type=float, default=30.0, help=np_help)
    ap.add_argument("--core", type=int, default=None, help="core to pin to (default: the first allowed one)")
    a = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0)) if a.core is None else a.core
        os.sched_setaffinity(0, {core})
    batches = [int(b) for b in a.batches.split(",") if b]
    cfg = get_preset("paper-loop").replace(duration=a.duration)
    noise = filter_noise(cfg)
    _, inputs, _ = simulated_batch(cfg, list(range(max(batches))), "sequential", independent_noise=False)
    one = [jax.tree.map(lambda x, b=b: x[b], inputs) for b in range(max(batches))]
    fc = validate(one[0], FilterConfig(), noise)

    rows = []
    c_single, t_single, _ = _timed(lambda: run_filter(one[0], fc, noise), a.repeats)
    singles = [np.asarray(run_filter(x, fc, noise).nav.p) for x in one]
    rows.append(("run_filter (one run at a time)", 1, c_single, t_single, 1, None))
    plain = jax.jit(jax.vmap(lambda x: run_filter(x, fc, noise)))
    for B in batches:
        sub = jax.tree.map(lambda x, B=B: x[:B], inputs)
        for label, f in (
            ("run_many map", lambda sub=sub: run_many(sub, fc, noise, strategy="map")),
            ("run_many vmap", lambda sub=sub: run_many(sub, fc, noise, strategy="vmap")),
            ("plain vmap (every leaf batched)", lambda sub=sub: plain(sub)),
        ):
            c, t, out = _timed(f, a.repeats)
            dp = max(float(np.max(np.abs(np.asarray(out.nav.p)[b] - singles[b]))) for b in range(B))  # type: ignore[attr-defined]
            rows.append((label, B, c, t, B, dp))
        print(f"  B = {B} done", flush=True)

    print(f"\n{a.duration:.0f} s paper-loop, trifocal (FilterConfig()), sequential updates, one core, "
          f"median of {a.repeats} warm calls; jax {jax.__version__}\n")  # fmt: skip
    print("| setting | B | compile [s] | call [s] | per run [ms] | runs/s ÷ one at a time | max abs dp [m] |")
    print("|---|---|---|---|---|---|---|")
    for label, B, c, t, n, dp in rows:
        speed = (n / t) / (1.0 / t_single)
        print(f"| {label} | {B} | {c:.1f} | {t:.3f} | {t / n * 1e3:.0f} | {speed:.2f} | "
              f"{'-' if dp is None else f'{dp:.1e}'} |")  # fmt: skip
    if a.np_duration > 0:
        dur = min(a.np_duration, a.duration)
        _, np_in, _ = simulated_batch(cfg.replace(duration=dur), [0], "sequential", independent_noise=False)
        t0 = time.perf_counter()
        nf.run_filter_numpy(jax.tree.map(lambda x: x[0], np_in), noise, fc)
        t_np = (time.perf_counter() - t0) * (a.duration / dur)
        note = "" if dur == a.duration else f", {dur:.0f} s run × {a.duration / dur:.1f} (EXTRAPOLATED)"
        print(f"| NumPy reference, one run{note} | 1 | - | {t_np:.1f} | {t_np * 1e3:.0f} | {t_single / t_np:.4f} | - |")
        print(f"\nNumPy reference / run_filter: {t_np / t_single:.0f}×")


if __name__ == "__main__":
    main()
