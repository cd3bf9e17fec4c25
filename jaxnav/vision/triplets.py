"""Point triplets across three images by chaining pairwise matches (MATH.md O14).

A triplet is one scene point seen in views 1, 2, 3 (times ``t1 < t2 < t3``, the filter's
order).  Chaining: take the RANSAC inliers of pair 1↔2 and of pair 2↔3 and join them on the
view-2 keypoint.  SIFT emits several keypoints at one location when a point has several
dominant orientations; the join is made on the view-2 *location* (exact ``pt``), so a match
1→2 found through one orientation and 2→3 through another still chain.  A view-2 location
matched by two different view-1 (or view-3) locations is ambiguous and dropped.  Optionally
(``FrontEndConfig.verify_13``) the chained 1↔3 pairs go through the same RANSAC and its
outliers are dropped; with fewer chained points than the model needs, verification cannot run
and the chained triplets are kept (each already passed two RANSAC checks).

Indelman's front end instead matches the view-1 features of the 1-2 pairs against the view-3
features of the 2-3 pairs; chaining through view 2 needs no third descriptor search.

Output coordinates: ``uv (M, 3, 2)`` **undistorted pinhole pixels** ``(u, v)`` (what
``jaxnav.filter`` takes, with the intrinsics ``fx, fy, cx, cy`` of the calibration) and, for a
calibrated camera, ``normalized (M, 3, 2)`` (``x̄ = K⁻¹ (u, v, 1)``, what
:func:`jaxnav.constraints.trifocal_residual` takes).  For the static-shape filter,
:func:`pad_triplets` gives ``(M_max, 3, 2)`` plus a boolean mask (padding rows are zeros, not
NaN).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.vision.features import Features, FrontEndConfig, PairMatch, geometric_inliers
from jaxnav.vision.grid import grid_cells, rank_in_cell


@dataclass(frozen=True, eq=False)
class Triplets:
    """Matched points across three frames (``M`` triplets).

    Attributes:
        frame_ids: ids of views 1, 2, 3.
        uv: ``(M, 3, 2)`` float64 undistorted pinhole pixels (feature, view, (u, v)).
        normalized: ``(M, 3, 2)`` float64 normalized coordinates, or ``None`` (no camera).
        keypoint_idx: ``(M, 3)`` int64 keypoint index of each triplet in each view's
            :class:`~jaxnav.vision.features.Features`.
        score: ``(M,)`` float32 sum of the 1↔2 and 2↔3 descriptor distances (lower is better).
        info: counts along the way: ``putative_12``, ``inliers_12``, ``putative_23``,
            ``inliers_23``, ``chained``, ``verified`` (``-1`` when verification did not run),
            ``keypoints_1..3``.
        reason: why there are no triplets (empty when ``M > 0``).
    """

    frame_ids: tuple[str, str, str]
    uv: np.ndarray
    normalized: np.ndarray | None
    keypoint_idx: np.ndarray
    score: np.ndarray
    info: dict[str, int] = field(default_factory=dict)
    reason: str = ""

    @property
    def count(self) -> int:
        """Number of triplets ``M``."""
        return int(self.uv.shape[0])

    def padded(
        self, m_max: int, image_size: tuple[int, int] | None = None, grid: tuple[int, int] = (12, 8)
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(uv (m_max, 3, 2), mask (m_max,))``; see :func:`pad_triplets`.  With
        ``image_size = (width, height)`` the kept triplets are spread over a ``grid`` of
        cells on view 2 (:func:`spread_order`)."""
        spread = None if image_size is None else (self.uv[:, 1], image_size, grid)
        return pad_triplets(self.uv, m_max, self.score, spread=spread)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for ``np.savez`` (see :meth:`from_arrays`)."""
        keys = sorted(self.info)
        return {
            "frame_ids": np.array(self.frame_ids), "uv": self.uv,
            "normalized": self.normalized if self.normalized is not None else np.zeros((0, 3, 2)),
            "has_normalized": np.array(self.normalized is not None), "keypoint_idx": self.keypoint_idx,
            "score": self.score, "info_keys": np.array(keys, dtype=str),
            "info_values": np.array([self.info[k] for k in keys], dtype=np.int64), "reason": np.array(self.reason),
        }  # fmt: skip

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> Triplets:
        """Inverse of :meth:`to_arrays`."""
        ids = tuple(str(x) for x in a["frame_ids"])
        return cls(
            frame_ids=(ids[0], ids[1], ids[2]), uv=a["uv"],
            normalized=a["normalized"] if bool(a["has_normalized"]) else None, keypoint_idx=a["keypoint_idx"],
            score=a["score"], info={str(k): int(v) for k, v in zip(a["info_keys"], a["info_values"], strict=True)},
            reason=str(a["reason"]),
        )  # fmt: skip


def empty_triplets(frame_ids: tuple[str, str, str], reason: str, info: dict[str, int] | None = None,
                   calibrated: bool = True) -> Triplets:  # fmt: skip
    """A :class:`Triplets` with ``M = 0`` and the given reason."""
    return Triplets(
        frame_ids=frame_ids, uv=np.zeros((0, 3, 2)), normalized=np.zeros((0, 3, 2)) if calibrated else None,
        keypoint_idx=np.zeros((0, 3), dtype=np.int64), score=np.zeros(0, dtype=np.float32), info=dict(info or {}),
        reason=reason,
    )  # fmt: skip


def _location_ids(pixels: np.ndarray) -> np.ndarray:
    """``(N,)`` int64: the same id for keypoints at exactly the same pixel position."""
    if pixels.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    _, inv = np.unique(pixels, axis=0, return_inverse=True)
    return inv.ravel().astype(np.int64)


def _unambiguous(pairs: np.ndarray) -> np.ndarray:
    """Mask of rows of ``pairs (K, 2)`` (location ids in the two views) whose locations are
    matched one-to-one: a location matched to two different locations of the other view is
    ambiguous and all its rows are dropped."""
    if pairs.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    uniq = np.unique(pairs, axis=0)  # orientation duplicates of the same pair collapse
    keep = np.ones(pairs.shape[0], dtype=bool)
    for col in (0, 1):
        ids, counts = np.unique(uniq[:, col], return_counts=True)
        keep &= ~np.isin(pairs[:, col], ids[counts > 1])
    return keep


def chain_triplets(
    feats: tuple[Features, Features, Features],
    m12: PairMatch,
    m23: PairMatch,
    config: FrontEndConfig,
    camera: PinholeCamera | None = None,
    frame_ids: tuple[str, str, str] = ("1", "2", "3"),
) -> Triplets:
    """Join the inliers of pairs 1↔2 and 2↔3 on the view-2 keypoint location.

    Args:
        feats: features of views 1, 2, 3.
        m12: inlier matches (view 1, view 2); ``m23``: (view 2, view 3).
        config: RANSAC parameters for the optional 1↔3 verification.
        camera: calibration (for normalized output and the essential-matrix check).
        frame_ids: names used in ``reason`` and errors.

    Returns:
        :class:`Triplets`, one per distinct (view-1, view-2, view-3) location triple (for
        SIFT orientation duplicates, the keypoints of the lowest-score match are reported).
    """
    f1, f2, f3 = feats
    info = {
        "keypoints_1": len(f1), "keypoints_2": len(f2), "keypoints_3": len(f3),
        "putative_12": m12.n_putative, "inliers_12": m12.n_inliers,
        "putative_23": m23.n_putative, "inliers_23": m23.n_inliers, "chained": 0, "verified": -1,
    }  # fmt: skip
    calibrated = camera is not None
    for i, f in enumerate(feats):
        if len(f) == 0:
            return empty_triplets(frame_ids, f"frame {frame_ids[i]!r}: no keypoints detected", info, calibrated)
    for name, m, (a, b) in (("1-2", m12, (0, 1)), ("2-3", m23, (1, 2))):
        if m.n_inliers == 0:
            why = f"{m.n_putative} ratio-test matches" + (", RANSAC failed" if m.n_putative else "")
            return empty_triplets(
                frame_ids, f"pair {name} ({frame_ids[a]!r}, {frame_ids[b]!r}): no inlier matches ({why})", info,
                calibrated,
            )  # fmt: skip
    loc = [_location_ids(f.pixels) for f in feats]
    a12 = np.stack([loc[0][m12.idx[:, 0]], loc[1][m12.idx[:, 1]]], axis=1)
    a32 = np.stack([loc[2][m23.idx[:, 1]], loc[1][m23.idx[:, 0]]], axis=1)
    k12 = np.nonzero(_unambiguous(a12))[0]
    k23 = np.nonzero(_unambiguous(a32))[0]
    # join on the view-2 location id
    by_loc2: dict[int, list[int]] = {}
    for j in k23.tolist():
        by_loc2.setdefault(int(a32[j, 1]), []).append(j)
    best: dict[tuple[int, int, int], tuple[float, int, int]] = {}
    for i in k12.tolist():
        for j in by_loc2.get(int(a12[i, 1]), []):
            key = (int(a12[i, 0]), int(a12[i, 1]), int(a32[j, 0]))
            s = float(m12.distance[i]) + float(m23.distance[j])
            if key not in best or s < best[key][0]:
                best[key] = (s, i, j)
    info["chained"] = len(best)
    if not best:
        return empty_triplets(frame_ids, "no view-2 keypoint is matched in both pairs 1-2 and 2-3", info, calibrated)
    rows = sorted(best.values(), key=lambda r: (r[1], r[2]))
    i12 = np.array([r[1] for r in rows], dtype=np.int64)
    i23 = np.array([r[2] for r in rows], dtype=np.int64)
    kidx = np.stack([m12.idx[i12, 0], m12.idx[i12, 1], m23.idx[i23, 1]], axis=1)
    score = np.array([r[0] for r in rows], dtype=np.float32)
    if config.verify_13:
        model = config.model(camera)
        if model == "essential":
            assert f1.normalized is not None and f3.normalized is not None
            pa, pb = f1.normalized[kidx[:, 0]], f3.normalized[kidx[:, 2]]
        else:
            pa, pb = f1.undistorted[kidx[:, 0]], f3.undistorted[kidx[:, 2]]
        inl, M = geometric_inliers(pa, pb, config, model, camera)
        if M is not None:
            kidx, score = kidx[inl], score[inl]
            info["verified"] = int(inl.sum())
        if kidx.shape[0] == 0:
            return empty_triplets(frame_ids, "no chained triplet passed the 1-3 RANSAC check", info, calibrated)
    uv = np.stack([f1.undistorted[kidx[:, 0]], f2.undistorted[kidx[:, 1]], f3.undistorted[kidx[:, 2]]], axis=1)
    normalized = None
    if calibrated:
        assert f1.normalized is not None and f2.normalized is not None and f3.normalized is not None
        normalized = np.stack([f1.normalized[kidx[:, 0]], f2.normalized[kidx[:, 1]], f3.normalized[kidx[:, 2]]], axis=1)
    return Triplets(frame_ids=frame_ids, uv=uv, normalized=normalized, keypoint_idx=kidx, score=score, info=info)


def spread_order(
    points: np.ndarray, score: np.ndarray | None, image_size: tuple[int, int], grid: tuple[int, int] = (12, 8)
) -> np.ndarray:
    """Spatial bucketing (as OpenVINS and VINS-Mono do): the order in which to keep points.

    The image is cut into ``grid = (columns, rows)`` cells; the best-scored point of every
    cell comes first (cells in the order of their best score), then the second best of every
    cell, and so on.  Keeping the first ``n`` of this order spreads the ``n`` points over the
    image instead of letting one textured corner take them all.

    Args:
        points: ``(M, 2)`` pixels ``(u, v)``.  score: ``(M,)``, lower is better (``None``:
            the input order).  image_size: ``(width, height)`` in px.

    Returns:
        ``(M,)`` int64 permutation of ``range(M)``.
    """
    cell = grid_cells(points, image_size, grid)
    m = len(cell)
    s = np.arange(m, dtype=np.float64) if score is None else np.asarray(score, dtype=np.float64)
    by_score = np.argsort(s, kind="stable")
    rank = rank_in_cell(cell[by_score])  # rank within the cell, in score order
    # sort by (rank within cell, score): round r holds the r-th best of every cell
    key = np.lexsort((np.arange(m), rank))
    return by_score[key].astype(np.int64)


def pad_triplets(
    uv: np.ndarray, m_max: int, score: np.ndarray | None = None,
    spread: tuple[np.ndarray, tuple[int, int], tuple[int, int]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Fixed-size triplets for the static-shape filter.

    Args:
        uv: ``(M, 3, 2)`` triplet coordinates (any units).
        m_max: the output size ``M_max``.
        score: ``(M,)`` quality (lower is better); when ``M > M_max`` the ``M_max`` best are
            kept (ties and ``score=None``: the first ones), in their original order.
        spread: ``(points (M, 2), image_size, grid)``: when ``M > M_max``, keep the first
            ``M_max`` of :func:`spread_order` instead of the best ``M_max`` by score.

    Returns:
        ``(uv (M_max, 3, 2) float64, mask (M_max,) bool)``: rows past the valid ones are
        zeros (finite, so the masked filter update never meets a NaN), ``mask`` marks the
        valid rows.  ``M = 0`` gives an all-False mask.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 3, 2)
    m = uv.shape[0]
    if m > m_max:
        if spread is not None:
            order = spread_order(spread[0], score, spread[1], spread[2])
        else:
            order = np.arange(m) if score is None else np.argsort(np.asarray(score), kind="stable")
        uv = uv[np.sort(order[:m_max])]
        m = m_max
    out = np.zeros((m_max, 3, 2))
    out[:m] = uv
    mask = np.zeros(m_max, dtype=bool)
    mask[:m] = True
    return out, mask
