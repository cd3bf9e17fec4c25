"""Gradient of the whole filter (issue 6): compile, run time against the forward run, peak memory.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tune.py`` (about 5 min here), or with
``--crb`` for the Cramér-Rao table of the recovery test's data (about 3 min).

For one 215 s ``paper-loop`` run with trifocal sequential updates (no gate) it measures, each
variant in a fresh process so that its peak RSS is its own:

* ``forward``: the innovation NLL alone;
* ``grad, checkpoint``: ``jax.grad`` of it with ``FilterConfig.checkpoint=True`` (default);
* ``grad, no checkpoint``: the same with every IMU step's intermediates stored;
* ``finite differences``: the reference, central differences of the forward run in the six
  log parameters (12 forward runs), and the largest relative difference to the autodiff
  gradient.

Columns: compile time (``lower().compile()``), median of 3 warm calls, the ratio to the
forward run, the process's peak RSS after compiling and after the runs (the compiler, not
the run, sets the peak here) and XLA's temporary buffer size (the run's own working memory).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend


def _variant(which: str, duration: float) -> dict:
    import resource

    import jax
    import numpy as np

    from jaxnav.jax_setup import configure_jax

    configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.sim import get_preset
    from jaxnav.tune import NoiseParams, nll_loss
    from jaxnav.types import FilterConfig

    cfg = get_preset("paper-loop").replace(duration=duration)
    _, inputs, _ = simulated_batch(cfg, [0])
    p = NoiseParams.from_noise(filter_noise(cfg))
    fc = FilterConfig(gate_probability=None, checkpoint=which != "grad, no checkpoint")
    loss = lambda q: nll_loss(q, inputs, fc)  # noqa: E731
    fn = jax.jit(loss) if which in ("forward", "finite differences") else jax.jit(jax.grad(loss))
    t0 = time.perf_counter()
    compiled = fn.lower(p).compile()
    compile_s = time.perf_counter() - t0
    rss_compile = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    temp = compiled.memory_analysis()
    temp_mb = None if temp is None else temp.temp_size_in_bytes / 2**20
    jax.block_until_ready(fn(p))
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(p))
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    res = {"which": which, "compile_s": compile_s, "run_s": med, "temp_mb": temp_mb, "rss_compile_mb": rss_compile}
    if which == "finite differences":
        eps = 1e-4
        t0 = time.perf_counter()
        fd = []
        for k in range(6):
            e = np.zeros(6)
            e[k] = eps
            up = NoiseParams._make(np.asarray(p) + e)
            dn = NoiseParams._make(np.asarray(p) - e)
            fd.append((float(fn(up)) - float(fn(dn))) / (2 * eps))
        res["run_s"] = time.perf_counter() - t0
        ad = np.asarray(jax.jit(jax.grad(loss))(p))
        res["max_rel_diff"] = float(np.max(np.abs(ad - np.asarray(fd))) / np.max(np.abs(ad)))
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def _crb() -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxnav.jax_setup import configure_jax

    configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.filter import run_filter
    from jaxnav.sim import get_preset
    from jaxnav.tune import PHYSICAL_KEYS, NoiseParams, nll_loss
    from jaxnav.types import FilterConfig

    print("Cramér-Rao bound of ln σ from the innovation NLL, per 20 s run (F = Hessian of the total NLL)")
    for name in ("mems-loop", "paper-loop"):
        cfg = get_preset(name).replace(duration=20.0)
        _, inputs, _ = simulated_batch(cfg, [0])
        p = NoiseParams.from_noise(filter_noise(cfg))
        fc = FilterConfig(gate_probability=None)
        H = jax.jit(jax.hessian(nll_loss), static_argnums=2)(p, inputs, fc)
        Hm = np.array([[float(H[i][j]) for j in range(6)] for i in range(6)])[:5, :5]
        rows = float(jnp.sum(run_filter(jax.tree.map(lambda x: x[0], inputs), fc, p.to_noise()).dof))
        sd = np.sqrt(np.diag(np.linalg.inv(Hm * rows)))  # the loss is per row: × rows = total NLL
        print(f"\n{name} (trifocal, {rows:.0f} scalar rows):")
        for k, s in zip(list(PHYSICAL_KEYS.values())[:5], sd, strict=True):
            print(f"  {k:42s} sd(ln σ) = {s:.3g}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=215.0)
    ap.add_argument("--crb", action="store_true", help="print the Cramér-Rao table instead")
    ap.add_argument("--variant", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.crb:
        _crb()
        return
    if a.variant:
        print(json.dumps(_variant(a.variant, a.duration)))
        return
    rows = []
    for which in ("forward", "grad, checkpoint", "grad, no checkpoint", "finite differences"):
        r = subprocess.run([sys.executable, __file__, "--variant", which, "--duration", str(a.duration)],
                           capture_output=True, text=True, check=True)  # fmt: skip
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    fwd = rows[0]["run_s"]
    print(f"jax.grad of the innovation NLL, one {a.duration:g} s paper-loop run, trifocal sequential, no gate\n")
    head = ("variant", "compile [s]", "run [s]", "× forward", "RSS after compile [MB]", "peak RSS [MB]",
            "XLA temp [MB]", "note")  # fmt: skip
    table = [head]
    for r in rows:
        note = f"max |fd - autodiff| / max |autodiff| = {r['max_rel_diff']:.1e}" if "max_rel_diff" in r else ""
        temp = "-" if r["temp_mb"] is None else f"{r['temp_mb']:.0f}"
        table.append((r["which"], f"{r['compile_s']:.1f}", f"{r['run_s']:.2f}", f"{r['run_s'] / fwd:.1f}",
                      f"{r['rss_compile_mb']:.0f}", f"{r['peak_rss_mb']:.0f}", temp, note))  # fmt: skip
    widths = [max(len(str(x[i])) for x in table) for i in range(len(head))]
    for r in table:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
