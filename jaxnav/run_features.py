"""Image features for ``jaxnav run``: EuRoC cam0 images and rendered sFly views through the
front end (:class:`jaxnav.vision.FrontEnd`), and the loop-pair oracle by revisit of the true
camera pose (:func:`centre_loop_finder`).  Used by :func:`jaxnav.pipeline.prepare`."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxnav.run_data import PipelineError, _no_calibration


def centre_loop_finder(
    centres: np.ndarray, R_nc: np.ndarray, kf_t: np.ndarray, *, min_age: float = 10.0, interval: float = 2.0,
    max_angle_deg: float = 30.0, max_offset: float = 0.35,
) -> Callable[[int], tuple[int, int] | None]:  # fmt: skip
    """Loop pairs for image features by revisit of the true camera pose (an oracle for place
    recognition, as landmark ids are for synthetic features; MATH.md §10): for keyframe ``k``,
    the consecutive pairs ``(i, i+1)`` at least ``min_age`` s older whose optical axes are
    within ``max_angle_deg`` of keyframe ``k``'s and whose centres are within ``max_offset``
    times keyframe ``k``'s height (``|z|``, the depth of a ground scene below a downward
    camera) of its centre horizontally, so that the three views overlap.  Among those, the
    pair farthest from keyframe ``k`` (a third view on top of the first two is
    near-degenerate).  At most one loop every ``interval`` s; call with increasing ``k``.

    Args:
        centres: ``(K, 3)`` camera centres (n, m).  R_nc: ``(K, 3, 3)`` camera-to-navigation
            rotations (``C_b^n C_c^b``).  kf_t: ``(K,)`` keyframe times (s).
    """
    K = len(kf_t)
    axis = R_nc[:, :, 2]  # optical axes in n
    height = np.maximum(np.abs(centres[:, 2]), 0.1)
    cos_max = math.cos(math.radians(max_angle_deg))
    state = {"last": -math.inf}

    def find(k: int) -> tuple[int, int] | None:
        if kf_t[k] - state["last"] < interval - 1e-9:
            return None
        best, best_d = None, -1.0
        for i in range(K - 1):
            if kf_t[k] - kf_t[i + 1] < min_age:
                break
            d = max(np.linalg.norm((centres[j] - centres[k])[:2]) / height[k] for j in (i, i + 1))
            if d > max_offset or min(axis[j] @ axis[k] for j in (i, i + 1)) < cos_max:
                continue
            if d > best_d:
                best, best_d = i, d
        if best is None:
            return None
        state["last"] = float(kf_t[k])
        return (best, best + 1)

    return find


def _image_triplets(seq, kf_t, max_features, cache_dir, say, descriptor="sift"):  # noqa: ANN001, ANN202
    """Triplet function over an EuRoC ASL folder's cam0 images (:class:`jaxnav.vision.FrontEnd`)."""
    from jaxnav.vision import Frame, FrontEnd, FrontEndConfig

    if not seq.image_files or seq.cam_t is None:
        raise PipelineError(f"{seq.name}: --features images needs an ASL folder with cam0/data.csv and images")
    if seq.camera is None or seq.R_cb is None or seq.lever_arm is None:
        raise PipelineError(_no_calibration(seq))
    cam_t = np.asarray(seq.cam_t)
    frames = []
    for x in kf_t:
        j = int(np.argmin(np.abs(cam_t - x)))
        path = Path(seq.image_files[j])
        if not path.is_file():
            raise PipelineError(f"{seq.name}: image {path} is missing")
        frames.append(Frame(frame_id=path.stem, path=path, time=float(cam_t[j])))
    fe = FrontEnd(
        config=FrontEndConfig(descriptor=descriptor), camera=seq.camera, dataset=seq.name, cache_dir=cache_dir
    )
    say(f"front end on {len(frames)} keyframe images (cached in {fe.cache.root if fe.cache else 'memory'})")
    from dataclasses import replace

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        uv, mask, _ = fe.triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        return uv[mask]

    return triplet, replace(seq.camera, distortion=(0.0, 0.0, 0.0, 0.0)), seq.R_cb, seq.lever_arm


def _rendered_triplets(seq, dataset, kf_t, max_features, cache_dir, say, descriptor="sift"):  # noqa: ANN001, ANN202
    """Triplet function over rendered downward views of a textured floor along the truth."""
    from jaxnav.camera import PinholeCamera
    from jaxnav.sim.along import downward_R_cb, interpolate_truth
    from jaxnav.vision import Frame, FrontEnd, FrontEndConfig, grace_hopper_texture, render_view

    if dataset != "sfly":
        raise PipelineError("--features rendered is for sfly (a downward camera over a textured floor)")
    cam = PinholeCamera(fx=450.0, fy=450.0, cx=375.5, cy=239.5, width=752, height=480)
    R_cb = downward_R_cb(seq.accel)
    lever = np.zeros(3)
    at = interpolate_truth(seq.truth, kf_t)
    tex = grace_hopper_texture()
    # texture pixel size near the ground sampling distance at the mean height (no aliasing)
    m_per_px = float(np.mean(at.p[:, 2])) / cam.fx * 1.5
    frames = []
    for k in range(len(kf_t)):
        img = render_view(tex, m_per_px, cam, at.C[k] @ R_cb, at.p[k], noise_sigma=2.0, rng=np.random.default_rng(k))
        frames.append(Frame(frame_id=f"{seq.name}-{kf_t[k]:.4f}", image=img, time=float(kf_t[k])))
    fe = FrontEnd(
        config=FrontEndConfig(descriptor=descriptor), camera=cam, dataset=f"{seq.name}-rendered", cache_dir=cache_dir
    )
    say(f"rendered {len(frames)} views; front end (cached)")

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        uv, mask, _ = fe.triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        return uv[mask]

    return triplet, cam, R_cb, lever
