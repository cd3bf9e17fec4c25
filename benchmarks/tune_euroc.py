"""Noise tuning on real EuRoC IMU data with synthetic features (issue 6, real-IMU part).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/tune_euroc.py [--steps 40] [--out DIR]``
(about 15 min here with the defaults).  It tunes the IMU noise densities of the trifocal
filter on 20 s segments of the training sequences (real IMU, a synthetic camera along the
real ground truth, ``jaxnav.pipeline``), starting from the datasheet values in EuRoC's
``imu0/sensor.yaml``.  Each loss runs once: ``nll``, which needs no truth, and ``position``.

Held out: every segment of the other sequences, each with several feature draws (landmark
field and pixel noise), so that one unlucky draw does not decide the comparison.  Printed
(and written to ``DIR/tune_euroc.json``): the tuned densities, and per held-out sequence the
median position RMSE (ATE without alignment; the filter starts from the truth) with the
datasheet and the tuned values, the fraction of held-out runs each tuned set improves and
the geometric mean of the paired ratios tuned / datasheet.  Segments where fewer than half
of the triplets can be scheduled (the vehicle stands still) are left out and named.
The pixel σ (1 px, synthetic) and the P0 scale are held fixed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from jaxnav.jax_setup import set_cpu_flags  # noqa: E402

set_cpu_flags()  # jaxnav's XLA:CPU flags, before JAX starts its backend

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxnav.jax_setup import configure_jax  # noqa: E402

configure_jax()  # float64 and the compilation cache (a study, not a timing)

from jaxnav.datasets import load_shared_euroc  # noqa: E402
from jaxnav.filter import FilterConfig, run_filter  # noqa: E402
from jaxnav.pipeline import motion_onset, prepare  # noqa: E402
from jaxnav.tune import DEFAULT_FIXED, NoiseParams, TuneConfig, stack_inputs, trainable_mask, tune  # noqa: E402
from jaxnav.types import NavState  # noqa: E402

K, L, M = 100, 44, 48  # 20 s of 0.2 s keyframes, IMU steps per interval, feature slots
SEGMENT_S = 20.0


def segments(name: str, count: int, seeds: list[int]) -> list:  # noqa: ANN001
    """Up to ``count`` consecutive 20 s segments of ``name`` from its motion onset, each with
    every feature seed in ``seeds``; segments that run past the data are left out."""
    seq = load_shared_euroc(name)
    t_begin = max(float(seq.t[0]), float(seq.truth.t[0]))
    t_end = min(float(seq.t[-1]), float(seq.truth.t[-1]))
    first = max(0.0, motion_onset(seq.truth) - 0.25 - t_begin)
    out = []
    for j in range(count):
        start = first + j * SEGMENT_S
        if t_begin + start + SEGMENT_S + 1.0 > t_end:
            break
        for s in seeds:
            p = prepare("euroc", seq, features="synthetic", start=start, num_keyframes=K, pad_to=L, max_features=M,
                        seed=s)  # fmt: skip
            n = int(np.asarray(p.inputs.schedule.do_seq).sum())
            if n < (K - 2) // 2:  # e.g. the vehicle stands still: no baseline, an INS-only segment
                skipped = p.provenance["skipped_triplets"]
                print(f"{name}[{j}]: left out, only {n} of {K - 2} triplets scheduled ({skipped})")
                break
            out.append((f"{name}[{j}] seed {s}", p))
    return out


def position_rmse(p, noise) -> float:  # noqa: ANN001
    out = run_filter(p.inputs, FilterConfig(), noise)
    e = np.linalg.norm(np.asarray(out.nav.p) - p.truth_p, axis=1)[p.truth_valid]
    return float(np.sqrt(np.mean(e**2))) if np.isfinite(e).all() else float("inf")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--train", default="V1_02,V1_03,MH_03")
    ap.add_argument("--held", default="V1_01,V2_01,V2_02,MH_01,MH_04")
    ap.add_argument("--segments", type=int, default=2, help="20 s segments per sequence")
    ap.add_argument("--seeds", type=int, default=2, help="feature draws per held-out segment")
    ap.add_argument("--batch-size", type=int, default=4, help="training segments per optimizer step")
    ap.add_argument("--losses", default="nll,position", help="comma list of nll, position, nees")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    train = [p for n in a.train.split(",") for _, p in segments(n, a.segments, [0])]
    held = [x for n in a.held.split(",") for x in segments(n, a.segments, list(range(100, 100 + a.seeds)))]
    print(f"{len(train)} training segments, {len(held)} held-out runs ({time.perf_counter() - t0:.0f} s to prepare)")
    sheet = NoiseParams.from_noise(train[0].noise)
    inputs = stack_inputs([p.inputs for p in train])
    z = jnp.zeros((K, 3))
    truth = stack_inputs([NavState(jnp.asarray(p.truth_p), z, jnp.zeros((K, 3, 3)), z, z) for p in train])
    tuned = {"datasheet": sheet}
    for loss in a.losses.split(","):
        tc = TuneConfig(loss=loss, steps=a.steps, learning_rate=0.15, batch_size=min(a.batch_size, len(train)),
                        trainable=trainable_mask(fixed=(*DEFAULT_FIXED, "log_pixel_sigma")))  # fmt: skip
        t1 = time.perf_counter()
        res = tune(sheet, inputs, FilterConfig(), tc, truth=truth)
        tuned[loss] = res.final
        print(f"tuned {loss}: {time.perf_counter() - t1:.0f} s, skipped steps {list(res.skipped)}", flush=True)
    names = list(tuned)
    keys = list(sheet.physical())[:4]
    print("\nIMU noise densities (datasheet = EuRoC imu0/sensor.yaml)\n")
    print(f"{'parameter':42s} " + " ".join(f"{n:>10s}" for n in names))
    for k in keys:
        print(f"{k:42s} " + " ".join(f"{tuned[n].physical()[k]:10.3g}" for n in names))
    rows = {}
    for label, p in held:
        rows[label] = {n: position_rmse(p, tuned[n].to_noise()) for n in names}
        print(f"  {label:22s} " + " ".join(f"{rows[label][n]:8.3f}" for n in names), flush=True)
    print(f"\nheld-out position RMSE [m], median over segments x feature draws ({K * 0.2:g} s each)\n")
    print(f"{'sequence':10s} {'runs':>4s} " + " ".join(f"{n:>10s}" for n in names))
    per_seq = {}
    for seq in a.held.split(","):
        r = [v for k, v in rows.items() if k.startswith(seq + "[")]
        if r:
            per_seq[seq] = {n: float(np.median([x[n] for x in r])) for n in names}
            print(f"{seq:10s} {len(r):4d} " + " ".join(f"{per_seq[seq][n]:10.3f}" for n in names))
    allr = list(rows.values())
    med = {n: float(np.median([x[n] for x in allr])) for n in names}
    better = {n: float(np.mean([x[n] < x["datasheet"] for x in allr])) for n in names if n != "datasheet"}
    # paired: geometric mean over held-out runs of tuned / datasheet RMSE
    ratio = {n: float(np.exp(np.mean([np.log(x[n] / x["datasheet"]) for x in allr]))) for n in better}
    print(f"{'all':10s} {len(allr):4d} " + " ".join(f"{med[n]:10.3f}" for n in names))
    print("\nfraction of held-out runs where the tuned values beat the datasheet: "
          + ", ".join(f"{n} {v:.2f}" for n, v in better.items()))  # fmt: skip
    print("geometric mean of tuned / datasheet RMSE over the held-out runs: "
          + ", ".join(f"{n} {v:.3f}" for n, v in ratio.items()))  # fmt: skip
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        report = {
            "train": [p.name for p in train], "steps": a.steps,
            "noise": {n: tuned[n].physical() for n in names},
            "held_out_rmse_m": rows, "median_by_sequence_m": per_seq, "median_all_m": med,
            "fraction_better_than_datasheet": better, "geometric_mean_ratio_to_datasheet": ratio,
        }  # fmt: skip
        (a.out / "tune_euroc.json").write_text(json.dumps(report, indent=2, default=float))
        print(f"wrote {a.out / 'tune_euroc.json'}")


if __name__ == "__main__":
    main()
