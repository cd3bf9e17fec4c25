"""``jaxnav simulate``: Monte Carlo runs of a simulated preset with every method asked for
(INS only included), one report schema (``modes.<mode>.<method>``), trajectory CSVs and figures."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from jaxnav.cli.common import (
    add_cache_argument,
    build_world,
    configure_jax,
    prepare_out,
    preset,
    preset_names,
    print_table,
    say,
    smooth_passes_arg,
    timed_say,
)
from jaxnav.reports import write_report


def _out_folder(args: argparse.Namespace, name: str) -> Path:
    """``--out`` or ``runs/simulate-<preset>-<time>``, checked by :func:`prepare_out`."""
    out = Path(args.out) if args.out else Path("runs") / f"simulate-{name}-{datetime.now():%Y%m%d-%H%M%S}"
    prepare_out(out, args.force)
    return out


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
    """Simulate a preset and filter it with each method (INS only included), write report,
    CSV and figures: one report schema, ``modes.<mode>.<method>``, whatever the methods."""
    cache = configure_jax(args)
    from jaxnav.choices import METHODS
    from jaxnav.evaluate import IDEAL, check_methods

    cfg = preset(args.preset, args.duration)
    if args.runs < 1:
        raise SystemExit("jaxnav: --runs must be at least 1")
    methods = METHODS if args.method == "all" else tuple(m.strip() for m in args.method.split(","))
    for m in methods:
        try:
            check_methods((m,))
        except ValueError:
            raise SystemExit(
                f"jaxnav: --method {m!r}: choose 'all' or a comma list of {', '.join(METHODS)} "
                f"(a constraint with the suffix {IDEAL!r} is its truth-Jacobian reference)"
            ) from None
    if args.reference:
        methods = methods + tuple(m + IDEAL for m in methods if m != "ins" and not m.endswith(IDEAL))
    modes = ("sequential", "loop") if args.mode == "both" else (args.mode,)
    if args.workers < 1:
        raise SystemExit("jaxnav: --workers must be at least 1")
    return _simulate_filter(args, cfg, methods, modes, cache)


def _simulate_filter(  # noqa: ANN001
    args: argparse.Namespace, cfg, methods: tuple[str, ...], modes: tuple[str, ...], cache: str | None
) -> int:
    """The Monte Carlo of ``jaxnav simulate``: report, CSV and figures."""
    from jaxnav import plots
    from jaxnav.monte_carlo import monte_carlo_filter

    noise, noise_report = None, {"source": "the simulation's own (the true noise of the preset)"}
    if getattr(args, "noise", None):
        from jaxnav.noise_file import NoiseFileError, read_noise_file

        try:
            model = read_noise_file(args.noise)
            model.check_rate(cfg.imu_rate_hz, f"preset {cfg.name!r}")
            noise = model.filter_noise("synthetic")
        except NoiseFileError as e:
            raise SystemExit(f"jaxnav: --noise: {e}") from None
        noise_report = model.report()
    out = _out_folder(args, cfg.name)
    t0 = time.perf_counter()
    from jaxnav.batch import WorkerPool

    # the workers start (spawn, imports, JAX) while this process builds the world
    pool = WorkerPool(args.workers) if args.workers > 1 else None
    world = build_world(cfg)
    sch = world.schedule
    say(f"world '{cfg.name}': {cfg.duration:g} s, {len(sch.kf_t)} keyframes, "
        f"{int(sch.seq_valid.sum())} sequential and {int(sch.loop_valid.sum())} loop triplets; "
        f"{args.runs} runs of {', '.join(methods)} in {'/'.join(modes)} mode on {args.workers} worker(s) "
        "(the workers share compiled programs through the cache)")
    t1 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        say(f"runs {done}/{total}  ({time.perf_counter() - t1:.1f} s)")

    seeds = np.arange(args.seed, args.seed + args.runs)
    smooth = bool(getattr(args, "smooth", False))
    try:
        stats = monte_carlo_filter(cfg, seeds, methods, modes, workers=args.workers, progress=progress,
                                   batched=getattr(args, "batched", False), smooth=smooth, noise=noise,
                                   smooth_passes=getattr(args, "smooth_passes", None),
                                   pool=pool)  # fmt: skip
    finally:
        if pool is not None:
            pool.close()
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
            sm = st.smoothed
            if sm is not None and sm.err_sq is not None and sm.var is not None:
                curves[f"{meth} smoothed"] = (sm.err_sq / sm.runs, sm.var / sm.runs)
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
    first = {f"{m} (run 0)": fr["est_p"] for m in methods if (fr := stats[(modes[0], m)].first) is not None}
    plots.plot_top_view(out / "top_view.png", np.asarray(world.p), first, world.landmarks,
                        title=f"{cfg.name}: top view, {modes[0]} updates")  # fmt: skip
    files.append("top_view.png")
    report = {
        "preset": cfg.name,
        "runs": args.runs,
        "seed": args.seed,
        "duration_s": cfg.duration,
        "imu_rate_hz": cfg.imu_rate_hz,
        "camera_rate_hz": cfg.camera_rate_hz,
        "landmarks": int(len(world.landmarks)),
        "keyframes": int(len(sch.kf_t)),
        "sequential_triplets": int(sch.seq_valid.sum()),
        "loop_triplets": int(sch.loop_valid.sum()),
        "nees_dof": 15,
        "noise": noise_report,
        "modes": results,
        "config": dataclasses.asdict(cfg),
        "compile_cache_dir": cache,
        "files": files,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    write_report(out / "report.json", report)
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
            if "smoothed" in r:
                q = r["smoothed"]
                rows.append((mode, f"{meth} smoothed", str(q["runs"]), f"{q['final_position_error_m']:.3f}",
                             f"{q['position_rmse_m']:.3f}", f"{q['nees_mean']:.1f}", f"{q['nees_yaw_mean']:.2f}",
                             f"{q['attitude_error_final_deg']:.2f}", "-"))  # fmt: skip
    print()
    print_table(rows)
    print()
    timed_say(t0)(f"wrote {out}/report.json and {len(files) - 1} more files")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``simulate`` to the ``jaxnav`` sub-commands."""
    s = subparsers.add_parser("simulate", help="simulate a preset scenario and navigate it")
    s.add_argument("--preset", default="paper-loop", help=f"one of {preset_names()} (default paper-loop)")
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
    s.add_argument("--noise", default=None, metavar="NOISE.JSON",
                   help="the filter's noise from a noise file (jaxnav.noise_file; pixel sigma 'synthetic') instead "
                   "of the simulation's true noise")  # fmt: skip
    s.add_argument("--smooth", action="store_true",
                   help="also smooth every run (the iterated smoother: RTS over the cloned state, then passes "
                   "relinearized at the smoothed poses, MATH.md §16; loop mode on exact anchors, about 5 s per pass "
                   "of 215 s): modes.<mode>.<m>.smoothed in report.json, '<m> smoothed' curves in the figures")
    s.add_argument(
        "--smooth-passes",
        type=smooth_passes_arg,
        default=None,
        metavar="N",
        help="the smoother's passes (default 3; 1: one RTS pass at the filter's linearization points)",
    )
    s.add_argument("--batched", action="store_true",
                   help="filter each worker's chunk of runs as one batch (jaxnav.batch.run_many: all of a "
                        "process's devices, e.g. a GPU) instead of one run at a time")  # fmt: skip
    s.add_argument(
        "--reference",
        action="store_true",
        help="also run each constraint's truth-Jacobian reference ('<method>-ideal': H and D at the true states)",
    )
    s.add_argument("--out", default=None, help="output folder (default runs/simulate-<preset>-<time>)")
    s.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    add_cache_argument(s)
    s.set_defaults(func=cmd_simulate)
    return s
