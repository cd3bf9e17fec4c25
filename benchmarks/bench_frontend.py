"""Image front end: SIFT vs ICIMGP (reconstruction) time per image pair, matches and inliers.

Images: pairs of the shared EuRoC V1_01 excerpt (752x480, static MAV; skipped when the data
folder is absent) and 320x240 renders of the Grace Hopper texture on the ground plane along
a known motion (:mod:`jaxnav.vision.render`).  Both descriptors use the same SIFT keypoints,
ratio test (0.8) and essential-matrix RANSAC (1 px).  Per pair: median over ``--repeats``
runs of the time to detect + describe both images, and of ratio test + RANSAC + recoverPose;
matches after the ratio test, RANSAC inliers, their ratio, and for renders the fraction of
inliers within 1.5 px of the true correspondence; the triplet count of the first three frames.
No cache is used (each run does all the image work).

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_frontend.py [--repeats 5] [--features 1000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from jaxnav.camera import PinholeCamera
from jaxnav.datasets import DataError, data_root, read_euroc_asl
from jaxnav.episodes.features import sequence_frames
from jaxnav.vision import (
    Frame,
    FrontEnd,
    FrontEndConfig,
    detect_and_describe,
    downward_R_cn,
    grace_hopper_texture,
    ground_point_of_pixel,
    match_features,
    project_points,
    render_view,
)

RENDER_CAM = PinholeCamera(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
RENDER_POSES = [
    (downward_R_cn(0.00, 0.02, -0.01), np.array([-0.3, 0.0, 3.0])),
    (downward_R_cn(0.06, -0.01, 0.02), np.array([0.0, 0.1, 3.1])),
    (downward_R_cn(0.12, 0.01, 0.00), np.array([0.3, 0.2, 2.9])),
    (downward_R_cn(0.52, 0.00, 0.00), np.array([0.1, 0.05, 3.0])),  # 30° yaw from view 0
]


def bench_pair(img_a, img_b, cfg, cam, repeats, truth=None):
    t_det, t_match = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fa = detect_and_describe(img_a, cfg, cam)
        fb = detect_and_describe(img_b, cfg, cam)
        t1 = time.perf_counter()
        m = match_features(fa, fb, cfg, cam)
        t2 = time.perf_counter()
        t_det.append(t1 - t0)
        t_match.append(t2 - t1)
    row = {
        "kp": (len(fa) + len(fb)) / 2, "det_ms": 1e3 * statistics.median(t_det),
        "match_ms": 1e3 * statistics.median(t_match), "putative": m.n_putative, "inliers": m.n_inliers,
        "ratio": m.inlier_ratio, "correct": float("nan"),
    }  # fmt: skip
    if truth is not None and m.n_inliers:
        (Ra, ca), (Rb, cb) = truth
        X = ground_point_of_pixel(fa.undistorted[m.idx[:, 0]], cam, Ra, ca)
        e = np.linalg.norm(project_points(X, cam, Rb, cb)[0] - fb.undistorted[m.idx[:, 1]], axis=1)
        row["correct"] = float(np.mean(e < 1.5))
    return row


def triplet_count(frames, cfg, cam):
    fe = FrontEnd(cfg, cam, use_cache=False)
    return fe.triplets(*frames[:3], strict=False).count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--features", type=int, default=1000)
    args = ap.parse_args()

    cases = []  # (name, images a/b, camera, truth or None, frames for triplets)
    try:
        eseq = read_euroc_asl(data_root() / "euroc_V1_01_easy_micro" / "MicroEurocDataset")
        ef, ecam = sequence_frames(eseq), eseq.camera
        eimg = {i: ef[i].load() for i in (0, 10, 20, 50, 94)}
        trip = [Frame(ef[i].frame_id, image=eimg[i]) for i in (0, 10, 20)]
        for j in (10, 50, 94):
            cases.append((f"EuRoC 0-{j}", eimg[0], eimg[j], ecam, None, trip))
    except DataError as e:
        print(f"(EuRoC rows skipped: {e})")
    tex = grace_hopper_texture()
    rimg = [render_view(tex, 0.01, RENDER_CAM, R, c, noise_sigma=1.0, rng=np.random.default_rng(k))
            for k, (R, c) in enumerate(RENDER_POSES)]  # fmt: skip
    rtrip = [Frame(f"r{k}", image=im) for k, im in enumerate(rimg[:3])]
    for a, b, label in ((0, 1, "render 0-1"), (0, 2, "render 0-2"), (0, 3, "render 30° yaw")):
        cases.append((label, rimg[a], rimg[b], RENDER_CAM, (RENDER_POSES[a], RENDER_POSES[b]), rtrip))

    hdr = (f"{'pair':<16} {'desc':<7} {'kp/img':>6} {'det+desc ms':>11} {'match ms':>8} {'pair ms':>8} "
           f"{'matches':>7} {'inliers':>7} {'ratio':>6} {'correct':>7} {'triplets':>8}")  # fmt: skip
    print(f"median of {args.repeats} runs, {args.features} SIFT features per image, OpenCV RANSAC on E (1 px)")
    print(hdr)
    print("-" * len(hdr))
    tcache: dict[tuple[int, str], int] = {}
    for name, ia, ib, cam, truth, trip in cases:
        for desc in ("sift", "icimgp"):
            cfg = FrontEndConfig(descriptor=desc, n_features=args.features)
            r = bench_pair(ia, ib, cfg, cam, args.repeats, truth)
            key = (id(trip), desc)
            if key not in tcache:
                tcache[key] = triplet_count(trip, cfg, cam)
            corr = "" if np.isnan(r["correct"]) else f"{r['correct']:.3f}"
            print(f"{name:<16} {desc:<7} {r['kp']:>6.0f} {r['det_ms']:>11.1f} {r['match_ms']:>8.1f} "
                  f"{r['det_ms'] + r['match_ms']:>8.1f} {r['putative']:>7d} {r['inliers']:>7d} {r['ratio']:>6.3f} "
                  f"{corr:>7} {tcache[key]:>8d}")  # fmt: skip
    print("det+desc: both images; triplets: frames (0, 10, 20) for EuRoC, renders 0-1-2 (same for every row).")
    print("ICIMGP is our reconstruction (shared/design/ICIMGP.md), not Dong's code.")


if __name__ == "__main__":
    main()
