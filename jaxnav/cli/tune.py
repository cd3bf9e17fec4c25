"""``jaxnav tune``: gradient-based tuning of the noise model through the whole filter
(:mod:`jaxnav.tune`) on simulated runs, with held-out metrics before and after."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from jaxnav.cli.common import (
    add_cache_argument,
    build_world,
    configure_jax,
    json_default,
    prepare_out,
    preset,
    preset_names,
    print_table,
)


def cmd_tune(args: argparse.Namespace) -> int:
    """Tune the noise parameters on simulated runs of a preset; report before/after on held-out runs."""
    cache = configure_jax(args)
    from jaxnav import plots
    from jaxnav.experiments import filter_config, filter_noise, run_filter_seeds, simulated_batch
    from jaxnav.tune import LOSSES, PHYSICAL_KEYS, NoiseParams, TuneConfig, trainable_mask, tune

    cfg = preset(args.target, args.duration)
    for name, v in (("--steps", args.steps), ("--runs", args.runs), ("--holdout", args.holdout)):
        if v < 1:
            raise SystemExit(f"jaxnav: {name} must be at least 1")
    if args.init_scale <= 0:
        raise SystemExit("jaxnav: --init-scale must be positive")
    by_physical = {v: k for k, v in PHYSICAL_KEYS.items()}
    SHORT = {"log_accel_noise": "σa", "log_gyro_noise": "σg", "log_accel_bias_rw": "σba", "log_gyro_bias_rw": "σbg",
             "log_pixel_sigma": "σpx", "log_P0_scale": "P0×", "log_tau_a": "τa", "log_tau_g": "τg"}  # fmt: skip
    try:
        mask = trainable_mask(fixed=tuple(f.strip() for f in args.fixed.split(",") if f.strip()))
        tc = TuneConfig(loss=args.loss, steps=args.steps, learning_rate=args.lr, seed=args.seed, trainable=mask,
                        batch_size=args.batch_size)  # fmt: skip
    except ValueError as e:
        raise SystemExit(
            f"jaxnav: {e} (losses: {', '.join(LOSSES)}; names: {', '.join(PHYSICAL_KEYS.values())})"
        ) from None
    fixed = tuple(k for k, on in tc.trainable._asdict().items() if not on)
    out = Path(args.out) if args.out else Path("runs") / f"tune-{cfg.name}-{datetime.now():%Y%m%d-%H%M%S}"
    prepare_out(out, args.force)

    t0 = time.perf_counter()
    train = list(range(args.seed, args.seed + args.runs))
    held = list(range(args.seed + 10_000, args.seed + 10_000 + args.holdout))
    print(
        f"[jaxnav] tune: preset '{cfg.name}', {cfg.duration:g} s, {len(train)} training and {len(held)} held-out "
        f"runs, loss {tc.loss}, {tc.steps} Adam steps, every sigma x{args.init_scale:g} to start",
        flush=True,
    )
    build_world(cfg)  # clear message for a bad preset/duration before anything compiles
    _, inputs, truth = simulated_batch(cfg, train)
    fcfg = filter_config(args.method, "sequential")
    true = NoiseParams.from_noise(filter_noise(cfg))
    start = true.scaled(args.init_scale)
    t1 = time.perf_counter()

    def progress(i: int, loss: float, p: NoiseParams) -> None:
        phys = p.physical()
        show = "  ".join(f"{SHORT[k]} {phys[v]:.3g}" for k, v in PHYSICAL_KEYS.items() if k not in fixed)
        note = " (includes compiling)" if i == 0 else ""
        print(f"[jaxnav] step {i + 1}/{tc.steps}  loss {loss:.6g}  {time.perf_counter() - t1:.1f} s{note}  {show}",
              flush=True)  # fmt: skip

    res = tune(start, inputs, fcfg, tc, truth=truth, progress=progress)
    if res.skipped:
        print(f"[jaxnav] warning: {len(res.skipped)} step(s) had a non-finite loss or gradient and were skipped: "
              f"{res.skipped[:10]}", file=sys.stderr)  # fmt: skip

    def held_out(p: NoiseParams) -> dict:
        st = run_filter_seeds(cfg, held, (args.method,), ("sequential",), independent_noise=True,
                              noise=p.to_noise())  # fmt: skip
        return st[("sequential", args.method)].summary()

    print("[jaxnav] held-out runs with the initial, tuned and true noise ...", flush=True)
    metrics = {"initial": held_out(start), "tuned": held_out(res.final), "true": held_out(true)}
    hist = {PHYSICAL_KEYS[k]: np.exp(np.asarray(v)) for k, v in res.params._asdict().items() if v is not None}
    with open(out / "loss.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "loss", "grad_norm", "finite", *hist])
        for i in range(len(res.loss)):
            w.writerow([i, f"{res.loss[i]:.10g}", f"{res.grad_norm[i]:.6g}", int(res.finite[i]),
                        *(f"{v[i]:.8g}" for v in hist.values())])  # fmt: skip
    free_hist = {k: v for k, v in hist.items() if by_physical[k] not in fixed}
    plots.plot_tuning(out / "loss.png", res.loss, free_hist, true.physical(),
                      title=f"{cfg.name}: {tc.loss} tuning, {len(train)} runs of {cfg.duration:g} s")  # fmt: skip
    report = {
        "preset": cfg.name,
        "duration_s": cfg.duration,
        "loss": tc.loss,
        "method": args.method,
        "steps": len(res.loss),
        "training_seeds": train,
        "held_out_seeds": held,
        "init_scale": args.init_scale,
        "fixed": [PHYSICAL_KEYS[k] for k in fixed],
        "initial_noise": start.physical(),
        "tuned_noise": res.final.physical(),
        "true_noise": true.physical(),
        "tuned_over_true": {k: res.final.physical()[k] / v for k, v in true.physical().items() if math.isfinite(v)},
        "loss_initial": float(res.loss[0]),
        "loss_final": float(res.loss[-1]),
        "skipped_steps": res.skipped,
        "held_out": metrics,
        "tune_config": {
            **dataclasses.asdict(tc),
            "trainable": {PHYSICAL_KEYS[k]: on for k, on in tc.trainable._asdict().items()},
        },
        "compile_cache_dir": cache,
        "files": ["report.json", "loss.csv", "loss.png"],
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=json_default) + "\n")
    rows: list[tuple[str, ...]] = [("parameter", "initial", "tuned", "true", "tuned/true")]
    for k in PHYSICAL_KEYS.values():
        ratio = report["tuned_over_true"].get(k)  # none for a random walk's tau = inf
        rows.append((k, f"{report['initial_noise'][k]:.4g}", f"{report['tuned_noise'][k]:.4g}",
                     f"{report['true_noise'][k]:.4g}", "-" if ratio is None else f"{ratio:.3f}"))  # fmt: skip
    print()
    print_table(rows)
    rows = [("held-out noise", "final pos err [m]", "pos RMSE [m]", "NEES (15)", "NIS/dof")]
    for name, r in metrics.items():
        nis = r["nis_per_dof_mean"]
        rows.append((name, f"{r['final_position_error_m']:.3f}", f"{r['position_rmse_m']:.3f}",
                     f"{r['nees_mean']:.1f}", "-" if nis is None else f"{nis:.2f}"))  # fmt: skip
    print()
    print_table(rows)
    print(f"\n[jaxnav] wrote {out}/report.json, loss.csv, loss.png ({time.perf_counter() - t0:.1f} s)")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``tune`` to the ``jaxnav`` sub-commands."""
    t = subparsers.add_parser("tune", help="tune the noise model by gradient descent through the whole filter")
    t.add_argument("target", help=f"a simulation preset: {preset_names()}")
    t.add_argument(
        "--loss", default="nll", help="nll (default: innovation likelihood, no truth needed), position or nees"
    )
    t.add_argument("--steps", type=int, default=60, help="Adam steps (default 60)")
    t.add_argument("--lr", type=float, default=0.15, help="peak learning rate in log-sigma (default 0.15)")
    t.add_argument("--init-scale", type=float, default=5.0, help="start from every true sigma times this (default 5)")
    t.add_argument("--runs", type=int, default=4, help="training runs (default 4)")
    t.add_argument("--holdout", type=int, default=4, help="held-out runs for the before/after metrics (default 4)")
    t.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    t.add_argument("--method", default="trifocal", choices=("epipolar", "threeview", "trifocal"), help="constraint")
    # jaxnav.tune.DEFAULT_FIXED by its physical names (not imported: --help starts no JAX)
    t.add_argument("--fixed", default="initial_sigma_scale,accel_bias_correlation_time_s,gyro_bias_correlation_time_s",
                   help="comma list of parameters held fixed (default: %(default)s)")  # fmt: skip
    t.add_argument("--batch-size", type=int, default=None, help="runs per step (default: all)")
    t.add_argument("--seed", type=int, default=0, help="first training seed (held-out seeds start at seed+10000)")
    t.add_argument("--out", default=None, help="output folder (default runs/tune-<preset>-<time>)")
    t.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    add_cache_argument(t)
    t.set_defaults(func=cmd_tune)
    return t
