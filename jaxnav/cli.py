"""Command-line interface: ``jaxnav simulate`` (INS-only and filter Monte Carlo studies),
``jaxnav tune`` (gradient-based noise tuning through the whole filter), ``jaxnav run`` (real
data, :mod:`jaxnav.pipeline`) and ``jaxnav batch`` (many sequences, :mod:`jaxnav.batch`).

The CLI turns on float64 (the library itself never does).
"""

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

from jaxnav._cli_util import add_cache_argument as _add_cache_argument
from jaxnav._cli_util import configure_jax as _configure_jax
from jaxnav._cli_util import json_default as _json_default
from jaxnav._cli_util import prepare_out as _prepare_out
from jaxnav._cli_util import print_table as _print_table


def _out_folder(args: argparse.Namespace, name: str) -> Path:
    """``--out`` or ``runs/simulate-<preset>-<time>``, checked by :func:`_prepare_out`."""
    out = Path(args.out) if args.out else Path("runs") / f"simulate-{name}-{datetime.now():%Y%m%d-%H%M%S}"
    _prepare_out(out, args.force)
    return out


def _preset(name: str, duration: float | None):  # noqa: ANN202
    """The preset called ``name`` with ``--duration`` applied; a clear exit on bad values."""
    from jaxnav.sim import get_preset

    try:
        cfg = get_preset(name)
    except ValueError as e:
        raise SystemExit(f"jaxnav: {e}") from None
    if duration is not None:
        if duration <= 0:
            raise SystemExit("jaxnav: --duration must be positive")
        cfg = cfg.replace(duration=duration)
    return cfg


def _build_world(cfg):  # noqa: ANN001, ANN202
    from jaxnav.sim import cached_world

    try:
        return cached_world(cfg)[0]
    except ValueError as e:
        raise SystemExit(f"jaxnav: {e}") from None


def _write_trajectory_csv(
    path: Path, t: np.ndarray, true_p: np.ndarray, est_p: np.ndarray, sigma_p: np.ndarray
) -> None:
    """One row per time: ``t_s``, true and estimated position (n, m) and the filter's σ (m)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "true_x_m", "true_y_m", "true_z_m", "est_x_m", "est_y_m", "est_z_m",
                    "sigma_x_m", "sigma_y_m", "sigma_z_m"])  # fmt: skip
        for j in range(len(t)):
            w.writerow([f"{t[j]:.4f}", *(f"{x:.6f}" for x in true_p[j]), *(f"{x:.6f}" for x in est_p[j]),
                        *(f"{x:.6f}" for x in sigma_p[j])])  # fmt: skip


def cmd_simulate(args: argparse.Namespace) -> int:
    """Simulate a preset and navigate it (INS only), write report, CSV and figures."""
    cache = _configure_jax(args)
    from jaxnav import plots
    from jaxnav.experiments import FILTER_METHODS, IDEAL, check_methods, monte_carlo_ins
    from jaxnav.sim import world_arrays

    cfg = _preset(args.preset, args.duration)
    if args.runs < 1:
        raise SystemExit("jaxnav: --runs must be at least 1")
    methods = FILTER_METHODS if args.method == "all" else tuple(m.strip() for m in args.method.split(","))
    for m in methods:
        try:
            check_methods((m,))
        except ValueError:
            raise SystemExit(
                f"jaxnav: --method {m!r}: choose 'all' or a comma list of {', '.join(FILTER_METHODS)} "
                f"(a constraint with the suffix {IDEAL!r} is its truth-Jacobian reference)"
            ) from None
    if args.reference:
        methods = methods + tuple(m + IDEAL for m in methods if m != "ins" and not m.endswith(IDEAL))
    modes = ("sequential", "loop") if args.mode == "both" else (args.mode,)
    if args.workers < 1:
        raise SystemExit("jaxnav: --workers must be at least 1")
    if methods != ("ins",):
        return _simulate_filter(args, cfg, methods, modes, cache)
    out = _out_folder(args, cfg.name)

    t0 = time.perf_counter()
    print(f"[jaxnav] building world '{cfg.name}' ({cfg.duration:g} s, IMU {cfg.imu_rate_hz:g} Hz, "
          f"camera {cfg.camera_rate_hz:g} Hz) ...", flush=True)  # fmt: skip
    world = _build_world(cfg)
    arrays = world_arrays(world)
    sch = world.schedule
    print(f"[jaxnav] {len(world.landmarks)} landmarks, {len(world.frame_imu)} frames, "
          f"{len(sch.kf_t)} keyframes, {int(sch.seq_valid.sum())} sequential and "
          f"{int(sch.loop_valid.sum())} loop triplets ({time.perf_counter() - t0:.1f} s)", flush=True)  # fmt: skip

    t1 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"[jaxnav] runs {done}/{total}  ({time.perf_counter() - t1:.1f} s)", flush=True)

    seeds = np.arange(args.seed, args.seed + args.runs)
    mc = monte_carlo_ins(world, arrays, seeds, batch_size=args.batch_size, progress=progress)
    summary = mc.summary()
    if not mc.all_finite:
        print("[jaxnav] warning: a run produced non-finite values", file=sys.stderr)

    report = {
        "preset": cfg.name,
        "runs": mc.runs,
        "seed": args.seed,
        "duration_s": cfg.duration,
        "imu_rate_hz": cfg.imu_rate_hz,
        "camera_rate_hz": cfg.camera_rate_hz,
        "keyframes": int(len(sch.kf_t)),
        "sequential_triplets": int(sch.seq_valid.sum()),
        "loop_triplets": int(sch.loop_valid.sum()),
        "landmarks": int(len(world.landmarks)),
        "methods": {"ins": {**summary, "all_finite": mc.all_finite}},
        "config": dataclasses.asdict(cfg),
        "compile_cache_dir": cache,
        "files": [
            "report.json",
            "trajectory_ins.csv",
            "top_view.png",
            "position_error_ins.png",
            "rms_vs_sigma_ins.png",
        ],  # fmt: skip
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")

    nav = mc.first.nav
    sig = np.sqrt(np.maximum(np.asarray(mc.first.P), 0.0))
    step = max(1, int(round(cfg.imu_rate_hz / cfg.camera_rate_hz)))
    sl = slice(0, world.num_steps, step)
    _write_trajectory_csv(out / "trajectory_ins.csv", world.t[sl], world.p[sl], np.asarray(nav.p)[sl], sig[sl, 0:3])
    plots.plot_top_view(out / "top_view.png", world.p, {"INS only (run 0)": np.asarray(nav.p)},
                        world.landmarks, title=f"{cfg.name}: top view")  # fmt: skip
    plots.plot_position_error(out / "position_error_ins.png", world.t, mc.first_err[:, 0:3],
                              sig[:, 0:3], title=f"{cfg.name}: INS-only position error (run 0)")  # fmt: skip
    plots.plot_rms_vs_sigma(out / "rms_vs_sigma_ins.png", world.t,
                            np.sqrt(mc.err_sq_mean[:, 0:3].sum(1)),
                            np.sqrt((mc.sigma_mean[:, 0:3] ** 2).sum(1)),
                            title=f"{cfg.name}: INS only, {mc.runs} runs")  # fmt: skip

    print()
    _print_table([
        ("method", "runs", "final pos err [m]", "pos RMSE [m]"),
        ("ins", str(mc.runs), f"{summary['final_position_error_m']:.3f}", f"{summary['position_rmse_m']:.3f}"),
    ])  # fmt: skip
    print(f"\n[jaxnav] wrote {out}/report.json, trajectory_ins.csv and 3 figures "
          f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    return 0


def _simulate_filter(  # noqa: ANN001
    args: argparse.Namespace, cfg, methods: tuple[str, ...], modes: tuple[str, ...], cache: str | None
) -> int:
    """The filter Monte Carlo of ``jaxnav simulate`` (issue 4): report, CSV and figures."""
    from jaxnav import plots
    from jaxnav.experiments import monte_carlo_filter

    out = _out_folder(args, cfg.name)
    t0 = time.perf_counter()
    world = _build_world(cfg)
    sch = world.schedule
    print(f"[jaxnav] world '{cfg.name}': {cfg.duration:g} s, {len(sch.kf_t)} keyframes, "
          f"{int(sch.seq_valid.sum())} sequential and {int(sch.loop_valid.sum())} loop triplets; "
          f"{args.runs} runs of {', '.join(methods)} in {'/'.join(modes)} mode on {args.workers} worker(s) "
          "(each worker compiles every configuration once first)", flush=True)  # fmt: skip
    t1 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"[jaxnav] runs {done}/{total}  ({time.perf_counter() - t1:.1f} s)", flush=True)

    seeds = np.arange(args.seed, args.seed + args.runs)
    stats = monte_carlo_filter(cfg, seeds, methods, modes, workers=args.workers, progress=progress)
    files = ["report.json"]
    results: dict[str, dict[str, dict]] = {}
    t_kf = np.asarray(sch.kf_t)
    for mode in modes:
        results[mode] = {}
        curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for meth in methods:
            st = stats[(mode, meth)]
            results[mode][meth] = st.summary()
            if st.err_sq is not None and st.var is not None:
                curves[meth] = (st.err_sq / st.runs, st.var / st.runs)
            if st.first is not None:
                name = f"trajectory_{mode}_{meth}.csv"
                f = st.first
                _write_trajectory_csv(out / name, f["t"], f["true_p"], f["est_p"], f["sigma_p"])
                files.append(name)
        fig = f"monte_carlo_{mode}.png"
        title = f"{cfg.name}, {mode} updates, {args.runs} runs: RMS (solid), σ (dashed, 95 % band of the RMS)"
        plots.plot_monte_carlo(out / fig, t_kf, curves, title=title, runs=args.runs)
        files.append(fig)
        fig = f"nees_{mode}.png"
        nees = {m: stats[(mode, m)].nees_blocks for m in methods if stats[(mode, m)].nees_blocks}
        plots.plot_nees(out / fig, t_kf, nees, args.runs, title=f"{cfg.name}, {mode} updates: run-averaged NEES")
        files.append(fig)
    report = {
        "preset": cfg.name,
        "runs": args.runs,
        "seed": args.seed,
        "duration_s": cfg.duration,
        "keyframes": int(len(sch.kf_t)),
        "sequential_triplets": int(sch.seq_valid.sum()),
        "loop_triplets": int(sch.loop_valid.sum()),
        "nees_dof": 15,
        "modes": results,
        "config": dataclasses.asdict(cfg),
        "compile_cache_dir": cache,
        "files": files,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    rows: list[tuple[str, ...]] = [
        ("mode", "method", "runs", "final pos err [m]", "pos RMSE [m]", "NEES (15)", "yaw NEES (1)",
         "att. err [deg]", "NIS/dof")
    ]  # fmt: skip
    for mode in modes:
        for meth in methods:
            r = results[mode][meth]
            nis = r["nis_per_dof_mean"]
            rows.append((mode, meth, str(r["runs"]), f"{r['final_position_error_m']:.3f}",
                         f"{r['position_rmse_m']:.3f}", f"{r['nees_mean']:.1f}", f"{r['nees_yaw_mean']:.2f}",
                         f"{r['attitude_error_final_deg']:.2f}", "-" if nis is None else f"{nis:.2f}"))  # fmt: skip
    print()
    _print_table(rows)
    print(f"\n[jaxnav] wrote {out}/report.json and {len(files) - 1} more files ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    """Tune the noise parameters on simulated runs of a preset; report before/after on held-out runs."""
    cache = _configure_jax(args)
    from jaxnav import plots
    from jaxnav.experiments import filter_config, filter_noise, run_filter_seeds, simulated_batch
    from jaxnav.tune import LOSSES, PHYSICAL_KEYS, NoiseParams, TuneConfig, trainable_mask, tune

    cfg = _preset(args.target, args.duration)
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
    _prepare_out(out, args.force)

    t0 = time.perf_counter()
    train = list(range(args.seed, args.seed + args.runs))
    held = list(range(args.seed + 10_000, args.seed + 10_000 + args.holdout))
    print(
        f"[jaxnav] tune: preset '{cfg.name}', {cfg.duration:g} s, {len(train)} training and {len(held)} held-out "
        f"runs, loss {tc.loss}, {tc.steps} Adam steps, every sigma x{args.init_scale:g} to start",
        flush=True,
    )
    _build_world(cfg)  # clear message for a bad preset/duration before anything compiles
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
        "tune_config": dataclasses.asdict(tc),
        "compile_cache_dir": cache,
        "files": ["report.json", "loss.csv", "loss.png"],
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    rows: list[tuple[str, ...]] = [("parameter", "initial", "tuned", "true", "tuned/true")]
    for k in PHYSICAL_KEYS.values():
        rows.append((k, f"{report['initial_noise'][k]:.4g}", f"{report['tuned_noise'][k]:.4g}",
                     f"{report['true_noise'][k]:.4g}", f"{report['tuned_over_true'][k]:.3f}"))  # fmt: skip
    print()
    _print_table(rows)
    rows = [("held-out noise", "final pos err [m]", "pos RMSE [m]", "NEES (15)", "NIS/dof")]
    for name, r in metrics.items():
        nis = r["nis_per_dof_mean"]
        rows.append((name, f"{r['final_position_error_m']:.3f}", f"{r['position_rmse_m']:.3f}",
                     f"{r['nees_mean']:.1f}", "-" if nis is None else f"{nis:.2f}"))  # fmt: skip
    print()
    _print_table(rows)
    print(f"\n[jaxnav] wrote {out}/report.json, loss.csv, loss.png ({time.perf_counter() - t0:.1f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxnav", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate a preset scenario and navigate it")
    from jaxnav.sim.presets import PRESETS

    s.add_argument("--preset", default="paper-loop", help=f"one of {', '.join(PRESETS)} (default paper-loop)")
    s.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    s.add_argument("--runs", type=int, default=8, help="Monte Carlo runs (default 8)")
    s.add_argument("--duration", type=float, default=None, help="override the preset's duration, s")
    s.add_argument(
        "--method",
        default="all",
        help="all (default) or a comma list of ins, epipolar, threeview, trifocal (a '-ideal' suffix: the "
        "truth-Jacobian reference)",
    )
    s.add_argument(
        "--mode",
        default="both",
        choices=("sequential", "loop", "both"),
        help="update mode: sequential triplets, loop triplets (sequential in the first pass), or both",
    )
    s.add_argument("--workers", type=int, default=2, help="worker processes for the filter runs (default 2)")
    s.add_argument(
        "--reference",
        action="store_true",
        help="also run each constraint's truth-Jacobian reference ('<method>-ideal': H and D at the true states)",
    )
    s.add_argument("--batch-size", type=int, default=8, help="runs per compiled batch (default 8)")
    s.add_argument("--out", default=None, help="output folder (default runs/simulate-<preset>-<time>)")
    s.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    _add_cache_argument(s)
    s.set_defaults(func=cmd_simulate)

    t = sub.add_parser("tune", help="tune the noise model by gradient descent through the whole filter")
    t.add_argument("target", help="a simulation preset (mems-loop, paper-loop, indelman)")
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
    _add_cache_argument(t)
    t.set_defaults(func=cmd_tune)

    from jaxnav.batch_manifest import add_batch_parser
    from jaxnav.run_cli import add_run_parser

    add_run_parser(sub)
    add_batch_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
