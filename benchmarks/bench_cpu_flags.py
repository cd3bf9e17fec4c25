"""jaxnav's XLA:CPU flags against XLA's defaults (issue 15; ``jaxnav.jax_setup.CPU_FLAGS``).

Run: ``python benchmarks/bench_cpu_flags.py`` (``--duration``, ``--repeats``, ``--grad-duration``).

XLA reads ``XLA_FLAGS`` once, when its CPU backend starts, so each flag set runs in a child
process of its own (no persistent compilation cache: compile times are measured).  Every
child filters the same ``paper-loop`` run (seed 0, sequential triplets) and prints, per
configuration, the first call (compile + run) and the median of ``--repeats`` warm calls;
the last configuration is ``jax.grad`` of :func:`jaxnav.tune.nll_loss` (the default trifocal
filter) over two ``--grad-duration`` s runs (seeds 0, 1), as ``jaxnav tune`` evaluates it.
The flag sets:

* ``jaxnav``: :data:`jaxnav.jax_setup.CPU_FLAGS` (what every jaxnav command and test sets);
* ``thunk-loops``: the same without the small-while-loop threshold (every loop body runs
  thunk by thunk, XLA's default);
* ``fusion-emitters``: the same with XLA's MLIR fusion emitters on (XLA's default for them);
* ``xla-default``: only ``--xla_cpu_multi_thread_eigen=false`` (XNNPACK/YNNPACK and the
  fusion emitters on, XLA's default).

The table gives each configuration's run time and first call under every flag set, the
largest difference of the estimated positions from the ``jaxnav`` set's (the flags change
which kernels run, not the math; for the gradient, of its largest component, relative), and
the plain-NumPy reference filter (``tests/reference/numpy_filter.py``, run in the ``jaxnav``
child) on the same inputs for the default configuration.

Each child is pinned to one core (``--no-pin``: not).  Unpinned, XLA:CPU runs a program's
independent thunks on a pool of threads, and single processes of the same program
disagreed by up to 30 % (215 s trifocal: 0.359-0.382 s in three processes, and 0.464 s in
one of this benchmark's children); pinned, three processes gave 0.353-0.354 s
(``jaxnav.jax_setup``).  Pinned, the first call's compile runs on that one core: about 1.5×
slower than on two (``benchmarks/bench_compile.py`` uses every core).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "ins": {"method": "ins"},
    "trifocal (default)": {},
    "trifocal, mean_jacobian=iterate": {"mean_jacobian": "iterate"},
    "trifocal, jacobians=autodiff": {"jacobians": "autodiff"},
}


GRAD = "trifocal, jax.grad of the NLL"


def _child(duration: float, repeats: int, numpy: bool, grad_duration: float) -> None:
    import statistics
    import time

    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxnav.episodes.simulated import filter_inputs, filter_noise, simulate_once
    from jaxnav.filter import run_filter, validate
    from jaxnav.sim import cached_world, get_preset
    from jaxnav.tune import NoiseParams, nll_loss, stack_inputs
    from jaxnav.types import FilterConfig

    cfg = get_preset("paper-loop").replace(duration=duration)
    world, arrays = cached_world(cfg)
    noise = filter_noise(cfg)
    inputs = filter_inputs(world, arrays, simulate_once(arrays, 0, cfg), "sequential")
    res: dict = {"flags": os.environ.get("XLA_FLAGS", ""), "configs": {}}
    for name, kw in CONFIGS.items():
        fc = FilterConfig(**kw)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        out = jax.block_until_ready(run_filter(inputs, fc, noise))
        first = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run_filter(inputs, fc, noise))
            ts.append(time.perf_counter() - t0)
        res["configs"][name] = {"first_s": first, "run_s": statistics.median(ts), "p": np.asarray(out.nav.p).tolist()}
    if grad_duration > 0:
        gcfg = cfg.replace(duration=grad_duration)
        gworld, garrays = cached_world(gcfg)
        batch = stack_inputs([filter_inputs(gworld, garrays, simulate_once(garrays, s, gcfg), "sequential")
                              for s in (0, 1)])  # fmt: skip
        params = NoiseParams.from_noise(filter_noise(gcfg))
        fc = validate(batch, FilterConfig(), params.to_noise(), batched=True)
        g = jax.jit(jax.grad(lambda q, b: nll_loss(q, b, fc)))  # the inputs as arguments, as jaxnav.tune does
        t0 = time.perf_counter()
        out = jax.block_until_ready(g(params, batch))
        first = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(g(params, batch))
            ts.append(time.perf_counter() - t0)
        leaves = np.concatenate([np.ravel(x) for x in jax.tree.leaves(out)])
        res["configs"][GRAD] = {"first_s": first, "run_s": statistics.median(ts), "p": leaves.tolist()}
    if numpy:
        sys.path.insert(0, str(ROOT))
        from tests.reference import numpy_filter as nf

        t0 = time.perf_counter()
        nf.run_filter_numpy(inputs, noise, FilterConfig())
        res["numpy_s"] = time.perf_counter() - t0
    print("RESULT " + json.dumps(res), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=100.0, help="s of paper-loop")
    ap.add_argument("--repeats", type=int, default=5, help="warm calls per configuration (median)")
    ap.add_argument("--grad-duration", type=float, default=12.0, help="s of each gradient run (0: no gradient)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin each child to one core")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--numpy", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.duration, a.repeats, a.numpy, a.grad_duration)
        return
    import numpy as np

    from jaxnav.cli.common import print_table
    from jaxnav.jax_setup import CPU_FLAGS, worker_cores

    cores = None if a.no_pin else worker_cores(1)

    emitters = dict(CPU_FLAGS, xla_cpu_use_fusion_emitters="true")
    thunk_loops = {k: v for k, v in CPU_FLAGS.items() if k != "xla_backend_extra_options"}
    sets = {
        "jaxnav": " ".join(f"--{k}={v}" for k, v in CPU_FLAGS.items()),
        "thunk-loops": " ".join(f"--{k}={v}" for k, v in thunk_loops.items()),
        "fusion-emitters": " ".join(f"--{k}={v}" for k, v in emitters.items()),
        "xla-default": "--xla_cpu_multi_thread_eigen=false",
    }
    res = {}
    for name, flags in sets.items():
        env = dict(os.environ, XLA_FLAGS=flags, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
        cmd = [sys.executable, __file__, "--child", "--duration", str(a.duration), "--repeats", str(a.repeats),
               "--grad-duration", str(a.grad_duration)]  # fmt: skip
        cmd += ["--numpy"] if name == "jaxnav" else []
        print(f"[bench_cpu_flags] {name}: XLA_FLAGS={flags}", flush=True)
        pin = (lambda: os.sched_setaffinity(0, set(cores))) if cores else None  # before JAX starts
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False, preexec_fn=pin)
        line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
        if r.returncode != 0 or not line:
            raise SystemExit(f"child {name} failed:\n{r.stderr[-3000:]}")
        res[name] = json.loads(line[0][len("RESULT ") :])
    names = list(sets)
    rows = [("configuration", *(f"{n} run [s]" for n in names), "first call " + " / ".join(names) + " [s]",
             "max |Δ| vs jaxnav")]  # fmt: skip
    for c in res["jaxnav"]["configs"]:
        j = res["jaxnav"]["configs"][c]
        ref = np.asarray(j["p"])
        scale = float(np.max(np.abs(ref))) if c == GRAD else 1.0  # the gradient: relative to its largest entry
        dp = max(float(np.max(np.abs(np.asarray(res[n]["configs"][c]["p"]) - ref))) / scale for n in names[1:])
        rows.append((c, *(f"{res[n]['configs'][c]['run_s']:.3f}" for n in names),
                     " / ".join(f"{res[n]['configs'][c]['first_s']:.1f}" for n in names),
                     f"{dp:.1e}" + (" (rel.)" if c == GRAD else " m")))  # fmt: skip
    t_np = res["jaxnav"]["numpy_s"]
    tri = res["jaxnav"]["configs"]["trifocal (default)"]["run_s"]
    rows.append(("NumPy reference (default config)", f"{t_np:.3f}", f"{t_np / tri:.1f}x jaxnav's", *["-"] * len(names)))
    where = f"each pinned to core {cores[0]}" if cores else "not pinned"
    print(f"\n{a.duration:g} s paper-loop, median of {a.repeats} warm calls, one process per flag set ({where})\n")
    print_table(rows)


if __name__ == "__main__":
    main()
