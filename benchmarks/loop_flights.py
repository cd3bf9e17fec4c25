"""Loop updates on the shared real-IMU flights (issue 35): ATE (no alignment, m) of INS only,
trifocal with sequential updates only, and trifocal with loop updates too (``--updates both``)
by its loop prior: the old independent pair (``loop_prior="independent"``) and the Schmidt
anchors (MATH.md §9.9, the default), and the exact anchors (``"full"``: the anchors corrected
too); ``--smooth``: the iterated smoother over the flight with its loop triplets
(:func:`jaxnav.smooth.smooth_iterated`, its filter on exact anchors).

Sequences: 1LoopDown (sfly: real IMU and Vicon, synthetic downward camera), the shared EuRoC
sequences and TUM-VI rooms (real IMU and truth, synthetic cam0 along the truth), whole, each
from 0.25 s before its motion onset.  A flight whose schedule finds no loop triplet (it does
not revisit a place seen at least ``loop_min_age`` s before) is listed with ``no loops``.
The issue's check: with loops, ATE ≤ sequential-only and never above INS only.

``--noise noise.json`` runs every flight on a noise file (:mod:`jaxnav.noise_file`, e.g. from
``jaxnav tune euroc ...``) instead of each dataset's datasheet figures; a flight the file was
tuned on is marked ``(trained)``.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/loop_flights.py [--only NAME,...] [--noise FILE]
[--priors schmidt,full] [--smooth] [--config JSON] [--out DIR]`` (every flight and configuration compiles
once: minutes per flight); prints a Markdown table and writes ``DIR/loop_flights.json``.
Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

#: the loop priors the table can hold (FilterConfig.loop_prior)
PRIORS = ("independent", "schmidt", "full")
from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

from jaxnav.jax_setup import configure_jax

configure_jax()  # float64 and the compilation cache (a study, not a timing)

from jaxnav import datasets as ds
from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.noise_file import read_noise_file
from jaxnav.results import summarize


def cases() -> list[tuple[str, str]]:
    return (
        [("sfly", "shared")]
        + [("euroc", n) for n in sorted(ds.SHARED_EUROC)]
        + [("tumvi", n) for n in sorted(ds.SHARED_TUMVI)]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma list of sequence names to run (default all)")
    ap.add_argument(
        "--config",
        default="{}",
        help="JSON of FilterConfig fields for every trifocal run (e.g. '{\"regate_below\": 0.5}')",
    )
    ap.add_argument("--noise", type=Path, default=None, help="noise file for every flight (default: datasheets)")
    ap.add_argument("--priors", default="independent,schmidt",
                    help="comma list of loop priors to run (independent, schmidt, full)")
    ap.add_argument("--smooth", action="store_true",
                    help="also the iterated smoother with loop triplets (its filter on exact anchors, jaxnav.smooth)")
    a = ap.parse_args()
    priors = tuple(x.strip() for x in a.priors.split(",") if x.strip())
    model = read_noise_file(a.noise) if a.noise is not None else None
    data = model.provenance.get("data", "") if model is not None else ""
    trained = data if isinstance(data, str) else " ".join(map(str, data))  # the training segments' labels
    only = {x.strip() for x in a.only.split(",") if x.strip()}
    rows: dict[str, dict] = {}
    for dataset, path in cases():
        t0 = time.perf_counter()
        seq, tracks = load_dataset(dataset, path)
        if only and seq.name not in only:
            continue
        name = f"{dataset} {seq.name}"
        try:
            kw = {"features": "synthetic", "tracks": tracks, "start": None, "noise_model": model}
            seq_prep = prepare(dataset, seq, **kw)
            both = prepare(dataset, seq, updates="both", **kw)
        except (ValueError, OSError) as e:
            print(f"{name}: skipped ({e})", flush=True)
            continue
        loops = int(both.inputs.schedule.do_loop.sum())
        row: dict = {"seconds": float(seq_prep.kf_t[-1] - seq_prep.kf_t[0]), "loop_triplets": loops,
                     "trained": bool(trained) and seq.name in trained}  # fmt: skip
        row["ins"] = summarize(seq_prep, run_method(seq_prep, "ins", timing=False))["ate_rmse_m"]
        seq_r = run_method(seq_prep, "trifocal", timing=False, config=json.loads(a.config))
        row["sequential"] = summarize(seq_prep, seq_r)["ate_rmse_m"]
        for prior in PRIORS:
            if loops and prior in priors:
                r = run_method(both, "trifocal", timing=False, config={**json.loads(a.config), "loop_prior": prior})
                row[prior] = summarize(both, r)["ate_rmse_m"]
            else:
                row[prior] = None
        row["smoothed"] = None
        if a.smooth and loops:
            try:
                r = run_method(both, "trifocal", timing=False, config=json.loads(a.config), smooth=True)
                row["smoothed"] = summarize(both, r)["smoothed"]["ate_rmse_m"]
            except ValueError as e:  # e.g. the smoother's tape over its memory limit
                row["smoothed_refused"] = str(e)
                print(f"{name}: smoother refused: {e}", flush=True)
        rows[name] = row
        print(f"{name}: {time.perf_counter() - t0:.0f} s wall: {row}", flush=True)
        if a.out is not None:
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / "loop_flights.json").write_text(json.dumps(rows, indent=2))
    fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    print("\n| flight | s | loop triplets | INS only | trifocal sequential | with loops, independent pair | "
          "with loops, Schmidt anchors | with loops, exact anchors | with loops, smoothed |\n"
          "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    for name, r in rows.items():
        cells = [fmt(r[k]) if r["loop_triplets"] or k in ("ins", "sequential") else "no loops"
                 for k in ("ins", "sequential", *PRIORS, "smoothed")]  # fmt: skip
        mark = " (trained)" if r.get("trained") else ""
        print(f"| {name}{mark} | {r['seconds']:.0f} | {r['loop_triplets']} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
