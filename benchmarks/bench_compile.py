"""What the filter's compile time is made of (issue 15): trace, lower and compile seconds and
the size of the lowered program for each configuration, on one 30 s ``paper-loop`` run.

Each configuration is traced, lowered and compiled once through JAX's ahead-of-time API
(``jit(...).trace(...).lower().compile()``) with the persistent compilation cache off, so the
numbers are cold compiles.  The HLO size is the number of lines of the lowered StableHLO
module (a proxy for what XLA has to optimize).  ``--grad`` adds ``jax.grad`` of the NLL loss
of :mod:`jaxnav.tune` for the trifocal default.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_compile.py [--duration 30] [--grad]``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ["JAXNAV_CACHE_DIR"] = "off"

from jaxnav.jax_setup import configure_jax

configure_jax()

import jax

from jaxnav.episodes.simulated import filter_inputs, filter_noise
from jaxnav.filter import _run_filter, validate
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.types import FilterConfig

CONFIGS = {
    "ins": FilterConfig(method="ins"),
    "epipolar": FilterConfig(method="epipolar"),
    "threeview": FilterConfig(method="threeview"),
    "trifocal": FilterConfig(),
    "trifocal, jacobians=autodiff": FilterConfig(jacobians="autodiff"),
    "trifocal, loop updates": FilterConfig(updates="both"),
    "trifocal, before issue 13": FilterConfig(
        image_points="measured", coordinates="standard", mean_jacobian="iterate", joint_gate_probability=None
    ),
    "trifocal, no consensus": FilterConfig(consensus=0),
    "trifocal, 1 iteration": FilterConfig(iterations=1),
}


def stages(fn, *args) -> tuple[float, float, float, int]:  # noqa: ANN001
    """``(trace s, lower s, compile s, HLO lines)`` of ``fn`` (a jitted function) at ``args``."""
    t0 = time.perf_counter()
    traced = fn.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2, lowered.as_text().count("\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--only", default="", help="comma list of configuration names (default all)")
    ap.add_argument("--grad", action="store_true", help="also jax.grad of the NLL (trifocal default)")
    a = ap.parse_args()
    cfg = get_preset("paper-loop").replace(duration=a.duration)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = simulate_run(arrays, jax.random.key(0), cfg)
    noise = filter_noise(cfg)
    only = {x.strip() for x in a.only.split(",") if x.strip()}
    rows = []
    for name, fc in CONFIGS.items():
        if only and name not in only:
            continue
        inputs = filter_inputs(w, arrays, run, fc.updates)
        fc = validate(inputs, fc, noise)  # "auto" discretization and the ring size, as run_filter does
        rows.append((name, *stages(_run_filter.plain, inputs, fc, noise)))
        print(f"{name}: {rows[-1][1:]}", flush=True)
    if a.grad:
        from jaxnav.tune import NoiseParams, nll_loss, stack_inputs

        batch = stack_inputs([filter_inputs(w, arrays, run, "sequential")])
        p = NoiseParams.from_noise(noise)
        fc = validate(batch, FilterConfig(), p.to_noise(), batched=True)
        g = jax.jit(jax.grad(lambda q, b: nll_loss(q, b, fc)))  # the inputs as arguments, as jaxnav.tune does
        rows.append(("trifocal, jax.grad of the NLL", *stages(g, p, batch)))
    slots = filter_inputs(w, arrays, run, "sequential").schedule.seq_mask.shape[1]  # jaxnav.sim.schedule.slot_width
    print(f"\n{a.duration:g} s paper-loop, {len(w.schedule.kf_t)} keyframes, {cfg.max_features} feature slots per "
          f"keyframe, {slots} per triplet; jax {jax.__version__}\n")  # fmt: skip
    print("| configuration | trace [s] | lower [s] | compile [s] | total [s] | StableHLO lines |")
    print("|---|---|---|---|---|---|")
    for name, tr, lo, co, lines in rows:
        print(f"| {name} | {tr:.2f} | {lo:.2f} | {co:.2f} | {tr + lo + co:.2f} | {lines} |")


if __name__ == "__main__":
    main()
