"""The image front end as one object: frames in, triplets out, cached on disk.

Example::

    seq = read_euroc_asl(folder)                          # jaxnav.datasets: a reader
    frames = sequence_frames(seq)                         # jaxnav.episodes.features
    camera = seq.camera
    fe = FrontEnd(FrontEndConfig(), camera, dataset="euroc_V1_01_easy_micro")
    tri = fe.triplets(frames[0], frames[5], frames[10])   # uv (M, 3, 2) undistorted pixels
    uv, mask = tri.padded(100)                            # static shape for the filter

Two trackers (``FrontEndConfig.tracker``): ``"descriptor"`` (SIFT/ICIMGP, ratio test, RANSAC
per pair, chaining through view 2) and ``"klt"`` (corners of view 2 tracked to views 1 and 3,
:mod:`jaxnav.vision.klt`).  :meth:`FrontEnd.triplets_padded` fills the filter's ``m_max``
slots by spatial bucketing (:func:`jaxnav.vision.triplets.spread_order`, grid
``FrontEndConfig.select_grid`` over view 2).

Caches: per-frame features (keypoints and descriptors: a frame shared by consecutive
triplets is processed once) and per-triplet results, on disk (:mod:`jaxnav.vision.cache`; a
second run reads them and touches no image at all) and in memory; in memory only, the last
few frames' grey images and the last pair matches (the pair shared by consecutive triplets
is matched once).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.vision import features as _features
from jaxnav.vision import klt as _klt
from jaxnav.vision.cache import DiskCache, array_fingerprint, cache_key, file_fingerprint
from jaxnav.vision.features import (
    Features,
    FrontEndConfig,
    NoMatchesError,
    PairMatch,
    geometric_inliers,
    match_features,
    undistort_pixels,
)
from jaxnav.vision.triplets import Triplets, chain_triplets, empty_triplets

#: Frames whose grey image stays in memory (a sequential run needs three).
_RECENT_FRAMES = 6


@dataclass(frozen=True, eq=False)
class Frame:
    """One image: an id plus a file (``path``) or an in-memory grey array (``image``).

    Attributes:
        frame_id: unique name within the dataset (EuRoC: the ns timestamp of the file name).
        path: image file (read as 8-bit grey).
        image: ``(H, W)`` uint8 image (takes precedence over ``path``).
        time: acquisition time in s, if known (informational).
    """

    frame_id: str
    path: Path | None = None
    image: np.ndarray | None = field(default=None, repr=False)
    time: float | None = None

    def load(self) -> np.ndarray:
        """The 8-bit grey image ``(H, W)``."""
        if self.image is not None:
            return _features.to_gray_u8(self.image)
        if self.path is None:
            raise ValueError(f"frame {self.frame_id!r} has neither an image nor a path")
        img = cv2.imread(str(self.path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"frame {self.frame_id!r}: cannot read image {self.path}")
        return img

    def fingerprint(self, mode: str = "stat") -> dict[str, Any]:
        """Cache fingerprint: of the array's content, or of the file (``mode`` ``stat``/``content``)."""
        if self.image is not None:
            return array_fingerprint(self.image)
        if self.path is None:
            raise ValueError(f"frame {self.frame_id!r} has neither an image nor a path")
        return file_fingerprint(self.path, mode)


def _camera_key(camera: PinholeCamera | None) -> dict[str, Any] | None:
    if camera is None:
        return None
    return {
        "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "skew": camera.skew,
        "width": camera.width, "height": camera.height, "distortion": list(camera.distortion),
    }  # fmt: skip


class FrontEnd:
    """Triplets of three frames, with a disk cache: SIFT/ICIMGP + ratio test + RANSAC +
    chaining (``config.tracker == "descriptor"``) or KLT from the middle view + RANSAC
    (``"klt"``, :mod:`jaxnav.vision.klt`).

    Args:
        config: front-end parameters.
        camera: calibration (intrinsics and radtan distortion of the raw images); ``None``
            for uncalibrated images (fundamental-matrix RANSAC on raw pixels).
        dataset: dataset name, part of every cache key and the cache sub-folder.
        cache_dir: cache folder (default :func:`~jaxnav.vision.cache.default_cache_dir`).
        use_cache: ``False`` keeps results in memory only.
        fingerprint: how image files are fingerprinted: ``"stat"`` (size + mtime, default)
            or ``"content"`` (SHA-256 of the bytes).

    Attributes:
        detector_calls: number of images run through the detector by this object.
        cache: the :class:`~jaxnav.vision.cache.DiskCache` (``None`` when disabled).
        images_loaded: number of image reads (a frame used by several triplets is read once
            while it is among the last few frames used).
    """

    def __init__(
        self,
        config: FrontEndConfig | None = None,
        camera: PinholeCamera | None = None,
        *,
        dataset: str = "unnamed",
        cache_dir: str | Path | None = None,
        use_cache: bool = True,
        fingerprint: str = "stat",
    ) -> None:
        self.config = config or FrontEndConfig()
        self.camera = camera
        self.dataset = dataset
        self.cache = DiskCache(cache_dir) if use_cache else None
        self.fingerprint_mode = fingerprint
        self.detector_calls = 0
        self.images_loaded = 0
        self._features: dict[str, Features] = {}
        self._matches: dict[tuple[str, str], PairMatch] = {}
        self._recent: dict[str, tuple[Frame, np.ndarray]] = {}
        self.model = self.config.model(camera)

    # -- keys ---------------------------------------------------------------------------

    def _frame_key(self, frame: Frame) -> dict[str, Any]:
        return {"id": frame.frame_id, "fingerprint": frame.fingerprint(self.fingerprint_mode)}

    def features_key(self, frame: Frame) -> str:
        """Cache key of a frame's features."""
        return cache_key({
            "kind": "features", "dataset": self.dataset, "frame": self._frame_key(frame),
            "config": self.config.detection_key(), "camera": _camera_key(self.camera),
        })  # fmt: skip

    def triplets_key(self, frames: tuple[Frame, Frame, Frame]) -> str:
        """Cache key of the triplets of three frames."""
        return cache_key({
            "kind": "triplets", "dataset": self.dataset, "frames": [self._frame_key(f) for f in frames],
            "config": self.config.key(), "camera": _camera_key(self.camera),
        })  # fmt: skip

    # -- work ---------------------------------------------------------------------------

    def features(self, frame: Frame) -> Features:
        """Keypoints and descriptors of ``frame`` (memory, then disk cache, then the detector)."""
        key = self.features_key(frame)
        if key in self._features:
            return self._features[key]
        feats: Features | None = None
        if self.cache is not None:
            arrays = self.cache.load(self.dataset, "features", key)
            if arrays is not None:
                feats = Features.from_arrays(arrays)
        if feats is None:
            self.detector_calls += 1
            feats = _features.detect_and_describe(self._gray(frame), self.config, self.camera)
            if self.cache is not None:
                meta = {"frame_id": frame.frame_id, "config": self.config.detection_key()}
                self.cache.store(self.dataset, "features", key, feats.to_arrays(), meta)
        self._features[key] = feats
        return feats

    def _gray(self, frame: Frame) -> np.ndarray:
        """The frame's grey image, kept in memory while it is among the last frames used."""
        key = frame.frame_id
        hit = self._recent.pop(key, None)
        if hit is None or hit[0] is not frame:  # another Frame with the same id is another image
            self.images_loaded += 1
            hit = (frame, frame.load())
        self._recent[key] = hit
        while len(self._recent) > _RECENT_FRAMES:
            self._recent.pop(next(iter(self._recent)))
        return hit[1]

    def match(self, frame_a: Frame, frame_b: Frame) -> PairMatch:
        """Ratio test + RANSAC (+ relative pose) between two frames (kept in memory, so the
        pair shared by consecutive triplets is matched once; not disk-cached)."""
        key = (self.features_key(frame_a), self.features_key(frame_b))
        m = self._matches.get(key)
        if m is None:
            m = match_features(self.features(frame_a), self.features(frame_b), self.config, self.camera)
            if len(self._matches) >= 2 * _RECENT_FRAMES:
                self._matches.pop(next(iter(self._matches)))
            self._matches[key] = m
        return m

    def _klt_triplets(self, frames: tuple[Frame, Frame, Frame], ids: tuple[str, str, str]) -> Triplets:
        """KLT triplets (:mod:`jaxnav.vision.klt`): corners of view 2 tracked to views 1, 3."""
        p = self.config.klt
        calibrated = self.camera is not None
        self.detector_calls += 1
        corners = _klt.detect_corners(self._gray(frames[1]), p)
        info = {"corners_2": len(corners), "tracked_23": 0, "tracked_21": 0, "tracked": 0, "inliers": 0}
        if len(corners) == 0:
            return empty_triplets(ids, f"frame {ids[1]!r}: no corners detected", info, calibrated)
        g2 = self._gray(frames[1])
        p3, ok3, fb3 = _klt.track_fb(g2, self._gray(frames[2]), corners, p)
        i3 = np.nonzero(ok3)[0]  # only the corners that reached view 3 are tracked to view 1
        p1, ok1, fb1 = _klt.track_fb(g2, self._gray(frames[0]), corners[i3], p)
        idx = i3[ok1]
        info.update(tracked_23=int(ok3.sum()), tracked_21=int(ok1.sum()), tracked=len(idx))
        fb = fb3[idx] + fb1[ok1]
        pix = np.stack([p1[ok1], corners[idx], p3[idx]], axis=1).astype(np.float64)  # (M, 3, 2)
        if self.camera is not None:
            xn, uv = undistort_pixels(pix.reshape(-1, 2), self.camera)
            xn, uv = xn.reshape(-1, 3, 2), uv.reshape(-1, 3, 2)
        else:
            xn, uv = None, pix
        geo = xn if xn is not None and self.model == "essential" else uv
        keep = np.ones(len(idx), bool)
        for a, b in ((1, 0), (1, 2), (0, 2)):
            inl, M = geometric_inliers(geo[keep, a], geo[keep, b], self.config, self.model, self.camera)
            if M is None:
                reason = f"{int(keep.sum())} KLT tracks through views {ids}: RANSAC {a + 1}-{b + 1} failed"
                return empty_triplets(ids, reason, info, calibrated)
            keep[np.nonzero(keep)[0][~inl]] = False
        info["inliers"] = int(keep.sum())
        if not keep.any():
            return empty_triplets(ids, "no KLT track passed the RANSAC checks", info, calibrated)
        sel = idx[keep]
        kidx = np.full((len(sel), 3), -1, np.int64)
        kidx[:, 1] = sel
        return Triplets(
            frame_ids=ids, uv=uv[keep], normalized=None if xn is None else xn[keep], keypoint_idx=kidx,
            score=fb[keep].astype(np.float32), info=info,
        )  # fmt: skip

    def triplets(self, frame_1: Frame, frame_2: Frame, frame_3: Frame, *, strict: bool = True) -> Triplets:
        """Triplets of views 1, 2, 3 (order ``t1 < t2 < t3``), from the cache when possible.

        Args:
            frame_1, frame_2, frame_3: the three frames.
            strict: raise :class:`~jaxnav.vision.features.NoMatchesError` (naming the frames
                and the reason) when there is no triplet; ``False`` returns an empty result
                (``count == 0``; its ``padded`` mask is all False).
        """
        frames = (frame_1, frame_2, frame_3)
        ids = (frame_1.frame_id, frame_2.frame_id, frame_3.frame_id)
        key = self.triplets_key(frames)
        tri: Triplets | None = None
        if self.cache is not None:
            arrays = self.cache.load(self.dataset, "triplets", key)
            if arrays is not None:
                tri = Triplets.from_arrays(arrays)
        if tri is None:
            if self.config.tracker == "klt":
                tri = self._klt_triplets(frames, ids)
            else:
                f = (self.features(frame_1), self.features(frame_2), self.features(frame_3))
                m12, m23 = self.match(frame_1, frame_2), self.match(frame_2, frame_3)
                tri = chain_triplets(f, m12, m23, self.config, self.camera, ids)
            if self.cache is not None:
                self.cache.store(self.dataset, "triplets", key, tri.to_arrays(), {"frames": ids, "info": tri.info})
        if strict and tri.count == 0:
            raise NoMatchesError(ids, tri.reason or "no triplets")
        return tri

    def triplets_padded(
        self, frame_1: Frame, frame_2: Frame, frame_3: Frame, m_max: int
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """``(uv (m_max, 3, 2) undistorted pixels, mask (m_max,), count)``; never raises for
        a lack of matches (the mask is then all False)."""
        tri = self.triplets(frame_1, frame_2, frame_3, strict=False)
        size = None if self.camera is None else (self.camera.width, self.camera.height)
        if size is None and tri.count:
            size = (int(np.ceil(tri.uv[:, 1, 0].max())) + 1, int(np.ceil(tri.uv[:, 1, 1].max())) + 1)
        uv, mask = tri.padded(m_max, image_size=size, grid=self.config.select_grid)
        return uv, mask, tri.count
