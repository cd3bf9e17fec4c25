"""``jaxnav tune``: gradient-based tuning of the noise model through the whole filter
(:mod:`jaxnav.tune`) on simulated runs of a preset or on real flights
(:mod:`jaxnav.tune_real`), with held-out metrics before and after; it writes the tuned model as
a noise file (``noise.json``, :mod:`jaxnav.noise_file`) that every command reads."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from jaxnav.choices import DATASETS, FEATURES, FRONTENDS
from jaxnav.cli.common import (
    add_cache_argument,
    build_world,
    configure_jax,
    prepare_out,
    preset,
    preset_names,
    print_table,
    say,
    timed_say,
)
from jaxnav.reports import write_report

#: short names of the parameters in the progress lines
SHORT = {"log_accel_noise": "σa", "log_gyro_noise": "σg", "log_accel_bias_rw": "σba", "log_gyro_bias_rw": "σbg",
         "log_pixel_sigma": "σpx", "log_P0_scale": "P0×", "log_tau_a": "τa", "log_tau_g": "τg"}  # fmt: skip
#: jaxnav.tune.DEFAULT_FIXED by its physical names (not imported: --help starts no JAX)
DEFAULT_FIXED_NAMES = "initial_sigma_scale,accel_bias_correlation_time_s,gyro_bias_correlation_time_s"


def _tune_config(args: argparse.Namespace, default_free: tuple[str, ...] | None = None):  # noqa: ANN202
    """The :class:`~jaxnav.tune.TuneConfig` of the command line: ``--train`` (the parameters
    that move) or ``--fixed`` (those that do not), else ``default_free`` / the default mask."""
    from jaxnav.choices import LOSSES
    from jaxnav.tune import PHYSICAL_KEYS, NoiseParams, TuneConfig, trainable_mask

    names = lambda text: tuple(f.strip() for f in text.split(",") if f.strip())  # noqa: E731
    try:
        if args.train and args.fixed:
            raise ValueError("give --train or --fixed, not both")
        if args.train or default_free is not None:
            by_physical = {v: k for k, v in PHYSICAL_KEYS.items()}
            free = {by_physical.get(n, n) for n in (names(args.train) if args.train else default_free or ())}
            unknown = sorted(free - set(NoiseParams._fields))
            if unknown:
                raise ValueError(f"train: unknown parameter {unknown[0]!r}")
            mask = trainable_mask(fixed=tuple(k for k in NoiseParams._fields if k not in free))
        else:
            mask = trainable_mask(fixed=names(args.fixed or DEFAULT_FIXED_NAMES))
        return TuneConfig(loss=args.loss, steps=args.steps, learning_rate=args.lr, seed=args.seed, trainable=mask,
                          batch_size=args.batch_size)  # fmt: skip
    except ValueError as e:
        raise SystemExit(
            f"jaxnav: {e} (losses: {', '.join(LOSSES)}; names: {', '.join(PHYSICAL_KEYS.values())})"
        ) from None


def _progress(tc, fixed: tuple[str, ...], t1: float):  # noqa: ANN001, ANN202
    """The per-step progress line: step, loss, time, the free parameters in physical units."""
    from jaxnav.tune import PHYSICAL_KEYS, NoiseParams

    def progress(i: int, loss: float, p: NoiseParams) -> None:
        phys = p.physical()
        show = "  ".join(f"{SHORT[k]} {phys[v]:.3g}" for k, v in PHYSICAL_KEYS.items() if k not in fixed)
        note = " (includes compiling)" if i == 0 else ""
        say(f"step {i + 1}/{tc.steps}  loss {loss:.6g}  {time.perf_counter() - t1:.1f} s{note}  {show}")

    return progress


def _write_history(out: Path, res, fixed: tuple[str, ...], reference: dict | None, title: str) -> None:  # noqa: ANN001
    """``loss.csv`` (loss, gradient norm and every parameter per step) and ``loss.png``."""
    from jaxnav import plots
    from jaxnav.tune import PHYSICAL_KEYS

    by_physical = {v: k for k, v in PHYSICAL_KEYS.items()}
    hist = {PHYSICAL_KEYS[k]: np.exp(np.asarray(v)) for k, v in res.params._asdict().items() if v is not None}
    with open(out / "loss.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "loss", "grad_norm", "finite", *hist])
        for i in range(len(res.loss)):
            w.writerow([i, f"{res.loss[i]:.10g}", f"{res.grad_norm[i]:.6g}", int(res.finite[i]),
                        *(f"{v[i]:.8g}" for v in hist.values())])  # fmt: skip
    free_hist = {k: v for k, v in hist.items() if by_physical[k] not in fixed}
    plots.plot_tuning(out / "loss.png", res.loss, free_hist, reference, title=title)


def _read_init(path: str | None):  # noqa: ANN202
    """``--init``: the noise file to start from (``None``: none given)."""
    if path is None:
        return None
    from jaxnav.noise_file import NoiseFileError, read_noise_file

    try:
        return read_noise_file(path)
    except NoiseFileError as e:
        raise SystemExit(f"jaxnav: --init: {e}") from None


def cmd_tune(args: argparse.Namespace) -> int:
    """Tune the noise parameters on simulated runs of a preset (or on real flights: a dataset
    name and paths, :func:`cmd_tune_real`); report before/after on held-out runs."""
    if args.target in DATASETS:
        return cmd_tune_real(args)
    if args.paths:
        raise SystemExit(f"jaxnav: tune {args.target}: a preset takes no paths (datasets: {', '.join(DATASETS)})")
    cache = configure_jax(args)
    from jaxnav.episodes.simulated import filter_noise, simulated_batch
    from jaxnav.evaluate import filter_config
    from jaxnav.monte_carlo import run_filter_seeds
    from jaxnav.tune import PHYSICAL_KEYS, NoiseParams, tune

    cfg = preset(args.target, args.duration if args.duration is not None else 20.0)
    try:
        holdout = int(args.holdout[0]) if args.holdout else 4
    except ValueError:
        raise SystemExit(f"jaxnav: --holdout {args.holdout[0]!r}: for a preset, the number of held-out runs") from None
    if len(args.holdout or []) > 1:
        raise SystemExit("jaxnav: --holdout: for a preset, one number (held-out runs); paths are for datasets")
    for name, v in (("--steps", args.steps), ("--runs", args.runs), ("--holdout", holdout)):
        if v < 1:
            raise SystemExit(f"jaxnav: {name} must be at least 1")
    if args.init_scale <= 0:
        raise SystemExit("jaxnav: --init-scale must be positive")
    init = _read_init(args.init)
    tc = _tune_config(args)
    fixed = tuple(k for k, on in tc.trainable._asdict().items() if not on)
    out = Path(args.out) if args.out else Path("runs") / f"tune-{cfg.name}-{datetime.now():%Y%m%d-%H%M%S}"
    prepare_out(out, args.force)

    t0 = time.perf_counter()
    train = list(range(args.seed, args.seed + args.runs))
    held = list(range(args.seed + 10_000, args.seed + 10_000 + holdout))
    start_text = f"from {init.source}" if init is not None else f"every sigma x{args.init_scale:g}"
    say(
        f"tune: preset '{cfg.name}', {cfg.duration:g} s, {len(train)} training and {len(held)} held-out "
        f"runs, loss {tc.loss}, {tc.steps} Adam steps, {start_text} to start"
    )
    build_world(cfg)  # clear message for a bad preset/duration before anything compiles
    _, inputs, truth = simulated_batch(cfg, train)
    fcfg = filter_config(args.method, "sequential")
    true = NoiseParams.from_noise(filter_noise(cfg))
    if init is not None:
        from jaxnav.noise_file import NoiseFileError

        try:
            init.check_rate(cfg.imu_rate_hz, f"preset {cfg.name!r}")
            start = NoiseParams.from_noise(init.filter_noise("synthetic"))
        except NoiseFileError as e:
            raise SystemExit(f"jaxnav: --init: {e}") from None
    else:
        start = true.scaled(args.init_scale)
    t1 = time.perf_counter()
    res = tune(start, inputs, fcfg, tc, truth=truth, progress=_progress(tc, fixed, t1))
    if res.skipped:
        say(f"{len(res.skipped)} step(s) had a non-finite loss or gradient and were skipped: {res.skipped[:10]}",
            warning=True)

    def held_out(p: NoiseParams) -> dict:
        st = run_filter_seeds(cfg, held, (args.method,), ("sequential",), independent_noise=True,
                              noise=p.to_noise())  # fmt: skip
        return st[("sequential", args.method)].summary()

    say("held-out runs with the initial, tuned and true noise ...")
    metrics = {"initial": held_out(start), "tuned": held_out(res.final), "true": held_out(true)}
    _write_history(out, res, fixed, true.physical(),
                   f"{cfg.name}: {tc.loss} tuning, {len(train)} runs of {cfg.duration:g} s")  # fmt: skip
    from jaxnav.noise_file import from_physical, git_revision, write_noise_file

    prov = {"data": f"preset {cfg.name}, {len(train)} runs of {cfg.duration:g} s (seeds {train[0]}-{train[-1]})",
            "loss": tc.loss, "steps": len(res.loss), "method": args.method, "git_revision": git_revision(),
            "created": datetime.now().isoformat(timespec="seconds")}  # fmt: skip
    phys = res.final.physical()
    model = from_physical(phys, {"synthetic": phys["pixel_sigma_px"]}, rate_hz=cfg.imu_rate_hz, provenance=prov)
    write_noise_file(out / "noise.json", model, overwrite=True)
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
        "initial_noise_source": init.source if init is not None else f"true noise x{args.init_scale:g}",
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
        "files": ["report.json", "noise.json", "loss.csv", "loss.png"],
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    write_report(out / "report.json", report)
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
    print()
    timed_say(t0)(f"wrote {out}/noise.json, report.json, loss.csv, loss.png")
    return 0


def cmd_tune_real(args: argparse.Namespace) -> int:
    """``jaxnav tune <dataset> PATH ...``: tune on segments of real flights
    (:mod:`jaxnav.tune_real`), filter every training and held-out segment before and after,
    write ``noise.json``, ``report.json``, ``loss.csv`` and ``loss.png``."""
    if not args.paths:
        raise SystemExit(f"jaxnav: tune {args.target}: give at least one training PATH (a folder, file or shared name)")
    for name, v in (("--steps", args.steps), ("--segments", args.segments)):
        if v < 1:
            raise SystemExit(f"jaxnav: {name} must be at least 1")
    if args.segment <= 0:
        raise SystemExit("jaxnav: --segment must be positive (seconds)")
    features = args.features or ("tracks" if args.target == "eqvio" else "synthetic")
    if args.start is not None and str(args.start) != "auto":
        try:
            start: float | None = float(args.start)
        except ValueError:
            raise SystemExit(f"jaxnav: --start {args.start!r}: give seconds or 'auto'") from None
    else:
        start = None
    init = _read_init(args.init)
    cache = configure_jax(args)
    from jaxnav.episodes.load import PipelineError
    from jaxnav.evaluate import filter_config
    from jaxnav.noise_file import NoiseFileError, git_revision, write_noise_file
    from jaxnav.tune import PHYSICAL_KEYS, tune
    from jaxnav.tune_real import (
        default_trainable,
        geometric_mean_ratio,
        intervals,
        pad_segments,
        real_segments,
        segment_errors,
        stack_segments,
        start_params,
        tuned_model,
    )  # fmt: skip

    tc = _tune_config(args, None if (args.train or args.fixed) else default_trainable(features))
    fixed = tuple(k for k, on in tc.trainable._asdict().items() if not on)
    if tc.loss == "nll" and "log_pixel_sigma" in fixed and features != "synthetic":
        say("note: the pixel sigma is held fixed; the nll loss then attributes all innovation to the IMU")
    label = "-".join(Path(p).name for p in args.paths)[:40]
    out = Path(args.out) if args.out else Path("runs") / f"tune-{args.target}-{label}-{datetime.now():%Y%m%d-%H%M%S}"
    prepare_out(out, args.force)
    t0 = time.perf_counter()

    progress = timed_say(t0)

    kw = dict(features=features, max_features=args.max_features, frontend=args.frontend,
              noise_model=init, pixel_sigma=args.pixel_sigma)  # fmt: skip
    try:
        train = [s for p in args.paths for s in real_segments(args.target, p, segment_s=args.segment,
                 count=args.segments, start=start, seed=args.seed, progress=progress, **kw)]  # fmt: skip
        held = [s for p in (args.holdout or []) for s in real_segments(args.target, p, segment_s=args.segment,
                count=args.segments, start=start, seed=args.seed + 100, progress=progress, **kw)]  # fmt: skip
        L = -(-max(intervals(s) for s in train) // 4) * 4  # rounded up: fewer distinct programs across runs
        train, held = pad_segments(train, L), pad_segments(held, L)  # one compiled filter for the before/after
        inputs, truth = stack_segments(train)
    except (ValueError, OSError) as e:  # PipelineError, NoiseFileError, a reader's DataError
        raise SystemExit(f"jaxnav: {e}") from None
    K = int(inputs.schedule.do_seq.shape[1])
    progress(
        f"tune: {len(train)} training and {len(held)} held-out segments of {K} keyframes, {features} features, "
        f"loss {tc.loss}, {tc.steps} Adam steps from {init.source if init else 'the dataset sensor figures'}"
    )
    fcfg = filter_config(args.method, "sequential")
    p0 = start_params(train, init)
    t1 = time.perf_counter()
    try:
        res = tune(p0, inputs, fcfg, tc, truth=truth, progress=_progress(tc, fixed, t1))
    except PipelineError as e:
        raise SystemExit(f"jaxnav: {e}") from None
    if res.skipped:
        say(f"{len(res.skipped)} step(s) had a non-finite loss or gradient and were skipped: {res.skipped[:10]}",
            warning=True)
    progress("filtering every segment with the initial and the tuned noise ...")
    rows: dict[str, dict] = {}
    for role, segs in (("training", train), ("held-out", held)):
        for seg in segs:
            before = segment_errors(seg, p0.to_noise(), fcfg)
            after = segment_errors(seg, res.final.to_noise(), fcfg)
            rows[seg.label] = {"role": role, "initial": before, "tuned": after}
    ratio = {role: geometric_mean_ratio([r["tuned"]["ate_rmse_m"] for r in rows.values() if r["role"] == role],
                                        [r["initial"]["ate_rmse_m"] for r in rows.values() if r["role"] == role])
             for role in ("training", "held-out")}  # fmt: skip
    _write_history(out, res, fixed, None, f"{args.target}: {tc.loss} tuning, {len(train)} segments of "
                   f"{args.segment:g} s")  # fmt: skip
    prov = {"data": [s.label for s in train], "dataset": args.target, "paths": list(args.paths), "features": features,
            "segment_s": args.segment, "loss": tc.loss, "steps": len(res.loss), "method": args.method,
            "trained": [PHYSICAL_KEYS[k] for k, on in tc.trainable._asdict().items() if on],
            "git_revision": git_revision(), "created": datetime.now().isoformat(timespec="seconds")}  # fmt: skip
    try:
        model = tuned_model(res.final, train, prov)
        write_noise_file(out / "noise.json", model, overwrite=True)
    except NoiseFileError as e:
        raise SystemExit(f"jaxnav: {e}") from None
    report = {
        "dataset": args.target, "training_paths": list(args.paths), "held_out_paths": list(args.holdout or []),
        "features": features, "segment_s": args.segment, "keyframes_per_segment": K, "loss": tc.loss,
        "method": args.method, "steps": len(res.loss),
        "initial_noise": p0.physical(), "initial_noise_source": init.source if init else "dataset sensor figures",
        "tuned_noise": res.final.physical(),
        "tuned_over_initial": {PHYSICAL_KEYS[k]: float(np.exp(float(a) - float(b)))
                               for k, a, b in zip(res.final._fields, res.final, p0, strict=True)
                               if a is not None and b is not None},  # fmt: skip
        "trained": prov["trained"], "loss_initial": float(res.loss[0]), "loss_final": float(res.loss[-1]),
        "skipped_steps": res.skipped, "segments": rows, "ate_ratio_tuned_to_initial_geometric_mean": ratio,
        "compile_cache_dir": cache, "files": ["report.json", "noise.json", "loss.csv", "loss.png"],
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }  # fmt: skip
    write_report(out / "report.json", report)
    table: list[tuple[str, ...]] = [("parameter", "initial", "tuned", "tuned/initial")]
    for k, name in PHYSICAL_KEYS.items():
        if k in fixed:
            continue
        table.append((name, f"{report['initial_noise'][name]:.4g}", f"{report['tuned_noise'][name]:.4g}",
                      f"{report['tuned_over_initial'][name]:.3f}"))  # fmt: skip
    print()
    print_table(table)
    f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    table = [("segment", "role", "ATE initial [m]", "ATE tuned [m]", "NIS/dof initial", "NIS/dof tuned")]
    for lab, r in rows.items():
        table.append((lab, r["role"], f(r["initial"]["ate_rmse_m"]), f(r["tuned"]["ate_rmse_m"]),
                      f(r["initial"]["nis_per_dof"]), f(r["tuned"]["nis_per_dof"])))  # fmt: skip
    print()
    print_table(table)
    print()
    say(f"ATE tuned / initial (geometric mean): training {f(ratio['training'])}, held-out {f(ratio['held-out'])}")
    timed_say(t0)(f"wrote {out}/noise.json (use: jaxnav run ... --noise {out}/noise.json), report.json, loss.csv, "
                  "loss.png")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``tune`` to the ``jaxnav`` sub-commands."""
    t = subparsers.add_parser("tune", help="tune the noise model by gradient descent through the whole filter")
    t.add_argument("target", help=f"a simulation preset ({preset_names()}) or a dataset ({', '.join(DATASETS)})")
    t.add_argument("paths", nargs="*", help="dataset: training sequences (folders, files or shared names, e.g. V1_02)")
    t.add_argument(
        "--loss", default="nll",
        help="nll (default: innovation likelihood, needs no truth), position (mean squared keyframe position "
        "error) or nees ((ln(ANEES/15))^2)",
    )  # fmt: skip
    t.add_argument("--steps", type=int, default=60, help="Adam steps (default 60)")
    t.add_argument("--lr", type=float, default=0.15, help="peak learning rate in log-sigma (default 0.15)")
    t.add_argument("--init", default=None, metavar="NOISE.JSON",
                   help="start from this noise file (default: preset: the true noise x --init-scale; dataset: its "
                   "sensor figures and the front end's pixel sigma)")  # fmt: skip
    t.add_argument("--init-scale", type=float, default=5.0, help="preset: start from every true sigma times this")
    t.add_argument("--runs", type=int, default=4, help="preset: training runs (default 4)")
    t.add_argument(
        "--holdout",
        nargs="+",
        default=None,
        help="preset: held-out runs (default 4); dataset: held-out sequences (paths or shared names)",
    )
    t.add_argument("--duration", type=float, default=None, help="preset: seconds per run (default 20)")
    t.add_argument("--method", default="trifocal", choices=("epipolar", "threeview", "trifocal"), help="constraint")
    t.add_argument("--train", default=None,
                   help="comma list of the parameters that move (physical names, e.g. pixel_sigma_px). Default: "
                   "preset: the five sigmas; dataset: the four IMU densities, and the pixel sigma of a real front end "
                   "(images, rendered, tracks; synthetic features are drawn with a known sigma). The "
                   "initial-sigma scale and bias correlation times stay fixed: one start per segment does not "
                   "identify them")  # fmt: skip
    t.add_argument(
        "--fixed",
        default=None,
        help=f"comma list of the parameters held fixed instead (preset default: {DEFAULT_FIXED_NAMES})",
    )
    t.add_argument("--batch-size", type=int, default=None, help="runs or segments per step (default: all)")
    t.add_argument(
        "--seed",
        type=int,
        default=0,
        help="preset: first training seed (held-out seeds start at seed+10000); dataset: feature seed",
    )
    t.add_argument(
        "--features",
        default=None,
        choices=FEATURES,
        help="dataset: feature source as in jaxnav run (default synthetic; eqvio: tracks)",
    )
    t.add_argument("--segment", type=float, default=20.0, help="dataset: seconds per training segment (default 20)")
    t.add_argument("--segments", type=int, default=2, help="dataset: segments per sequence (default 2)")
    t.add_argument("--start", default=None, help="dataset: first segment start, s after the beginning, or auto "
                   "(default: 0.25 s before the motion onset)")  # fmt: skip
    t.add_argument("--max-features", type=int, default=None, help="dataset: feature slots per triplet")
    t.add_argument("--frontend", default=None, choices=FRONTENDS, help="dataset: images front end")
    t.add_argument("--pixel-sigma", type=float, default=None, help="dataset: starting pixel sigma, px")
    t.add_argument("--out", default=None, help="output folder (default runs/tune-<target>-<time>)")
    t.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    add_cache_argument(t)
    t.set_defaults(func=cmd_tune)
    return t
