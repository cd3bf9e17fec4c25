"""Accuracy of the iterated smoother (MATH.md §16, issue 33) against the filter and against the
same smoother linearized at the true poses (the reference that knows the truth).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/smooth_accuracy.py [--runs 12] [--duration 215]
[--passes 3] [--independent-noise] [--updates loop]`` (one process; about 2 s per 215 s run
after the compiles, about 6 s per pass in loop mode).

Scenario: ``paper-loop`` (its defaults: each image's pixel noise drawn once and shared by the
triplets that use it, as ``jaxnav simulate`` does; ``--independent-noise``: a fresh draw per
update, the filter's own model), sequential trifocal with the default filter, seeds
``0 … runs−1``.  Rows: the filter; one RTS pass (:func:`jaxnav.smooth.smooth`); the iterated
smoother after ``--passes`` passes (:func:`jaxnav.smooth.smooth_iterated`); one relinearized
pass at the true keyframe poses.  Columns: the run-averaged ATE without alignment and
SE(3)-aligned (:func:`jaxnav.metrics.ate`, m) and the 15-state NEES averaged over runs and
keyframes.  Nothing is asserted.

``--updates loop``: loop mode (sequential triplets in the first pass, loop triplets in the
second); rows: the default filter (Schmidt anchors), the filter on exact anchors
(``loop_prior="full"``, :func:`jaxnav.smooth.smoother_config`), one RTS pass over the state
augmented by the anchors (:func:`jaxnav.smooth.rts_pass_anchored`) and, with ``--passes`` > 1,
the iterated smoother (its later passes relinearize the loop triplets too, at the smoothed
first-pass poses; no truth-linearized row).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax
import numpy as np

from jaxnav.episodes.simulated import filter_inputs, filter_noise, fresh_noise_key, keyframe_truth, simulate_once
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter
from jaxnav.metrics import ate
from jaxnav.sim import cached_world, get_preset
from jaxnav.smooth import smooth, smooth_iterated, smoother_config
from jaxnav.types import FilterConfig, LinearizationPoses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--duration", type=float, default=215.0)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--independent-noise", action="store_true")
    ap.add_argument("--updates", default="sequential", choices=("sequential", "loop"))
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    cfg = get_preset("paper-loop").replace(duration=args.duration)
    world, arrays = cached_world(cfg)
    fc = FilterConfig(method="trifocal", smoother_tape=True)
    noise = filter_noise(cfg)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    t0 = time.perf_counter()
    for seed in range(args.runs):
        run = simulate_once(arrays, seed, cfg)
        key = fresh_noise_key(seed, args.independent_noise)
        inputs = filter_inputs(world, arrays, run, args.updates, fresh_noise_key=key)
        truth = keyframe_truth(world, arrays, run)
        if args.updates == "loop":
            out = run_filter(inputs, FilterConfig(method="trifocal", updates="loop"), noise)
            fx = smoother_config(FilterConfig(method="trifocal", updates="loop"))
            exact = run_filter(inputs, fx, noise)
            one = smooth(fx, exact)
            estimates = [("filter (Schmidt anchors)", out.nav, out.P), ("filter on exact anchors", exact.nav, exact.P),
                         ("one RTS pass", one.nav, one.P)]  # fmt: skip
            if args.passes > 1:
                it, _, _ = smooth_iterated(inputs, fx, noise, args.passes, out=exact)
                estimates.append((f"{args.passes} passes", it.nav, it.P))
        else:
            out = run_filter(inputs, fc, noise)
            one = smooth(fc, out)
            it, _, _ = smooth_iterated(inputs, fc, noise, args.passes, out=out)
            ref_out = run_filter(inputs._replace(linearize_at=LinearizationPoses(truth.p, truth.C)),
                                 fc.replace(iterations=1), noise)  # fmt: skip
            ref = smooth(fc, ref_out)
            estimates = [("filter", out.nav, out.P), ("one RTS pass", one.nav, one.P), (f"{args.passes} passes", it.nav,
                         it.P), ("linearized at the truth", ref.nav, ref.P)]  # fmt: skip
        for name, nav, P in estimates:
            p, tp = np.asarray(nav.p), np.asarray(truth.p)
            e = np.asarray(nav_error(truth, nav))
            nees = float(np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(np.asarray(P)), e)[1:]))
            rows.setdefault(name, []).append((ate(p, tp, "none").rmse, ate(p, tp, "se3").rmse, nees))
        print(f"run {seed + 1}/{args.runs} ({time.perf_counter() - t0:.0f} s)", flush=True)
    noise_kind = "independent per update" if args.independent_noise else "shared by the triplets of an image"
    print(f"\npaper-loop, {args.duration:g} s, {args.runs} runs, {args.updates} mode, image noise {noise_kind}")
    print("| estimate | ATE (no alignment) | ATE (SE(3)-aligned) | NEES (15) |\n|---|---|---|---|")
    for name, v in rows.items():
        a = np.asarray(v)
        print(f"| {name} | {a[:, 0].mean():.3f} m | {a[:, 1].mean():.3f} m | {a[:, 2].mean():.2f} |")


if __name__ == "__main__":
    main()
