"""The real-data table of issue 5: ATE of INS only, epipolar, three-view and trifocal, and the
trifocal update time, on every shared sequence.

Sequences: 1LoopDown (sfly; real IMU and Vicon, synthetic 50 Hz downward camera), the EqVIO
replay of V1_01 (real IMU and real feature tracks), every shared EuRoC sequence and TUM-VI
room (real IMU and truth, synthetic cam0 along the truth).  Each runs ``--duration`` s
(default 20) from 0.25 s before its motion onset, 0.2 s keyframes, 48 feature slots; all
inputs are padded to the same shapes so that each method compiles once.  The update time is
that of one jitted trifocal triplet update (``jaxnav.evaluate.time_updates``, after compile).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/real_data_table.py [--out DIR]`` (about 5 min
here); prints a Markdown table and writes ``DIR/real_data_table.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from jaxnav.jax_setup import configure_jax

configure_jax()  # float64 and the compilation cache (a study, not a timing)

from jaxnav import datasets as ds
from jaxnav.choices import METHODS
from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.results import summarize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    K = int(round(a.duration / 0.2))
    cases = [("sfly", "shared", "synthetic"), ("eqvio", "shared", "tracks")]
    cases += [("euroc", n, "synthetic") for n in sorted(ds.SHARED_EUROC)]
    cases += [("tumvi", n, "synthetic") for n in sorted(ds.SHARED_TUMVI)]
    rows = {}
    for dataset, path, features in cases:
        t0 = time.perf_counter()
        seq, tracks = load_dataset(dataset, path)
        start = 5.0 if dataset == "eqvio" else None
        try:
            prep = prepare(dataset, seq, features=features, tracks=tracks, start=start, num_keyframes=K, pad_to=44,
                              max_features=48, keyframe_every=10 if dataset == "sfly" else 4)  # fmt: skip
        except (ValueError, OSError) as e:
            print(f"{dataset} {path}: skipped ({e})")
            continue
        name = f"{dataset} {seq.name}" + (f" ({features})" if features != "synthetic" else "")
        res = {m: run_method(prep, m, timing=(m == "trifocal"), max_timed=40) for m in METHODS}
        summ = {m: summarize(prep, r) for m, r in res.items()}
        rows[name] = {
            "seconds": float(prep.kf_t[-1] - prep.kf_t[0]),
            "triplets_scheduled": int(np.asarray(prep.inputs.schedule.do_seq).sum()),
            **{f"ate_{m}_m": summ[m]["ate_rmse_m"] for m in METHODS},
            "trifocal_features_per_update": summ["trifocal"]["features_per_update_mean"],
            "trifocal_update_ms_median": summ["trifocal"]["update_time_ms_median"],
            "trifocal_update_ms_max": summ["trifocal"]["update_time_ms_max"],
        }
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"\n| sequence ({a.duration:g} s) | INS only | epipolar | three-view | trifocal | features/update | "
          "update ms median / max |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(fmt(r[f"ate_{m}_m"]) for m in METHODS)
              + f" | {r['trifocal_features_per_update']:.1f} | {fmt(r['trifocal_update_ms_median'])} / "
              f"{fmt(r['trifocal_update_ms_max'])} |")  # fmt: skip
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "real_data_table.json").write_text(json.dumps(rows, indent=2))
        print(f"wrote {a.out / 'real_data_table.json'}")


if __name__ == "__main__":
    main()
