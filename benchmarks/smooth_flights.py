"""The iterated smoother on every shared real-IMU flight, whole (issue 33: "smoothed ≤ filtered
ATE on each"): trifocal with sequential updates, ATE (no alignment, m) of the filter, of one
RTS pass and after each relinearized pass (:func:`jaxnav.smooth.smooth_iterated`), and the
SE(3)-aligned ATE of the filter and of the last pass.

Sequences: as ``benchmarks/loop_flights.py`` (1LoopDown: real IMU and Vicon, synthetic
downward camera; the shared EuRoC flights and TUM-VI rooms: real IMU and truth, synthetic
cam0 along the truth), whole, each from 0.25 s before its motion onset; and the real MH_05
part-1 images (KLT front end).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/smooth_flights.py [--only NAME,...] [--passes 3]
[--out DIR]`` (about 30 s per flight here); prints a Markdown table and writes
``DIR/smooth_flights.json``.  Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend


from jaxnav.jax_setup import configure_jax

configure_jax()  # float64 and the compilation cache (a study, not a timing)

from jaxnav import datasets as ds
from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.results import summarize


def cases() -> list[tuple[str, str, str]]:
    """``(dataset, path, features)`` of every flight."""
    return (
        [("sfly", "shared", "synthetic")]
        + [("euroc", n, "synthetic") for n in sorted(ds.SHARED_EUROC)]
        + [("tumvi", n, "synthetic") for n in sorted(ds.SHARED_TUMVI)]
        + [("euroc", str(ds.data_root() / "euroc_MH05_images_part1"), "images")]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma list of sequence names to run (default all)")
    ap.add_argument("--passes", type=int, default=3, help="the smoother's passes (default 3)")
    a = ap.parse_args()
    only = {x.strip() for x in a.only.split(",") if x.strip()}
    rows: dict[str, dict] = {}
    for dataset, path, features in cases():
        t0 = time.perf_counter()
        seq, tracks = load_dataset(dataset, path)
        if only and seq.name not in only:
            continue
        name = f"{dataset} {seq.name}" + (" (images)" if features == "images" else "")
        ep = prepare(dataset, seq, features=features, tracks=tracks, start=None)
        e = summarize(ep, run_method(ep, "trifocal", timing=False, smooth=True, smooth_passes=a.passes))
        sm = e["smoothed"]
        rows[name] = {"seconds": float(ep.kf_t[-1] - ep.kf_t[0]), "filter": e["ate_rmse_m"],
                      "filter_se3": e["ate_rmse_se3_m"], "passes": [q["ate_rmse_m"] for q in sm["passes"]],
                      "smoothed_se3": sm["ate_rmse_se3_m"]}  # fmt: skip
        print(f"{name}: {time.perf_counter() - t0:.0f} s wall: {rows[name]}", flush=True)
        if a.out is not None:
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / "smooth_flights.json").write_text(json.dumps(rows, indent=2))
    n = max((len(r["passes"]) for r in rows.values()), default=1)
    head = " | ".join(["one RTS pass"] + [f"pass {j}" for j in range(2, n + 1)])
    print(f"\n| flight | s | filter | {head} | filter SE(3) | smoothed SE(3) |\n|---" + "|---" * (n + 4) + "|")
    for name, r in rows.items():
        cells = [f"{x:.3f}" for x in r["passes"]] + ["-"] * (n - len(r["passes"]))
        print(f"| {name} | {r['seconds']:.0f} | {r['filter']:.3f} | " + " | ".join(cells)
              + f" | {r['filter_se3']:.3f} | {r['smoothed_se3']:.3f} |")  # fmt: skip
    worse = [k for k, r in rows.items() if r["passes"][-1] > r["filter"]]
    print(f"\nsmoothed above the filter: {worse or 'none'}")


if __name__ == "__main__":
    main()
