"""jaxnav's XLA:CPU flags against XLA's defaults (issue 15; ``jaxnav.jax_setup.CPU_FLAGS``).

Run: ``python benchmarks/bench_cpu_flags.py`` (``--duration``, ``--repeats``).

XLA reads ``XLA_FLAGS`` once, when its CPU backend starts, so each flag set runs in a child
process of its own (no persistent compilation cache: compile times are measured).  Both
children filter the same ``paper-loop`` run (seed 0, sequential triplets) and print, per
configuration, the first call (compile + run) and the median of ``--repeats`` warm calls.
The flag sets:

* ``jaxnav``: :data:`jaxnav.jax_setup.CPU_FLAGS` (what every jaxnav command and test sets);
* ``xla-default``: only ``--xla_cpu_multi_thread_eigen=false`` (XNNPACK/YNNPACK on, XLA's
  default).

The table gives each configuration's run time under both flag sets, their ratio, the largest
difference of the estimated positions between the two (the flags change which kernels run,
not the math), and the plain-NumPy reference filter (``tests/reference/numpy_filter.py``, run
in the ``jaxnav`` child) on the same inputs for the default configuration.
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
}


def _child(duration: float, repeats: int, numpy: bool) -> None:
    import statistics
    import time

    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxnav.experiments import filter_inputs, filter_noise, simulate_once
    from jaxnav.filter import FilterConfig, run_filter
    from jaxnav.sim import cached_world, get_preset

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
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--numpy", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.duration, a.repeats, a.numpy)
        return
    import numpy as np

    from jaxnav.cli.common import print_table
    from jaxnav.jax_setup import CPU_FLAGS

    sets = {
        "jaxnav": " ".join(f"--{k}={v}" for k, v in CPU_FLAGS.items()),
        "xla-default": "--xla_cpu_multi_thread_eigen=false",
    }
    res = {}
    for name, flags in sets.items():
        env = dict(os.environ, XLA_FLAGS=flags, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
        cmd = [sys.executable, __file__, "--child", "--duration", str(a.duration), "--repeats", str(a.repeats)]
        cmd += ["--numpy"] if name == "jaxnav" else []
        print(f"[bench_cpu_flags] {name}: XLA_FLAGS={flags}", flush=True)
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
        if r.returncode != 0 or not line:
            raise SystemExit(f"child {name} failed:\n{r.stderr[-3000:]}")
        res[name] = json.loads(line[0][len("RESULT ") :])
    rows = [("configuration", "jaxnav run [s]", "XLA default run [s]", "ratio", "first call jaxnav / XLA [s]",
             "max |Δp| [m]")]  # fmt: skip
    for c in CONFIGS:
        j, x = res["jaxnav"]["configs"][c], res["xla-default"]["configs"][c]
        dp = float(np.max(np.abs(np.asarray(j["p"]) - np.asarray(x["p"]))))
        rows.append((c, f"{j['run_s']:.3f}", f"{x['run_s']:.3f}", f"{x['run_s'] / j['run_s']:.2f}x",
                     f"{j['first_s']:.1f} / {x['first_s']:.1f}", f"{dp:.1e}"))  # fmt: skip
    t_np = res["jaxnav"]["numpy_s"]
    tri = res["jaxnav"]["configs"]["trifocal (default)"]["run_s"]
    rows.append(("NumPy reference (default config)", f"{t_np:.3f}", "-", f"{t_np / tri:.1f}x JAX", "-", "-"))
    print(f"\n{a.duration:g} s paper-loop, median of {a.repeats} warm calls, one process per flag set\n")
    print_table(rows)


if __name__ == "__main__":
    main()
