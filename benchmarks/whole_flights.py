"""Every shared real-IMU flight, whole, with each constraint before and after the
linearization fixes of issue 13 (MATH.md §9.6-9.8): ATE (no alignment) in metres.

Sequences: 1LoopDown (sfly: real IMU and Vicon, synthetic downward camera), the 8 shared
EuRoC sequences and the 6 TUM-VI rooms (real IMU and truth, synthetic cam0 along the truth),
EqVIO's real feature tracks of V1_01 and the real MH_05 images (part 1).  Each starts 0.25 s
before its motion onset and runs to the end of its IMU and truth.  "before" is the
linearization of the previous release (image points at the measured pixels, standard error
coordinates, Gauss-Newton mean, no joint NIS test); "after" is ``FilterConfig()``.  The
check of issue 13: trifocal never ends above INS only and stays within 1.5× of epipolar.

``--before JSON`` replaces the "before" configuration by other :class:`~jaxnav.types.FilterConfig`
fields (e.g. ``'{"iterations": 1}'``: one linearization against the default two, issue 35
item 6), ``--methods`` restricts the constraints.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/whole_flights.py [--out DIR] [--only NAME,...]``
(about 40 min here: every sequence and configuration compiles once); prints a Markdown table
and writes ``DIR/whole_flights.json``.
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

BEFORE = {"image_points": "measured", "coordinates": "standard", "mean_jacobian": "iterate",
          "joint_gate_probability": None}  # fmt: skip
CONSTRAINTS = ("epipolar", "threeview", "trifocal")


def cases() -> list[tuple[str, str, str, dict]]:
    out = [("sfly", "shared", "synthetic", {})]
    out += [("euroc", n, "synthetic", {}) for n in sorted(ds.SHARED_EUROC)]
    out += [("tumvi", n, "synthetic", {}) for n in sorted(ds.SHARED_TUMVI)]
    out += [("eqvio", "shared", "tracks", {"start": 5.0})]
    from jaxnav.datasets.paths import data_root

    mh05 = data_root() / "euroc_MH05_images_part1"
    out += [("euroc", str(mh05), "images", {"keyframe_every": 2})]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma list of sequence names to run (default all)")
    ap.add_argument("--before", default=None, help="JSON of the FilterConfig fields of the 'before' column")
    ap.add_argument("--methods", default=",".join(CONSTRAINTS), help="comma list of constraints")
    a = ap.parse_args()
    before = BEFORE if a.before is None else json.loads(a.before)
    methods = tuple(m.strip() for m in a.methods.split(","))
    only = {x.strip() for x in a.only.split(",") if x.strip()}
    rows = {}
    for dataset, path, features, kw in cases():
        t0 = time.perf_counter()
        seq, tracks = load_dataset(dataset, path)
        if only and seq.name not in only:
            continue
        try:
            prep = prepare(dataset, seq, features=features, tracks=tracks, start=kw.pop("start", None), **kw)
        except (ValueError, OSError) as e:
            print(f"{dataset} {path}: skipped ({e})", flush=True)
            continue
        name = f"{dataset} {seq.name}" + (f" ({features})" if features != "synthetic" else "")
        row: dict = {"seconds": float(prep.kf_t[-1] - prep.kf_t[0]), "keyframes": len(prep.kf_t)}
        ins = summarize(prep, run_method(prep, "ins", timing=False))
        row["ins"] = ins["ate_rmse_m"]
        for m in methods:
            for label, cfg in (("before", before), ("after", {})):
                s = summarize(prep, run_method(prep, m, timing=False, config=cfg))
                row[f"{m}_{label}"] = s["ate_rmse_m"]
                row[f"{m}_{label}_responses"] = s["joint_test_responses"]
        t, e = row.get("trifocal_after"), row.get("epipolar_after")
        row["check"] = bool(t is not None and row["ins"] is not None and t <= row["ins"] and e is not None
                            and t <= 1.5 * e)  # fmt: skip
        rows[name] = row
        print(f"{name}: {row['seconds']:.0f} s flight, {time.perf_counter() - t0:.0f} s wall: "
              + ", ".join(f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float) and k != "seconds"),
              flush=True)  # fmt: skip
        if a.out is not None:  # after every flight: a long run that stops keeps what it did
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / "whole_flights.json").write_text(json.dumps(rows, indent=2))
    fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    print("\n| flight | s | INS only | epipolar before → after | three-view before → after | "
          "trifocal before → after | trifocal ≤ INS and ≤ 1.5 × epipolar |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for name, r in rows.items():
        cells = [f"{fmt(r.get(m + '_before'))} → {fmt(r.get(m + '_after'))}" for m in CONSTRAINTS]
        print(f"| {name} | {r['seconds']:.0f} | {fmt(r['ins'])} | " + " | ".join(cells)
              + f" | {'yes' if r['check'] else 'no'} |")  # fmt: skip
    if a.out is not None:
        print(f"wrote {a.out / 'whole_flights.json'}")


if __name__ == "__main__":
    main()
