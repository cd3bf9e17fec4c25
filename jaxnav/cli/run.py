"""``jaxnav run``: its argument parser and command (load, prepare, run every method, write
the report, trajectories and figures)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from jaxnav.choices import DATASETS, FEATURES, FRONTENDS, METHODS
from jaxnav.cli.common import (
    add_cache_argument,
    configure_jax,
    prepare_out,
    print_table,
    say,
    smooth_passes_arg,
    timed_say,
)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``run`` to the ``jaxnav`` sub-commands."""
    r = subparsers.add_parser("run", help="run every method on a real sequence (real IMU and ground truth)")
    r.add_argument("dataset", choices=DATASETS, help="euroc, tumvi, sfly or eqvio")
    r.add_argument("path", help="dataset folder or file, or 'shared' (euroc/tumvi: also V1_01, room1, ...)")
    r.add_argument(
        "--method", default="all", help="all (default) or a comma list of ins, epipolar, threeview, trifocal"
    )
    r.add_argument(
        "--features",
        default=None,
        choices=FEATURES,
        help="synthetic (default; tracks for eqvio), tracks, images (EuRoC ASL images), rendered (sfly)",
    )
    r.add_argument(
        "--start",
        default="auto",
        help="seconds to skip after the start of IMU and truth, or auto (default: 0.25 s before the motion onset)",
    )
    r.add_argument("--duration", type=float, default=None, help="seconds to process (default: all)")
    r.add_argument(
        "--keyframe-every",
        type=int,
        default=None,
        help="listed camera frames per keyframe (default: 0.2 s apart at the median interval of the frame times, "
        "e.g. 10 at 50 Hz, 4 at 20 Hz, 2 at 10 Hz)",
    )
    r.add_argument(
        "--max-features", type=int, default=None,
        help="feature slots per update (default 150 for --features images, 48 otherwise), filled by spatial bucketing",
    )  # fmt: skip
    r.add_argument(
        "--pixel-sigma", type=float, default=None,
        help="image noise, px (default 0.3 for KLT on images, 1.5 for descriptors on images and for tracks, 1 else)",
    )  # fmt: skip
    r.add_argument(
        "--updates",
        default="sequential",
        choices=("sequential", "both"),
        help="sequential triplets, or also loop triplets where the sequence revisits a place",
    )
    r.add_argument(
        "--frontend",
        default=None,
        choices=FRONTENDS,
        help="image front end for --features images/rendered: klt (Lucas-Kanade tracks, the default for images), "
        "sift (the default for rendered) or icimgp (SIFT keypoints, the descriptor reconstructed in "
        "jaxnav.vision.icimgp); loop triplets always use descriptors",
    )
    r.add_argument("--descriptor", dest="frontend", choices=FRONTENDS, help=argparse.SUPPRESS)  # old name
    r.add_argument("--loop-min-age", type=float, default=10.0, help="a loop pair is at least this many s older")
    r.add_argument("--imu-noise-scale", type=float, default=1.0, help="multiply the IMU noise densities")
    r.add_argument("--noise", default=None, metavar="NOISE.JSON",
                   help="a noise file (jaxnav tune writes one; format: jaxnav.noise_file) instead of the dataset's "
                   "sensor figures: IMU densities, pixel sigma per front end, initial-sigma scale")  # fmt: skip
    r.add_argument("--groundtruth", default=None, help="ground-truth file overriding the dataset's")
    r.add_argument("--drop-bad-rows", action="store_true", help="drop malformed data rows instead of stopping")
    r.add_argument("--no-timing", action="store_true", help="skip the per-update timing")
    r.add_argument(
        "--smooth", action="store_true",
        help="also smooth the keyframe states over the whole flight (the iterated smoother: an RTS pass over the "
        "cloned state, then passes with the triplet factors relinearized at the smoothed poses, MATH.md §16; "
        "with --updates both its filter runs on exact anchors, loop_prior='full'): report.json "
        "methods.<m>.smoothed, trajectory_<m>_smoothed.tum",
    )  # fmt: skip
    r.add_argument(
        "--smooth-passes",
        type=smooth_passes_arg,
        default=None,
        metavar="N",
        help="the smoother's passes (default 3; 1: one RTS pass at the filter's linearization points)",
    )
    r.add_argument("--seed", type=int, default=0, help="seed of the synthetic landmarks and pixel noise")
    r.add_argument("--out", default=None, help="output folder (default runs/run-<dataset>-<time>)")
    r.add_argument("--force", action="store_true", help="write into a non-empty output folder")
    add_cache_argument(r)
    r.set_defaults(func=cmd_run)
    return r


def cmd_run(args: argparse.Namespace) -> int:
    """``jaxnav run``: load, prepare, run every method, write report, trajectories, figures."""
    from datetime import datetime

    from jaxnav.episodes.load import load_dataset
    from jaxnav.episodes.real import prepare
    from jaxnav.evaluate import run_pipeline
    from jaxnav.results import write_outputs

    cache = configure_jax(args)
    methods = METHODS if args.method == "all" else tuple(m.strip() for m in args.method.split(","))
    for m in methods:
        if m not in METHODS:
            raise SystemExit(f"jaxnav: --method {m!r}: choose 'all' or a comma list of {', '.join(METHODS)}")
    if args.duration is not None and args.duration <= 0:
        raise SystemExit("jaxnav: --duration must be positive")
    if args.keyframe_every is not None and args.keyframe_every < 1:
        raise SystemExit("jaxnav: --keyframe-every must be at least 1")
    if args.max_features is not None and args.max_features < 1:
        raise SystemExit("jaxnav: --max-features must be at least 1")
    features = args.features or ("tracks" if args.dataset == "eqvio" else "synthetic")
    if str(args.start) == "auto":
        start = None
    else:
        try:
            start = float(args.start)
        except ValueError:
            raise SystemExit(f"jaxnav: --start {args.start!r}: give seconds or 'auto'") from None
        if start < 0:
            raise SystemExit("jaxnav: --start must not be negative")
    t0 = time.perf_counter()
    progress = timed_say(t0)

    noise_model = None
    if args.noise is not None:
        from jaxnav.noise_file import NoiseFileError, read_noise_file

        try:
            noise_model = read_noise_file(args.noise)
        except NoiseFileError as e:
            raise SystemExit(f"jaxnav: --noise: {e}") from None
    try:
        seq, tracks = load_dataset(args.dataset, args.path, drop_bad_rows=args.drop_bad_rows,
                                   groundtruth=args.groundtruth)  # fmt: skip
        progress(f"read {args.dataset} {seq.name}: {len(seq)} IMU samples over {seq.duration:.1f} s")
        out = Path(args.out) if args.out else Path("runs") / f"run-{args.dataset}-{datetime.now():%Y%m%d-%H%M%S}"
        prepare_out(out, args.force)
        ep = prepare(
            args.dataset, seq, features=features, tracks=tracks, start=start, duration=args.duration,
            keyframe_every=args.keyframe_every, max_features=args.max_features, pixel_sigma=args.pixel_sigma,
            seed=args.seed, updates=args.updates, imu_noise_scale=args.imu_noise_scale, progress=progress,
            frontend=args.frontend, loop_min_age=args.loop_min_age, noise_model=noise_model,
        )  # fmt: skip
    except (ValueError, OSError) as e:  # PipelineError, the readers' DataError, a missing file
        raise SystemExit(f"jaxnav: {e}") from None
    for n in ep.notes:
        if n.startswith("IMU:") or "dropped" in n:
            say(f"note: {n}")
    sk = ep.provenance.get("skipped_triplets", {})
    if sk:
        say(f"triplets not scheduled: {sk}")
    try:
        results = run_pipeline(ep, methods, timing=not args.no_timing, progress=progress, smooth=args.smooth,
                               smooth_passes=args.smooth_passes)  # fmt: skip
    except ValueError as e:  # a run the filter or the smoother refuses (named field, e.g. the smoother's tape size)
        raise SystemExit(f"jaxnav: {e}") from None
    bad = [m for m, r in results.items() if not r.finite]
    rep = write_outputs(out, ep, results, {"path": str(args.path), "compile_cache_dir": cache})
    for m, entry in rep["methods"].items():
        resp = entry.get("joint_test_responses", {})
        if any(resp.values()):
            n_inf, n_skip = resp.get("inflated", 0), resp.get("skipped", 0)
            say(f"{m}: {n_inf} update(s) failed the joint NIS test and had their image noise inflated, "
                f"{n_skip} were skipped (FilterConfig.on_inconsistent)")
    rows = [("method", "ATE [m]", "ATE SE3 [m]", "final [m]", "features", "update ms")]
    for m, entry in rep["methods"].items():
        f = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
        rows.append((m, f(entry["ate_rmse_m"]), f(entry["ate_rmse_se3_m"]), f(entry["final_position_error_m"]),
                     f(entry["features_per_update_mean"], 1), f(entry["update_time_ms_median"], 2)))  # fmt: skip
        if "smoothed" in entry:
            s = entry["smoothed"]
            rows.append((f"{m} smoothed", f(s["ate_rmse_m"]), f(s["ate_rmse_se3_m"]), f(s["final_position_error_m"]),
                         "", ""))  # fmt: skip
    print()
    print_table(rows)
    print()
    timed_say(t0)(f"wrote {out}/report.json, trajectory_*.tum and figures")
    if bad:
        say(f"non-finite output for {', '.join(bad)} (no trajectory written)", warning=True)
        return 1
    return 0
