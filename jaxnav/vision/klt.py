"""KLT triplets: corners in the middle view, pyramidal Lucas-Kanade to views 1 and 3.

The tracker of :class:`jaxnav.vision.FrontEnd` when ``FrontEndConfig.tracker == "klt"``
(the default of ``jaxnav run --features images``).  For three keyframes ``t1 < t2 < t3``:

1. Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) in view 2, refined to sub-pixel
   (``cv2.cornerSubPix``), spread by a minimum distance and a per-cell cap on a grid over
   the image (:func:`detect_corners`).  Detecting in the middle view makes each track one
   hop long (2 → 1 and 2 → 3, each ``t3 − t2`` or ``t2 − t1`` apart) instead of two.
2. Pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``, Bouguet 2001) from view 2 to
   views 1 and 3, each with a **forward-backward check** (Kalal et al. 2010): the point is
   tracked back to view 2 and kept when it lands within ``fb_threshold_px`` of where it
   started.  (OpenCV's Python binding takes images, not the pyramids of
   ``cv2.buildOpticalFlowPyramid``, so each call builds its own pyramids.)
3. Undistortion of all three positions (:func:`~jaxnav.vision.features.undistort_pixels`)
   and the same RANSAC check as the descriptor path on pairs 2↔1, 2↔3 and 1↔3 (essential
   matrix with a camera, fundamental matrix without); outliers of any pair are dropped.

The score of a triplet (lower is better, used to choose among triplets for the filter's
slots) is the sum of the two forward-backward errors in pixels.

No descriptor is computed, so a KLT triplet cannot be re-found after the camera leaves and
comes back: loop triplets (``--updates both``) need the descriptor path.  Pixel conventions
are those of :mod:`jaxnav.vision.features` (``(u, v)``, the centre of the top-left pixel at
``(0, 0)``; ``cv2.calcOpticalFlowPyrLK`` uses the same).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from jaxnav.vision.grid import grid_cells, rank_in_cell


@dataclass(frozen=True)
class KLTParams:
    """Parameters of the KLT tracker (all of them enter the front end's cache key).

    Attributes:
        max_corners: corners detected in the middle view (Shi-Tomasi, best first).
        quality_level: ``goodFeaturesToTrack``'s relative threshold on the minimum eigenvalue.
        min_distance_px: minimum distance between two corners.
        block_size: corner detector window (px).
        grid: ``(columns, rows)`` of the detection grid; each cell keeps at most
            ``ceil(max_corners / (columns · rows))`` corners, so that textured parts of the
            image do not take every corner.
        win_size: Lucas-Kanade window (px, odd).
        max_level: pyramid levels above the full image (3: motions up to about 8× the
            window's reach).
        fb_threshold_px: forward-backward error above which a track is dropped (px).
        subpix_win: half-size of the ``cornerSubPix`` window (px; 0 skips the refinement).
    """

    max_corners: int = 600
    quality_level: float = 0.01
    min_distance_px: float = 10.0
    block_size: int = 5
    grid: tuple[int, int] = (8, 5)
    win_size: int = 15
    max_level: int = 3
    fb_threshold_px: float = 0.5
    subpix_win: int = 3

    def __post_init__(self) -> None:
        if self.max_corners < 1 or self.win_size < 3 or self.win_size % 2 == 0:
            raise ValueError("KLTParams: max_corners must be >= 1 and win_size an odd number >= 3")
        if self.fb_threshold_px <= 0 or self.min_distance_px < 0 or self.max_level < 0:
            raise ValueError("KLTParams: fb_threshold_px must be > 0, min_distance_px and max_level >= 0")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ValueError(f"KLTParams: grid must be (columns, rows) >= 1, got {self.grid}")


#: Lucas-Kanade stopping rule (iterations, ε in px), OpenCV's usual one.
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def detect_corners(gray: np.ndarray, params: KLTParams) -> np.ndarray:
    """Shi-Tomasi corners of an 8-bit grey image, capped per grid cell: ``(N, 2)`` float32
    pixels ``(u, v)``, strongest first within the detector's order."""
    h, w = gray.shape
    pts = cv2.goodFeaturesToTrack(
        gray, maxCorners=2 * params.max_corners, qualityLevel=params.quality_level,
        minDistance=params.min_distance_px, blockSize=params.block_size,
    )  # fmt: skip
    if pts is None:
        return np.zeros((0, 2), np.float32)
    pts = pts.reshape(-1, 2).astype(np.float32)
    cap = -(-params.max_corners // (params.grid[0] * params.grid[1]))
    # rank of each corner within its cell, in the detector's (strongest-first) order
    rank = rank_in_cell(grid_cells(pts, (w, h), params.grid))
    pts = pts[rank < cap][: params.max_corners]
    if params.subpix_win > 0 and len(pts):
        win = (params.subpix_win, params.subpix_win)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)
        pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2).copy(), win, (-1, -1), crit).reshape(-1, 2)
    return np.ascontiguousarray(pts, np.float32)


def track_fb(
    img_a: np.ndarray, img_b: np.ndarray, pts_a: np.ndarray, params: KLTParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track ``pts_a (N, 2)`` from 8-bit grey image a to image b with a forward-backward check.

    Returns:
        ``(pts_b (N, 2) float32, ok (N,) bool, fb_error (N,) float32 px)``: ``ok`` when both
        directions converged, the point stays inside image b and the backward track returns
        within ``params.fb_threshold_px`` of ``pts_a`` (``fb_error`` is ``inf`` where the
        forward track failed).
    """
    n = len(pts_a)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, np.float32)
    win = (params.win_size, params.win_size)
    p0 = np.ascontiguousarray(pts_a, np.float32).reshape(-1, 1, 2)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(
        img_a, img_b, p0, None, winSize=win, maxLevel=params.max_level, criteria=LK_CRITERIA
    )
    pb = p1.reshape(-1, 2)
    h, w = img_b.shape[:2]
    inside = (pb[:, 0] >= 0) & (pb[:, 0] <= w - 1) & (pb[:, 1] >= 0) & (pb[:, 1] <= h - 1)
    fwd = np.nonzero(st1.ravel().astype(bool) & inside)[0]  # only these are tracked back
    fb = np.full(n, np.inf, np.float32)
    ok = np.zeros(n, bool)
    if len(fwd):
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(
            img_b, img_a, p1[fwd], None, winSize=win, maxLevel=params.max_level, criteria=LK_CRITERIA
        )
        fb[fwd] = np.linalg.norm((p0r - p0[fwd]).reshape(-1, 2), axis=1)
        ok[fwd] = st2.ravel().astype(bool) & (fb[fwd] < params.fb_threshold_px)
    return pb.astype(np.float32), ok, fb


__all__ = ["LK_CRITERIA", "KLTParams", "detect_corners", "track_fb"]
