"""Front end on real moving images: ms per image, triplets and their accuracy, per tracker.

Images: the sequential keyframe triplets ``(k-2, k-1, k)`` of the shared EuRoC MH_05 part 1
(``euroc_MH05_images_part1``: 146 cam0 frames at 10 Hz; keyframes every 2nd frame, 0.2 s
apart, as ``jaxnav run`` picks them).  Trackers: KLT (Shi-Tomasi corners in the middle view,
pyramidal Lucas-Kanade to views 1 and 3 with a forward-backward check, RANSAC on three pairs:
:mod:`jaxnav.vision.klt`) and the descriptor path (SIFT keypoints with SIFT or ICIMGP
descriptors, ratio test, RANSAC per pair, chaining; pairs shared by consecutive triplets are
matched once).  No disk cache: every run reads and processes every image.

Printed per tracker: ms per keyframe image (the whole sequence's front-end time over the
keyframe count, median of ``--repeats`` runs; image reading included), triplets per update
(median, minimum), and their accuracy against the ground truth: the Sampson distance (px) of
each triplet's views 1 and 3 to the true epipolar geometry of those two keyframes (VICON
poses through ``T_BS``; the truth's own rotation error, about 0.1°, alone gives about 0.5 px
at f = 458 px, so this is an upper bound of the tracking error).

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tracker.py [--repeats 3] [--every 2]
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
from jaxnav.datasets import data_root, read_euroc_asl
from jaxnav.episodes.features import frontend_config
from jaxnav.truth import interpolate_truth
from jaxnav.vision import Frame, FrontEnd


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def sampson_px(xa: np.ndarray, xb: np.ndarray, E: np.ndarray, f: float) -> np.ndarray:
    """Sampson distance (px) of normalized points ``xa, xb (N, 2)`` to ``x_bᵀ E x_a = 0``."""
    ha = np.concatenate([xa, np.ones((len(xa), 1))], axis=1)
    hb = np.concatenate([xb, np.ones((len(xb), 1))], axis=1)
    Ea, Etb = ha @ E.T, hb @ E
    r = np.sum(hb * Ea, axis=1)
    return f * np.abs(r) / np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--every", type=int, default=2, help="listed frames per keyframe (2: 0.2 s at 10 Hz)")
    ap.add_argument("--trackers", default="klt,sift,icimgp")
    args = ap.parse_args()

    seq = read_euroc_asl(data_root() / "euroc_MH05_images_part1")
    assert seq.camera is not None and seq.R_cb is not None and seq.lever_arm is not None and seq.truth is not None
    assert seq.image_files is not None and seq.cam_t is not None
    names = seq.image_files[:: args.every]
    times = np.asarray(seq.cam_t)[:: args.every]
    frames = [Frame(frame_id=os.path.basename(str(n)).split(".")[0], path=n, time=float(t))
              for n, t in zip(names, times, strict=True)]  # fmt: skip
    at = interpolate_truth(seq.truth, times)
    R_nc = at.C @ np.asarray(seq.R_cb)
    c = at.p + np.einsum("kij,j->ki", at.C, np.asarray(seq.lever_arm))
    f = 0.5 * (seq.camera.fx + seq.camera.fy)
    K = len(frames)
    print(f"EuRoC MH_05 part 1: {K} keyframes (every {args.every} of {len(seq.image_files)} frames, "
          f"{float(np.median(np.diff(times))):.2f} s apart), {seq.camera.width}x{seq.camera.height}, "
          f"median of {args.repeats} runs, no disk cache")  # fmt: skip
    hdr = (f"{'tracker':<8} {'ms/image':>8} {'triplets med':>12} {'min':>5} {'>=150':>6} "
           f"{'Sampson 1-3 med px':>18} {'p90 px':>7}")  # fmt: skip
    print(hdr)
    print("-" * len(hdr))
    for name in args.trackers.split(","):
        times_ms = []
        counts: list[int] = []
        errs: list[np.ndarray] = []
        for rep in range(args.repeats):
            fe = FrontEnd(frontend_config(name), seq.camera, use_cache=False)
            t0 = time.perf_counter()
            tris = [fe.triplets(frames[k - 2], frames[k - 1], frames[k], strict=False) for k in range(2, K)]
            times_ms.append(1e3 * (time.perf_counter() - t0) / K)
            if rep == 0:
                for k, tri in zip(range(2, K), tris, strict=True):
                    counts.append(tri.count)
                    if tri.count and tri.normalized is not None:
                        a, b = k - 2, k
                        R_ba = R_nc[b].T @ R_nc[a]
                        t_ba = R_nc[b].T @ (c[a] - c[b])
                        errs.append(sampson_px(tri.normalized[:, 0], tri.normalized[:, 2], _skew(t_ba) @ R_ba, f))
        e = np.concatenate(errs) if errs else np.zeros(1)
        n150 = sum(x >= 150 for x in counts)
        med, p90 = float(np.median(e)), float(np.percentile(e, 90))
        print(f"{name:<8} {statistics.median(times_ms):>8.1f} {statistics.median(counts):>12.0f} {min(counts):>5d} "
              f"{n150:>3d}/{len(counts):<2d} {med:>18.2f} {p90:>7.2f}")  # fmt: skip
    print(
        "ms/image: the sequence's front-end time / keyframes (image reading, detection, tracking or matching, "
        "RANSAC, undistortion)."
    )
    print("ICIMGP is our reconstruction (shared/design/ICIMGP.md), not Dong's code.")


if __name__ == "__main__":
    main()
