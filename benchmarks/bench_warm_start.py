"""What a user waits for when a command runs again (issue 15): cold, warm, and warm without
the traced-program cache.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_warm_start.py [--repeats 3]``.

Each command runs as its own process (what a user starts), with a fresh temporary cache
folder (``JAXNAV_CACHE_DIR``), in three states:

* ``cold``: the folder is empty (every program is traced and compiled);
* ``warm``: the same command again: compiled programs come from JAX's persistent compilation
  cache and traced programs from ``<cache>/programs`` (:mod:`jaxnav.program_cache`);
* ``warm, no program cache``: the same with ``JAXNAV_PROGRAM_CACHE=off``, so every program is
  traced again and only its compile is skipped (jaxnav before the program cache).

The commands:

* ``simulate``: ``jaxnav simulate --method trifocal --runs 1 --duration 30 --mode sequential
  --workers 1`` (issue 15's goal: ≤ 12 s cold, ≤ 5 s warm);
* ``tune``: ``jaxnav tune mems-loop --steps 3 --runs 2 --holdout 1 --duration 4`` (the gradient
  of the NLL through the filter: its tracing is what the program cache keeps).

Wall seconds per command, median of ``--repeats`` runs for the warm states (one cold run).
Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {
    "simulate": [
        "simulate",
        "--method",
        "trifocal",
        "--runs",
        "1",
        "--duration",
        "30",
        "--mode",
        "sequential",
        "--workers",
        "1",
    ],  # fmt: skip
    "tune": ["tune", "mems-loop", "--steps", "3", "--runs", "2", "--holdout", "1", "--duration", "4"],
}


def _run(args: list[str], cache: Path, out: Path, program_cache: bool) -> float:
    env = dict(os.environ, JAXNAV_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    if not program_cache:
        env["JAXNAV_PROGRAM_CACHE"] = "off"
    cmd = [sys.executable, "-c", "from jaxnav.cli import main; raise SystemExit(main())", *args,
           "--out", str(out), "--force"]  # fmt: skip
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=str(ROOT), capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{r.stderr[-3000:]}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per warm state (median)")
    ap.add_argument("--only", default="", help="comma list of commands (default: all)")
    a = ap.parse_args()
    only = {x.strip() for x in a.only.split(",") if x.strip()}
    rows = []
    for name, args in COMMANDS.items():
        if only and name not in only:
            continue
        with tempfile.TemporaryDirectory(prefix="jaxnav-warm-") as tmp:
            cache, out = Path(tmp) / "cache", Path(tmp) / "out"
            cold = _run(args, cache, out, True)
            print(f"[bench_warm_start] {name}: cold {cold:.1f} s", flush=True)
            warm = statistics.median(_run(args, cache, out, True) for _ in range(a.repeats))
            print(f"[bench_warm_start] {name}: warm {warm:.1f} s", flush=True)
            plain = statistics.median(_run(args, cache, out, False) for _ in range(a.repeats))
            print(f"[bench_warm_start] {name}: warm, no program cache {plain:.1f} s", flush=True)
        rows.append((name, cold, warm, plain))
    load = os.getloadavg()[0]
    print(f"\nwall seconds per command (its own process; warm: median of {a.repeats}); load {load:.1f} after")
    print("\n| command | cold | warm | warm, no program cache | saved by the program cache |")
    print("|---|---|---|---|---|")
    for name, cold, warm, plain in rows:
        print(f"| {name} | {cold:.1f} | {warm:.1f} | {plain:.1f} | {plain - warm:.1f} s ({plain / warm:.2f}x) |")


if __name__ == "__main__":
    main()
