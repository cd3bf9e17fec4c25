"""Synthetic camera observations along a *real* trajectory (real IMU, real ground truth).

For sequences that have a real IMU and ground truth but no usable images (sFly 1LoopDown,
EuRoC, TUM-VI), this module makes the camera half of the problem: a landmark field around the
ground-truth trajectory, projected into a camera that rides on the ground-truth poses at the
real (or, for 1LoopDown, a 50 Hz) camera times.  The filter then meets the real inertial
errors (biases, scale errors, vibration, clock jitter) with vision whose statistics are known.

Pipeline (all NumPy, nothing traced):

1. Ground truth at the keyframes (:func:`jaxnav.truth.interpolate_truth`: spline position,
   slerp attitude, invalid across long truth gaps).
2. Landmarks: :func:`ground_landmarks` (a downward camera: points on the floor, like
   :func:`jaxnav.sim.world._landmark_field`) or :func:`room_landmarks` (a forward camera,
   EuRoC/TUM-VI cam0 with the dataset's ``T_BS``: points on the floor, ceiling and four walls
   of a box room around the flight volume).
3. :func:`observe_keyframes`: pinhole projection with the real intrinsics (undistorted
   pixels: the filter's measurement model), points in front of the camera and inside the
   image kept, at most ``M`` per frame chosen by a fixed per-landmark priority (so that the
   same points stay selected while visible, as a tracker would keep them), plus
   ``N(0, σ²)`` pixel noise drawn once per image (triplets that share an image share its
   noise, as with a real tracker).
4. :func:`build_schedule`: sequential triplets ``(k−2, k−1, k)`` over the keyframes and,
   optionally, loop triplets (a consecutive pair of keyframes at least ``loop_min_age`` s
   older, with the most landmarks in common with keyframe ``k``), matched by landmark id
   with :func:`jaxnav.sim.world.match_slots`.  Triplets with fewer than ``min_triplets``
   matches, or whose true camera baselines are shorter than ``min_baseline`` (degenerate
   geometry, MATH.md O19), are not scheduled, so the filter skips them.

:func:`synthetic_along` does all four and returns :class:`AlongTrack`, whose ``schedule`` is
the filter's :class:`~jaxnav.types.FilterSchedule` (pixels ``(K, M, 3, 2)`` plus masks).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.sim.world import match_slots
from jaxnav.truth import TruthAt, interpolate_truth
from jaxnav.types import GroundTruth

if TYPE_CHECKING:
    from jaxnav.types import FilterSchedule

# ---- landmarks ---------------------------------------------------------------------------


def ground_landmarks(
    track: np.ndarray, rng: np.random.Generator, *, ground_z: float = 0.0, band: float = 2.0,
    density: float = 20.0, relief: float = 0.05,
) -> np.ndarray:  # fmt: skip
    """Points on the floor ``z = ground_z ± relief`` within ``band`` m (horizontally) of the
    track ``(N, 3)``; ``density`` per m².  ``(L, 3)`` in n."""
    xy = np.asarray(track)[:, :2]
    lo, hi = xy.min(axis=0) - band, xy.max(axis=0) + band
    n = rng.poisson(density * float(np.prod(hi - lo)))
    pts = rng.uniform(lo, hi, size=(n, 2))
    # thin the track to a spacing of band / 4, then keep points within the band
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    _, first = np.unique(np.floor(arc / (band / 4.0)), return_index=True)
    tr = xy[first]
    keep = np.zeros(n, dtype=bool)
    for s in range(0, n, 4096):
        d2 = ((pts[s : s + 4096, None, :] - tr[None]) ** 2).sum(-1).min(axis=1)
        keep[s : s + 4096] = d2 <= band * band
    pts = pts[keep]
    z = ground_z + rng.uniform(-relief, relief, size=(len(pts), 1))
    return np.concatenate([pts, z], axis=1)


def room_landmarks(
    track: np.ndarray, rng: np.random.Generator, *, margin: float = 2.0, below: float = 1.0,
    above: float = 1.0, density: float = 3.0, relief: float = 0.05,
) -> np.ndarray:  # fmt: skip
    """Points on the six faces of a box room around the flight volume.

    The box spans the track's ``(N, 3)`` bounding box grown by ``margin`` m horizontally,
    ``below`` m under its lowest and ``above`` m over its highest point; each face carries a
    Poisson number of uniform points (``density`` per m²), displaced off the face by up to
    ``±relief`` m (texture relief).  ``(L, 3)`` in n.
    """
    track = np.asarray(track)
    lo = track.min(axis=0) - np.array([margin, margin, below])
    hi = track.max(axis=0) + np.array([margin, margin, above])
    out = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        area = float(np.prod(hi[others] - lo[others]))
        for value in (lo[axis], hi[axis]):
            n = rng.poisson(density * area)
            pts = np.empty((n, 3))
            for a in others:
                pts[:, a] = rng.uniform(lo[a], hi[a], size=n)
            pts[:, axis] = value + rng.uniform(-relief, relief, size=n)
            out.append(pts)
    return np.concatenate(out, axis=0)


def downward_R_cb(accel: np.ndarray) -> np.ndarray:
    """``C_c^b`` of a camera looking down, for any IMU axis convention.

    "Down" in the body frame is ``−f̄/|f̄|`` for the mean specific force ``f̄`` of ``accel
    (N, 3)`` (a hovering or slowly moving vehicle measures ``−g`` rotated into b, i.e. up).
    The optical axis ``z_c`` is that direction, ``x_c`` the body x axis made orthogonal to it
    (the image's right is the body's forward), ``y_c = z_c × x_c``.
    """
    f = np.mean(np.asarray(accel, dtype=np.float64), axis=0)
    z = -f / np.linalg.norm(f)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)  # columns: camera axes in b


# ---- observations ------------------------------------------------------------------------


def observe_keyframes(
    camera: PinholeCamera, R_cb: np.ndarray, lever_arm: np.ndarray, p: np.ndarray, C: np.ndarray,
    landmarks: np.ndarray, priority: np.ndarray, max_features: int, *, rng: np.random.Generator | None = None,
    pixel_sigma: float = 0.0, min_depth: float = 0.1, max_depth: float = math.inf, margin_px: float = 2.0,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Project ``landmarks (L, 3)`` into frames at poses ``p (K, 3)``, ``C (K, 3, 3)``.

    Returns ``(ids (K, M) int, uv (K, M, 2) noisy undistorted pixels, uv_clean, mask (K, M))``:
    per frame the visible landmarks (depth in ``[min_depth, max_depth]``, pixel at least
    ``margin_px`` inside the image, noise-free pixel used for the test), at most ``M`` of
    them by decreasing ``priority``; empty slots hold id −1 and pixel 0 (never NaN).  Frames
    with ``valid = False`` see nothing.
    """
    K, M = len(p), max_features
    ids = np.full((K, M), -1, dtype=np.int64)
    uv = np.zeros((K, M, 2))
    mask = np.zeros((K, M), dtype=bool)
    R = C @ R_cb
    c = p + np.einsum("kij,j->ki", C, lever_arm)
    for k in range(K):
        if valid is not None and not valid[k]:
            continue
        Xc = (landmarks - c[k]) @ R[k]
        d = Xc[:, 2]
        ok = (d > min_depth) & (d < max_depth)
        idx = np.nonzero(ok)[0]
        u = camera.fx * Xc[idx, 0] / d[idx] + camera.skew * Xc[idx, 1] / d[idx] + camera.cx
        v = camera.fy * Xc[idx, 1] / d[idx] + camera.cy
        inside = (u >= margin_px) & (u < camera.width - margin_px) & (v >= margin_px) & (v < camera.height - margin_px)
        idx, u, v = idx[inside], u[inside], v[inside]
        order = np.argsort(-priority[idx], kind="stable")[:M]
        n = len(order)
        ids[k, :n] = idx[order]
        uv[k, :n, 0], uv[k, :n, 1] = u[order], v[order]
        mask[k, :n] = True
    clean = uv.copy()
    if rng is not None and pixel_sigma > 0:
        uv = np.where(mask[..., None], uv + pixel_sigma * rng.standard_normal(uv.shape), 0.0)
    return ids, uv, clean, mask


# ---- schedule ----------------------------------------------------------------------------


@dataclass
class ScheduleInfo:
    """What :func:`build_schedule` found: counts per keyframe and what it left out."""

    seq_count: np.ndarray  # (K,) matched features of the sequential triplet ending at k
    loop_count: np.ndarray  # (K,)
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> number of triplets


def build_schedule(
    K: int, M: int, triplet: Callable[[int, int, int], np.ndarray], *, min_triplets: int = 8,
    centres: np.ndarray | None = None, min_baseline: float = 0.0,
    loop: Callable[[int], tuple[int, int] | None] | None = None, blackout: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], ScheduleInfo]:  # fmt: skip
    """Static-shape triplet schedule (NumPy arrays of the :class:`~jaxnav.types.FilterSchedule`
    fields, plus :class:`ScheduleInfo`).

    Args:
        K, M: keyframes and feature slots.
        triplet: ``triplet(i1, i2, k) -> uv (n, 3, 2)`` the matched pixels of three keyframes.
        min_triplets: fewer matches: the update is not scheduled (``do_* = False``).
        centres: ``(K, 3)`` true camera centres, for the ``min_baseline`` test (m): both
            ``|c₂ − c₁|`` and ``|c₃ − c₂|`` must reach it, for sequential and loop triplets alike
            (a loop pair taken while the vehicle hovers is as degenerate as a sequential one).
        loop: ``loop(k) -> (i1, i2)`` or ``None``: the loop pair for keyframe ``k``.
        blackout: ``(K,)`` bool, keyframes without features (every triplet using one has none).
    """
    do_seq = np.zeros(K, bool)
    seq_idx = np.zeros((K, 2), np.int32)
    seq_uv = np.zeros((K, M, 3, 2))
    seq_mask = np.zeros((K, M), bool)
    do_loop = np.zeros(K, bool)
    loop_idx = np.zeros((K, 2), np.int32)
    loop_uv = np.zeros((K, M, 3, 2))
    loop_mask = np.zeros((K, M), bool)
    info = ScheduleInfo(np.zeros(K, np.int64), np.zeros(K, np.int64))
    skipped = info.skipped

    def fill(i1: int, i2: int, k: int) -> tuple[np.ndarray, int]:
        if blackout is not None and (blackout[i1] or blackout[i2] or blackout[k]):
            return np.zeros((0, 3, 2)), 0
        uv = np.asarray(triplet(i1, i2, k), dtype=np.float64).reshape(-1, 3, 2)[:M]
        return uv, len(uv)

    for k in range(2, K):
        seq_idx[k] = (k - 2, k - 1)
        uv, n = fill(k - 2, k - 1, k)
        info.seq_count[k] = n
        if n < min_triplets:
            skipped["sequential: too few features"] = skipped.get("sequential: too few features", 0) + 1
            continue
        if centres is not None and min_baseline > 0:
            b12 = np.linalg.norm(centres[k - 1] - centres[k - 2])
            b23 = np.linalg.norm(centres[k] - centres[k - 1])
            if min(b12, b23) < min_baseline:
                skipped["sequential: baseline too short"] = skipped.get("sequential: baseline too short", 0) + 1
                continue
        do_seq[k] = True
        seq_uv[k, :n], seq_mask[k, :n] = uv, True
    if loop is not None:
        for k in range(2, K):
            pair = loop(k)
            if pair is None:
                continue
            i1, i2 = pair
            uv, n = fill(i1, i2, k)
            info.loop_count[k] = n
            loop_idx[k] = (i1, i2)
            if n < min_triplets:
                skipped["loop: too few features"] = skipped.get("loop: too few features", 0) + 1
                continue
            if centres is not None and min_baseline > 0:  # the sequential rule: a pair of anchors
                # taken while the vehicle hovers (MH_04's slow start: 0.000 m) is a degenerate triplet
                b12 = np.linalg.norm(centres[i2] - centres[i1])
                b23 = np.linalg.norm(centres[k] - centres[i2])
                if min(b12, b23) < min_baseline:
                    skipped["loop: baseline too short"] = skipped.get("loop: baseline too short", 0) + 1
                    continue
            do_loop[k] = True
            loop_uv[k, :n], loop_mask[k, :n] = uv, True
    arrays = {"do_seq": do_seq, "seq_idx": seq_idx, "seq_uv": seq_uv, "seq_mask": seq_mask,
              "do_loop": do_loop, "loop_idx": loop_idx, "loop_uv": loop_uv, "loop_mask": loop_mask}  # fmt: skip
    return arrays, info


def to_filter_schedule(arrays: dict[str, np.ndarray]) -> FilterSchedule:
    """:class:`~jaxnav.types.FilterSchedule` (device arrays, one ``device_put``) from
    :func:`build_schedule`'s arrays."""
    import jax

    from jaxnav.types import FilterSchedule

    return FilterSchedule(**jax.device_put({k: np.asarray(v) for k, v in arrays.items()}))


def id_loop_finder(
    kf_ids: np.ndarray, kf_t: np.ndarray, *, min_age: float = 10.0, interval: float = 2.0, min_common: int = 8,
    centres: np.ndarray | None = None,
) -> Callable[[int], tuple[int, int] | None]:  # fmt: skip
    """Loop pairs by landmark id (simulation's revisit detection, MATH.md §10): for keyframe
    ``k``, the consecutive pairs ``(i, i+1)`` with ``t_k − t_{i+1} ≥ min_age`` that share at
    least ``min_common`` ids with ``k``; at most one loop every ``interval`` s.  Among the pairs
    with at least half the best count, the one farthest from keyframe ``k``'s camera centre
    (``centres (K, 3)``, when given) is taken, as in :func:`jaxnav.sim.world._schedule`: a
    third view nearly on top of the first two makes a near-degenerate triplet.  Call it with
    increasing ``k`` (it keeps the time of the last loop)."""
    K = len(kf_t)
    sets = [set(int(i) for i in row if i >= 0) for row in kf_ids]
    state = {"last": -math.inf}

    def find(k: int) -> tuple[int, int] | None:
        if kf_t[k] - state["last"] < interval - 1e-9 or not sets[k]:
            return None
        cand = []
        for i in range(K - 1):
            if kf_t[k] - kf_t[i + 1] < min_age:
                break
            n = len(sets[i] & sets[i + 1] & sets[k])
            if n >= min_common:
                cand.append((i, n))
        if not cand:
            return None
        best = max(n for _, n in cand)
        ok = [i for i, n in cand if n >= 0.5 * best]
        if centres is not None:
            d = np.linalg.norm(centres[:-1] - centres[k], axis=1)
            dist = [min(d[i], d[i + 1]) for i in ok]
            i = ok[int(np.argmax(dist))]
        else:
            i = max(cand, key=lambda c: c[1])[0]
        state["last"] = float(kf_t[k])
        return (i, i + 1)

    return find


# ---- all together --------------------------------------------------------------------------


@dataclass
class AlongTrack:
    """Synthetic observations along a real trajectory (see :func:`synthetic_along`).

    Attributes:
        kf_t: ``(K,)`` keyframe times, s (dataset clock).
        truth: ground truth at the keyframes (:class:`TruthAt`).
        landmarks: ``(L, 3)`` in n.
        camera, R_cb, lever_arm: the camera used (undistorted pinhole; ``C_c^b``; ``ℓ^b`` m).
        kf_ids, kf_uv, kf_mask: ``(K, M)`` / ``(K, M, 2)`` / ``(K, M)`` keyframe observations
            (noisy pixels).
        schedule: the filter's :class:`~jaxnav.types.FilterSchedule`.
        info: :class:`ScheduleInfo`.
        layout: ``"ground"`` or ``"room"``.
    """

    kf_t: np.ndarray
    truth: TruthAt
    landmarks: np.ndarray
    camera: PinholeCamera
    R_cb: np.ndarray
    lever_arm: np.ndarray
    kf_ids: np.ndarray
    kf_uv: np.ndarray
    kf_mask: np.ndarray
    schedule: FilterSchedule
    info: ScheduleInfo
    layout: str


def synthetic_along(
    truth: GroundTruth, kf_t: np.ndarray, camera: PinholeCamera, R_cb: np.ndarray, lever_arm: np.ndarray, *,
    layout: str = "ground", max_features: int = 48, pixel_sigma: float = 1.0, seed: int = 0,
    min_triplets: int = 8, min_baseline: float = 0.02, updates: str = "sequential", loop_min_age: float = 10.0,
    loop_interval: float = 2.0, blackout: np.ndarray | None = None, density: float | None = None,
    ground_z: float = 0.0, max_gap: float = 0.1, max_depth: float = 20.0,
) -> AlongTrack:  # fmt: skip
    """Landmarks, keyframe observations and the triplet schedule along a real trajectory.

    Args:
        truth: the dataset's ground truth (n frame, z up).
        kf_t: keyframe times (a subset of the camera times), s.
        camera, R_cb, lever_arm: intrinsics (undistorted pinhole), ``C_c^b``, ``ℓ^b`` (m).
        layout: ``"ground"`` (downward camera; points on the floor ``z = ground_z``) or
            ``"room"`` (forward camera; points on the faces of a box room).
        max_features: ``M``, slots per keyframe and per triplet.
        pixel_sigma: image noise, px (1σ per coordinate, one draw per image).
        seed: landmarks, priorities and pixel noise.
        min_triplets, min_baseline: see :func:`build_schedule`.
        updates: ``"sequential"`` or ``"both"`` (sequential plus loop triplets).
        blackout: ``(K,)`` bool keyframes without features (a fault injection).
        density: landmarks per m² (default 20 on the ground, 3 on room faces).
    """
    if layout not in ("ground", "room"):
        raise ValueError(f"layout must be 'ground' or 'room', got {layout!r}")
    if updates not in ("sequential", "both"):
        raise ValueError(f"updates must be 'sequential' or 'both', got {updates!r}")
    kf_t = np.asarray(kf_t, dtype=np.float64)
    K, M = len(kf_t), max_features
    rng = np.random.default_rng(seed)
    at = interpolate_truth(truth, kf_t, max_gap=max_gap)
    # landmarks around the truth over the keyframe window (not the whole recording)
    tg = np.asarray(truth.t)
    sel = (tg >= kf_t[0] - 1.0) & (tg <= kf_t[-1] + 1.0)
    track = np.asarray(truth.p)[sel] if sel.sum() >= 2 else at.p
    if layout == "ground":
        lm = ground_landmarks(track, rng, ground_z=ground_z, density=20.0 if density is None else density,
                              band=_ground_band(camera, track, ground_z))  # fmt: skip
    else:
        lm = room_landmarks(track, rng, density=3.0 if density is None else density)
    priority = rng.random(len(lm))
    ids, uv, _, mask = observe_keyframes(camera, R_cb, lever_arm, at.p, at.C, lm, priority, M, rng=rng,
                                         pixel_sigma=pixel_sigma, valid=at.valid, max_depth=max_depth)  # fmt: skip
    centres = at.p + np.einsum("kij,j->ki", at.C, lever_arm)

    def triplet(i1: int, i2: int, k: int) -> np.ndarray:
        slots, m = match_slots(ids[i1], ids[i2], ids[k])
        s = slots[m]
        return np.stack([uv[i1, s[:, 0]], uv[i2, s[:, 1]], uv[k, s[:, 2]]], axis=1)

    loop = None
    if updates == "both":
        loop = id_loop_finder(np.where(mask, ids, -1), kf_t, min_age=loop_min_age, interval=loop_interval,
                              min_common=min_triplets, centres=centres)  # fmt: skip
    arrays, info = build_schedule(K, M, triplet, min_triplets=min_triplets, centres=centres,
                                  min_baseline=min_baseline, loop=loop, blackout=blackout)  # fmt: skip
    if blackout is not None:
        mask = mask & ~np.asarray(blackout)[:, None]
    return AlongTrack(kf_t, at, lm, camera, np.asarray(R_cb), np.asarray(lever_arm), ids, uv, mask,
                      to_filter_schedule(arrays), info, layout)  # fmt: skip


def _ground_band(camera: PinholeCamera, track: np.ndarray, ground_z: float) -> float:
    """Half-width of the landmark band: the camera footprint's half-diagonal at the highest
    point of the track, plus 0.5 m (tilts)."""
    h = max(float(np.max(track[:, 2]) - ground_z), 0.2)
    return h * 0.5 * math.hypot(camera.width, camera.height) / min(camera.fx, camera.fy) + 0.5


__all__ = [
    "AlongTrack",
    "ScheduleInfo",
    "build_schedule",
    "downward_R_cb",
    "ground_landmarks",
    "id_loop_finder",
    "observe_keyframes",
    "room_landmarks",
    "synthetic_along",
    "to_filter_schedule",
]
