"""Throughput of :func:`jaxnav.batch.run_many` (issue 7): host devices against worker processes.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_batch.py`` (``--help`` for options).

Scenario: the ``paper-loop`` preset (default 215 s, 43,000 IMU steps, 431 keyframes), trifocal
filter with sequential updates (``FilterConfig()``), float64.  For every setting and batch
size ``B`` it prints compile time (first call minus the median warm call; for workers the
slowest worker's) and the median of ``--repeats`` warm calls, as runs/s and IMU steps/s, and
the speed-up over one device at the same ``B``.

* ``devices N``: one process with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
  (set before JAX starts, so each N runs in a child process); ``run_many`` shards the batch
  over the N host devices, each filtering its runs one after another (``lax.map``).
* ``workers N``: N child processes with one device each (each pinned to its own core when
  the machine has N, as :class:`jaxnav.batch.WorkerPool` pins its workers), each filtering
  ``B / N`` runs with ``run_many``; the parent releases all of them at once for every repeat and times until
  the last one is done (``B < N``: not run).

"CPU %" is this benchmark's processes' CPU time over wall time during a warm call (200 %:
both cores busy with it).  The last column is the machine's 1-minute load average after each setting: on a shared
machine other users' work skews the comparison, so compare rows with similar load.
Nothing is asserted; the goal (≥ 1.6× one worker using both cores) is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

from jaxnav.jax_setup import worker_cores

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _child(args: argparse.Namespace) -> None:
    """One process: ``--devices`` host devices; with ``--barrier`` wait for "go" lines on stdin."""
    from jaxnav.jax_setup import set_cpu_flags

    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    set_cpu_flags()
    import jax

    from jaxnav.jax_setup import configure_jax

    configure_jax(compile_cache=False)  # float64; no persistent cache: compile times are measured
    from jaxnav.batch import run_many
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.sim import get_preset
    from jaxnav.types import FilterConfig

    cfg = get_preset("paper-loop").replace(duration=args.duration)
    batches = [int(b) for b in args.batches.split(",")]
    seeds = [args.seed0 + i for i in range(max(batches))]
    t0 = time.perf_counter()
    _, inputs, _ = simulated_batch(cfg, seeds, "sequential", independent_noise=False)
    jax.block_until_ready(inputs)
    sim_s = time.perf_counter() - t0
    fcfg, noise = FilterConfig(method="trifocal", updates="sequential"), filter_noise(cfg)
    steps = int(inputs.dts.shape[-1])
    for B in batches:
        x = jax.tree.map(lambda a: a[:B], inputs)  # noqa: B023
        times, cpus = [], []
        for r in range(args.repeats + 1):
            if args.barrier:
                if r == 0:
                    print(json.dumps({"ready": B}), flush=True)
                line = sys.stdin.readline()
                if line.strip() != "go":
                    return
            t1, c1 = time.perf_counter(), _cpu()
            jax.block_until_ready(run_many(x, fcfg, noise))
            times.append(time.perf_counter() - t1)
            cpus.append(_cpu() - c1)
            if args.barrier:
                print(json.dumps({"done": B}), flush=True)
        warm = statistics.median(times[1:])
        cpu = statistics.median(cpus[1:])
        print(json.dumps({"B": B, "devices": jax.device_count(), "compile_s": times[0] - warm, "run_s": warm,
                          "times": times, "steps": steps, "sim_s": sim_s, "cpu_s": cpu}), flush=True)  # fmt: skip


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


def _cmd(args: argparse.Namespace, devices: int, batches: str, seed0: int, barrier: bool) -> list[str]:
    c = [sys.executable, os.path.abspath(__file__), "--child", "--devices", str(devices), "--batches", batches,
         "--repeats", str(args.repeats), "--duration", str(args.duration), "--seed0", str(seed0)]  # fmt: skip
    return c + (["--barrier"] if barrier else [])


def _run_devices(args: argparse.Namespace, n: int, batches: list[int]) -> dict[int, dict]:
    res = subprocess.run(_cmd(args, n, ",".join(map(str, batches)), 0, False), capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"devices {n} failed:\n{res.stderr[-3000:]}")
    rows = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    return {r["B"]: r for r in rows if "B" in r}


def _pin(core: int | None) -> Callable[[], None] | None:
    """A ``preexec_fn`` that pins the child to ``core`` before it starts (``None``: none)."""
    return None if core is None else (lambda: os.sched_setaffinity(0, {core}))


def _run_workers(args: argparse.Namespace, n: int, batches: list[int]) -> dict[int, dict]:
    out: dict[int, dict] = {}
    for B in batches:
        if B < n:
            continue
        per = [B // n + (i < B % n) for i in range(n)]
        seed0 = [sum(per[:i]) for i in range(n)]
        cores = worker_cores(n)  # each worker on its own core, as jaxnav.batch.WorkerPool does
        procs = [subprocess.Popen(_cmd(args, 1, str(per[i]), seed0[i], True), stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, preexec_fn=_pin(cores[i] if cores else None))
                 for i in range(n)]  # fmt: skip

        def expect(p: subprocess.Popen, key: str) -> dict:
            while True:
                line = p.stdout.readline()  # type: ignore[union-attr]
                if not line:
                    raise SystemExit(f"workers {n}: a worker exited early")
                if line.startswith("{") and key in (d := json.loads(line)):
                    return d

        for p in procs:
            expect(p, "ready")
        times = []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            for p in procs:
                p.stdin.write("go\n")  # type: ignore[union-attr]
                p.stdin.flush()  # type: ignore[union-attr]
            for p in procs:
                expect(p, "done")
            times.append(time.perf_counter() - t0)
        reports = [expect(p, "B") for p in procs]
        for p in procs:
            p.stdin.close()  # type: ignore[union-attr]
            p.wait()
        warm = statistics.median(times[1:])
        out[B] = {"B": B, "compile_s": max(r["compile_s"] for r in reports), "run_s": warm, "times": times,
                  "steps": reports[0]["steps"], "cpu_s": sum(r["cpu_s"] for r in reports)}  # fmt: skip
    return out


def _load(res: dict[int, dict]) -> dict[int, dict]:
    """Note the 1-min load average (other users of the machine show up here)."""
    for r in res.values():
        r["load"] = os.getloadavg()[0]
    return res


def _brief(res: dict[int, dict]) -> str:
    return ", ".join(f"B={B}: compile {r['compile_s']:.1f} s, run {r['run_s']:.2f} s" for B, r in res.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=215.0, help="paper-loop duration, s (default 215)")
    ap.add_argument("--batches", default="1,8,32", help="batch sizes (default 1,8,32; add 200 if time allows)")
    ap.add_argument("--devices", default="1,2,4", help="host device counts (default 1,2,4)")
    ap.add_argument("--workers", default="2,4", help="worker process counts (default 2,4; '' for none)")
    ap.add_argument("--repeats", type=int, default=3, help="warm calls per setting (median)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--barrier", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--seed0", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.devices = int(args.devices)
        _child(args)
        return
    batches = [int(b) for b in args.batches.split(",")]
    print(f"paper-loop {args.duration:g} s, trifocal sequential, float64; {os.cpu_count()} cores; "
          f"median of {args.repeats} warm calls", flush=True)  # fmt: skip
    results: list[tuple[str, dict[int, dict]]] = []
    for n in [int(d) for d in args.devices.split(",") if d]:
        results.append((f"devices {n}", _load(_run_devices(args, n, batches))))
        print(f"  done: devices {n}: {_brief(results[-1][1])}", flush=True)
    for n in [int(w) for w in args.workers.split(",") if w]:
        results.append((f"workers {n}", _load(_run_workers(args, n, batches))))
        print(f"  done: workers {n}: {_brief(results[-1][1])}", flush=True)
    base = dict(results[0][1])
    rows = [("setting", "B", "compile s", "run s", "runs/s", "IMU steps/s", "vs 1 device", "CPU %", "load")]
    for name, res in results:
        for B in batches:
            if B not in res:
                rows.append((name, str(B), "-", "-", "-", "-", "-", "-", "-"))
                continue
            r = res[B]
            rate = B / r["run_s"]
            sp = base[B]["run_s"] / r["run_s"] if B in base else float("nan")
            cpu = 100 * r["cpu_s"] / r["run_s"]
            rows.append((name, str(B), f"{r['compile_s']:.1f}", f"{r['run_s']:.2f}", f"{rate:.2f}",
                         f"{rate * r['steps']:.3g}", f"{sp:.2f}x", f"{cpu:.0f}", f"{r['load']:.1f}"))  # fmt: skip
    from jaxnav.cli.common import print_table  # here: the child processes set XLA_FLAGS before importing jax

    print()
    print_table(rows)
    print("\ngoal: >= 1.6x one device/worker when using both cores (devices 2 / workers 2, B >= 8)")


if __name__ == "__main__":
    main()
