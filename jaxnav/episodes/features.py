"""Image features for ``jaxnav run``: EuRoC cam0 images and rendered sFly views through the
front end (:class:`jaxnav.vision.FrontEnd`), and the loop-pair oracle by revisit of the true
camera pose (:func:`centre_loop_finder`).  Used by :func:`jaxnav.episodes.real.prepare`."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxnav.choices import FRONTENDS
from jaxnav.episodes.load import PipelineError, no_calibration_message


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


def frontend_config(frontend: str):  # noqa: ANN201
    """:class:`jaxnav.vision.FrontEndConfig` of a ``--frontend`` name (:data:`FRONTENDS`)."""
    from jaxnav.vision import FrontEndConfig

    if frontend not in FRONTENDS:
        raise PipelineError(f"unknown front end {frontend!r}; choose one of {', '.join(FRONTENDS)}")
    if frontend == "klt":
        return FrontEndConfig(tracker="klt")
    return FrontEndConfig(descriptor="icimgp" if frontend == "icimgp" else "sift")


class _Progress:
    """Periodic front-end progress lines: every ``every`` triplets, the count and ms per triplet."""

    def __init__(self, say, total: int, every: int = 20) -> None:  # noqa: ANN001
        import time

        self.say, self.total, self.every, self.n = say, total, every, 0
        self.clock = time.perf_counter
        self.t0 = self.clock()

    def tick(self) -> None:
        self.n += 1
        if self.n % self.every == 0 or self.n == self.total:
            ms = 1e3 * (self.clock() - self.t0) / self.n
            self.say(f"front end: {self.n}/{self.total} sequential triplets, {ms:.0f} ms each")


def sequence_frames(seq, times: np.ndarray | None = None) -> list:  # noqa: ANN001
    """The camera images of a reader's :class:`~jaxnav.types.Sequence` (an EuRoC ASL folder's
    cam0 files and times) as front-end :class:`jaxnav.vision.Frame` objects: the frame nearest
    to each of ``times (K,)`` s, default every frame.  Frame ids are the file stems (EuRoC: the
    ns timestamps).  Raises :class:`PipelineError` naming the sequence when it has no images
    or an image file is missing."""
    from jaxnav.vision import Frame

    if not seq.image_files or seq.cam_t is None:
        raise PipelineError(f"{seq.name}: no camera images (an ASL folder with cam0/data.csv and its images)")
    cam_t = np.asarray(seq.cam_t)
    rows = range(len(cam_t)) if times is None else [int(np.argmin(np.abs(cam_t - x))) for x in times]
    frames = []
    for j in rows:
        path = Path(seq.image_files[j])
        if not path.is_file():
            raise PipelineError(f"{seq.name}: image {path} is missing")
        frames.append(Frame(frame_id=path.stem, path=path, time=float(cam_t[j])))
    return frames


def image_triplets(seq, kf_t, max_features, cache_dir, say, frontend="klt"):  # noqa: ANN001, ANN202
    """Triplet function over an EuRoC ASL folder's cam0 images (:class:`jaxnav.vision.FrontEnd`).

    Sequential triplets ``(k-2, k-1, k)`` go through the ``frontend`` chosen; loop triplets
    (older pair, current keyframe) through SIFT descriptors when ``frontend == "klt"``,
    because a KLT track cannot be re-found after the camera has left and come back.
    """
    from dataclasses import replace

    from jaxnav.vision import FrontEnd

    if not seq.image_files or seq.cam_t is None:
        raise PipelineError(f"{seq.name}: --features images needs an ASL folder with cam0/data.csv and images")
    if seq.camera is None or seq.R_cb is None or seq.lever_arm is None:
        raise PipelineError(no_calibration_message(seq))
    frames = sequence_frames(seq, kf_t)
    fe = FrontEnd(config=frontend_config(frontend), camera=seq.camera, dataset=seq.name, cache_dir=cache_dir)
    loop_fe = fe
    if frontend == "klt":
        loop_fe = FrontEnd(config=frontend_config("sift"), camera=seq.camera, dataset=seq.name, cache_dir=cache_dir)
    say(f"front end {frontend} on {len(frames)} keyframe images (cached in {fe.cache.root if fe.cache else 'memory'})")
    progress = _Progress(say, max(len(frames) - 2, 0))

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        sequential = (i1, i2) == (k - 2, k - 1)
        uv, mask, _ = (fe if sequential else loop_fe).triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        if sequential:
            progress.tick()
        return uv[mask]

    return triplet, replace(seq.camera, distortion=(0.0, 0.0, 0.0, 0.0)), seq.R_cb, seq.lever_arm


def rendered_triplets(seq, dataset, kf_t, max_features, cache_dir, say, frontend="sift"):  # noqa: ANN001, ANN202
    """Triplet function over rendered downward views of a textured floor along the truth."""
    from jaxnav.camera import PinholeCamera
    from jaxnav.sim.along import downward_R_cb
    from jaxnav.truth import interpolate_truth
    from jaxnav.vision import Frame, FrontEnd, grace_hopper_texture, render_view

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
    fe = FrontEnd(config=frontend_config(frontend), camera=cam, dataset=f"{seq.name}-rendered", cache_dir=cache_dir)
    say(f"rendered {len(frames)} views; front end (cached)")

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        uv, mask, _ = fe.triplets_padded(frames[i1], frames[i2], frames[k], max_features)
        return uv[mask]

    return triplet, cam, R_cb, lever
