"""The real-data noise-tuning study (issue 32): ``jaxnav tune``'s workflow on the shared EuRoC
flights, each loss, applied to every other shared flight and to the real MH_05 part-1 images.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/tune_real_study.py [--steps 30] [--out DIR]``.

For each loss (``nll``: no truth; ``position``): the four IMU densities are tuned from the
``sensor.yaml`` datasheet values on 20 s segments of the training flights (real IMU,
synthetic features along the real truth, :mod:`jaxnav.tune_real`), with the consistent update
(``FilterConfig()``).  Then every held-out flight's segments are filtered with the datasheet
and each tuned set (ATE without alignment; the filter starts from the truth), and the whole
MH_05 part-1 image sequence (KLT front end) with each.  Printed and written to
``DIR/tune_real_study.json`` (and each tuned set to ``DIR/noise_<loss>.json``): the tuned
densities against the datasheet, the training NIS per dof before and after, and per held-out
flight the median ATE ratio tuned / datasheet.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from jaxnav.jax_setup import set_cpu_flags

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import numpy as np

from jaxnav.jax_setup import configure_jax

configure_jax()

from jaxnav.noise_file import write_noise_file
from jaxnav.tune import PHYSICAL_KEYS, TuneConfig, trainable_mask, tune
from jaxnav.tune_real import (
    IMU_FREE,
    geometric_mean_ratio,
    intervals,
    pad_segments,
    real_segments,
    segment_errors,
    stack_segments,
    start_params,
    tuned_model,
)
from jaxnav.types import FilterConfig


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--train", default="V1_02,V1_03,MH_03")
    ap.add_argument("--held", default="V1_01,V2_01,V2_02,MH_01,MH_04")
    ap.add_argument("--segments", type=int, default=2, help="20 s segments per flight")
    ap.add_argument("--losses", default="nll,position")
    ap.add_argument("--images", default="euroc_MH05_images_part1", help="shared real-image folder ('' to skip)")
    ap.add_argument("--out", type=Path, default=Path("runs/tune_real_study"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    say = lambda m: print(f"[{time.perf_counter() - t0:6.0f} s] {m}", flush=True)  # noqa: E731
    train = [s for n in a.train.split(",") for s in real_segments("euroc", n, segment_s=20.0, count=a.segments,
                                                                  progress=say)]  # fmt: skip
    held = [s for n in a.held.split(",") for s in real_segments("euroc", n, segment_s=20.0, count=a.segments, seed=100,
                                                                progress=say)]  # fmt: skip
    L = -(-max(intervals(s) for s in train) // 4) * 4
    train, held = pad_segments(train, L), pad_segments(held, L)
    inputs, truth = stack_segments(train)
    sheet = start_params(train)
    cfg = FilterConfig()
    tuned = {"datasheet": sheet}
    for loss in a.losses.split(","):
        imu_only = trainable_mask(fixed=tuple(k for k in PHYSICAL_KEYS if k not in IMU_FREE))
        tc = TuneConfig(loss=loss, steps=a.steps, learning_rate=0.15, batch_size=min(4, len(train)), trainable=imu_only)
        res = tune(sheet, inputs, cfg, tc, truth=truth)
        tuned[loss] = res.final
        prov = {
            "data": [s.label for s in train],
            "loss": loss,
            "steps": a.steps,
            "study": "benchmarks/tune_real_study.py",
        }
        write_noise_file(a.out / f"noise_{loss}.json", tuned_model(res.final, train, prov), overwrite=True)
        say(f"tuned {loss}: loss {res.loss[0]:.5g} -> {res.loss[-1]:.5g}, skipped steps {res.skipped}")
    names = list(tuned)
    rows: dict[str, dict] = {}
    for s in train + held:
        rows[s.label] = {n: segment_errors(s, tuned[n].to_noise(), cfg) for n in names}
        role = "train" if s in train else "held"
        say(f"{s.label:10s} {role}  " + "  ".join(f"{n} {rows[s.label][n]['ate_rmse_m'] or float('nan'):.3f} m"
                                                  for n in names))  # fmt: skip
    images = {}
    if a.images:
        from jaxnav.datasets import data_root
        from jaxnav.episodes.load import load_dataset
        from jaxnav.episodes.real import prepare
        from jaxnav.filter import run_filter
        from jaxnav.metrics import ate

        seq, _ = load_dataset("euroc", str(data_root() / a.images))
        ep = prepare("euroc", seq, features="images", start=None)
        for n in names:
            noise = tuned[n].to_noise()._replace(pixel_sigma=ep.noise.pixel_sigma)  # the KLT front end's 0.3 px
            out = run_filter(ep.inputs, cfg, noise)
            p = np.asarray(out.nav.p)
            v = ep.truth_valid
            images[n] = ate(p[v], ep.truth_p[v], align="none").rmse if np.isfinite(p).all() else None
        say("MH_05 part-1 images, trifocal ATE: " + ", ".join(f"{n} {images[n]:.3f} m" for n in names))
    print("\nIMU noise densities (datasheet = EuRoC imu0/sensor.yaml)\n")
    print(f"{'parameter':42s} " + " ".join(f"{n:>10s}" for n in names) + "   " +
          " ".join(f"{n + '/sheet':>14s}" for n in names[1:]))  # fmt: skip
    for k in IMU_FREE:
        key = PHYSICAL_KEYS[k]
        vals = [tuned[n].physical()[key] for n in names]
        print(f"{key:42s} " + " ".join(f"{v:10.3g}" for v in vals) + "   " +
              " ".join(f"{v / vals[0]:14.2f}" for v in vals[1:]))  # fmt: skip
    print("\nheld-out ATE, median ratio tuned / datasheet per flight (20 s segments)\n")
    flights = sorted({lab.split("[")[0] for lab in rows if lab not in {s.label for s in train}})
    per = {}
    for f in flights:
        labs = [lab for lab in rows if lab.startswith(f + "[")]
        base = [rows[x]["datasheet"]["ate_rmse_m"] for x in labs]
        per[f] = {n: geometric_mean_ratio([rows[x][n]["ate_rmse_m"] for x in labs], base) for n in names[1:]}
        print(f"{f:8s} {len(labs):2d} segments  " + "  ".join(f"{n} {per[f][n]:.3f}" for n in names[1:]))
    nis = {n: float(np.median([rows[s.label][n]["nis_per_dof"] for s in train])) for n in names}
    print("\ntraining NIS per dof (median): " + ", ".join(f"{n} {v:.2f}" for n, v in nis.items()))
    report = {"train": [s.label for s in train], "held": [s.label for s in held], "steps": a.steps,
              "noise": {n: tuned[n].physical() for n in names}, "segments": rows, "held_out_ratio_by_flight": per,
              "training_nis_per_dof_median": nis, "mh05_images_trifocal_ate_m": images,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    (a.out / "tune_real_study.json").write_text(json.dumps(report, indent=2, default=float))
    print(f"\nwrote {a.out / 'tune_real_study.json'} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
