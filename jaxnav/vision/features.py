"""Feature detection, description, matching and two-view geometry (OpenCV).

The front end of MATH.md O14: OpenCV SIFT keypoints, a 128-D descriptor (SIFT's own, or the
ICIMGP reconstruction of :mod:`jaxnav.vision.icimgp`), Lowe's ratio test (optionally with a
mutual/cross check) and a RANSAC geometric check per image pair.

Coordinates (MATH.md §1.1, §1.3):

* **pixels** ``(u, v)``: ``u`` to the right, ``v`` down, the centre of the top-left pixel at
  ``(0, 0)`` (OpenCV's ``KeyPoint.pt`` convention, also that of ``cv2.warpPerspective``).
* **undistorted pixels**: the ideal pinhole pixels ``K x̄`` of the keypoint's undistorted
  normalized coordinates; this is what the filter takes (``jaxnav.filter``: it divides by
  ``fx, fy`` after subtracting ``cx, cy``).
* **normalized** ``x̄ = (x, y)``: ``K⁻¹`` applied after undistortion, i.e. the camera-frame
  direction ``(x, y, 1)`` with ``z_c`` along the optical axis, as used by
  :func:`jaxnav.constraints.trifocal_residual`.

Undistortion uses ``cv2.undistortPoints`` (radial-tangential, EuRoC/Kalibr ``radtan`` =
OpenCV's model with ``k3 = 0``) with a tight stopping rule (100 iterations, ε = 1e-14): the
default of 5 iterations leaves errors of up to about 0.07 px on EuRoC's cam0 (measured).
:func:`jaxnav.camera.undistort_radtan` implements the same inverse in JAX; ``tests/test_camera``
and ``tests/test_vision`` check that the two agree.

Two-view geometry: with a calibrated camera, the essential matrix by RANSAC on normalized
coordinates (``cv2.findEssentialMat``, five-point solver; the threshold in pixels is divided
by the mean focal length) and the relative motion by ``cv2.recoverPose``.  Without a camera,
the fundamental matrix by RANSAC on pixels (``cv2.findFundamentalMat``, as in Indelman's
front end).  Degenerate scenes, which leave the **inliers** right but not the model:

* a plane (a downward camera over flat ground, as on 1LoopDown): ``F`` is not determined by
  the data (any ``F = [e']ₓ H`` fits); the five-point solver still finds an ``E``, but the
  pose is two-fold ambiguous (both physical decompositions of the plane homography fit), and
  ``recoverPose`` returned the wrong twin, about 6° off, on two of three render pairs here;
* no baseline (a static or purely rotating camera): every ``E = [t]ₓ R`` with the right
  ``R`` fits, ``t`` is meaningless and ``recoverPose`` can even return the "twisted pair"
  rotation 180° away (seen on the static EuRoC frames); use :func:`fit_pure_rotation`.

The filter uses the triplets, not these poses.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import cv2
import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.vision.icimgp import ICIMGPParams, describe_icimgp
from jaxnav.vision.klt import KLTParams

Descriptor = Literal["sift", "icimgp"]
Tracker = Literal["descriptor", "klt"]
Geometry = Literal["auto", "essential", "fundamental"]

#: Criteria of ``cv2.undistortPoints`` (iterations, tolerance): see the module docstring.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


class FrontEndError(RuntimeError):
    """Base class of the front end's errors."""


class NoMatchesError(FrontEndError):
    """A frame, a pair of frames or a triplet of frames gave no usable matches.

    Attributes:
        frame_ids: the frames involved (one, two or three ids).
        reason: what was missing (no keypoints, too few ratio-test matches, ...).
    """

    def __init__(self, frame_ids: tuple[str, ...], reason: str) -> None:
        self.frame_ids = tuple(frame_ids)
        self.reason = reason
        super().__init__(f"frames {', '.join(map(repr, self.frame_ids))}: {reason}")


@dataclass(frozen=True)
class FrontEndConfig:
    """Parameters of the image front end (all of them enter the disk-cache key).

    Attributes:
        n_features: keypoints kept per image (SIFT's ``nfeatures``, best by response).
        ratio: Lowe's ratio-test threshold on ``d1 / d2`` (0.8, Lowe 2004).
        cross_check: keep only mutual nearest neighbours (the match from image b back to
            image a must return the same keypoint), in addition to the ratio test.
        ransac_threshold_px: RANSAC inlier threshold in pixels (point-to-epipolar-line
            distance for F; for E the same number divided by the mean focal length).
        confidence: RANSAC confidence (probability of drawing one all-inlier sample).
        ransac_max_iters: upper bound on RANSAC iterations.
        descriptor: ``"sift"`` (OpenCV's SIFT descriptor) or ``"icimgp"`` (the reconstruction
            in :mod:`jaxnav.vision.icimgp`, computed on the same SIFT keypoints).
        geometry: ``"essential"`` (needs a camera), ``"fundamental"`` (pixels), or ``"auto"``
            (essential when a camera is given, else fundamental).
        verify_13: in triplet chaining, also run the pair RANSAC between views 1 and 3 on the
            chained points and drop the outliers.
        contrast_threshold, edge_threshold, sigma, n_octave_layers: OpenCV SIFT detector
            parameters (defaults are Lowe's / OpenCV's).
        precise_upscale: OpenCV's ``enable_precise_upscale`` (OpenCV >= 4.8): upsample the
            first octave so that keypoint positions carry no systematic offset; with
            ``False`` (OpenCV's default) renders with known truth show a bias of about
            0.03 px and more large errors.
        icimgp: ICIMGP parameters (used when ``descriptor == "icimgp"``).
        tracker: ``"descriptor"`` (detect and describe every image, match pairs by
            descriptor, chain through view 2: :mod:`jaxnav.vision.triplets`) or ``"klt"``
            (corners in view 2 tracked by pyramidal Lucas-Kanade to views 1 and 3:
            :mod:`jaxnav.vision.klt`; the RANSAC parameters above apply to both).
        klt: KLT parameters (used when ``tracker == "klt"``).
        select_grid: ``(columns, rows)`` of the spatial bucketing that chooses which
            triplets fill the filter's slots (:func:`jaxnav.vision.triplets.spread_order`).
    """

    n_features: int = 1000
    ratio: float = 0.8
    cross_check: bool = False
    ransac_threshold_px: float = 1.0
    confidence: float = 0.999
    ransac_max_iters: int = 2000
    descriptor: Descriptor = "sift"
    geometry: Geometry = "auto"
    verify_13: bool = True
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    precise_upscale: bool = True
    icimgp: ICIMGPParams = field(default_factory=ICIMGPParams)
    tracker: Tracker = "descriptor"
    klt: KLTParams = field(default_factory=KLTParams)
    select_grid: tuple[int, int] = (12, 8)

    def __post_init__(self) -> None:
        if self.tracker not in ("descriptor", "klt"):
            raise ValueError(f"tracker must be 'descriptor' or 'klt', got {self.tracker!r}")
        if self.descriptor not in ("sift", "icimgp"):
            raise ValueError(f"descriptor must be 'sift' or 'icimgp', got {self.descriptor!r}")
        if self.geometry not in ("auto", "essential", "fundamental"):
            raise ValueError(f"geometry must be 'auto', 'essential' or 'fundamental', got {self.geometry!r}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must lie in (0, 1], got {self.ratio}")
        if self.ransac_threshold_px <= 0 or not 0.0 < self.confidence < 1.0:
            raise ValueError("ransac_threshold_px must be > 0 and confidence in (0, 1)")

    def detection_key(self) -> dict:
        """The parameters that change a frame's keypoints and descriptors (cache key part)."""
        d = asdict(self)
        keep = (
            "n_features", "descriptor", "contrast_threshold", "edge_threshold", "sigma", "n_octave_layers",
            "precise_upscale",
        )  # fmt: skip
        out = {k: d[k] for k in keep}
        if self.descriptor == "icimgp":
            out["icimgp"] = d["icimgp"]
        return out

    def key(self) -> dict:
        """The parameters that change a triplet result, as plain JSON-able values (cache key
        part): the detector's and descriptor's only for the descriptor tracker, KLT's only
        for KLT; ``select_grid`` is applied after the cache and is not part of it."""
        d = asdict(self)
        d.pop("select_grid")
        if self.tracker == "klt":
            for k in self.detection_key():
                d.pop(k, None)
            d.pop("icimgp", None)
            d.pop("ratio"), d.pop("cross_check")
        else:
            d.pop("klt")
            if self.descriptor != "icimgp":
                d.pop("icimgp")
        return d

    def model(self, camera: PinholeCamera | None) -> Literal["essential", "fundamental"]:
        """The two-view model used with ``camera`` (resolves ``"auto"``)."""
        if self.geometry == "essential" and camera is None:
            raise ValueError("geometry='essential' needs a calibrated camera")
        if self.geometry == "auto":
            return "essential" if camera is not None else "fundamental"
        return self.geometry


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints and descriptors of one image (``N`` keypoints).

    Attributes:
        pixels: ``(N, 2)`` float64 detected pixel positions ``(u, v)`` in the raw (distorted)
            image.
        undistorted: ``(N, 2)`` float64 undistorted pinhole pixels ``K x̄``; equal to
            ``pixels`` when no camera was given.
        normalized: ``(N, 2)`` float64 undistorted normalized coordinates ``x̄``, or ``None``
            when no camera was given.
        size: ``(N,)`` float32 keypoint diameter in pixels (OpenCV ``KeyPoint.size``).
        angle: ``(N,)`` float32 keypoint orientation in degrees (OpenCV ``KeyPoint.angle``).
        response: ``(N,)`` float32 detector response.
        octave: ``(N,)`` int32 OpenCV's packed octave/layer field.
        descriptors: ``(N, D)`` float32 (``D = 128`` for both descriptors).
        descriptor: which descriptor (``"sift"`` or ``"icimgp"``).
    """

    pixels: np.ndarray
    undistorted: np.ndarray
    normalized: np.ndarray | None
    size: np.ndarray
    angle: np.ndarray
    response: np.ndarray
    octave: np.ndarray
    descriptors: np.ndarray
    descriptor: str

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for ``np.savez`` (see :meth:`from_arrays`)."""
        return {
            "pixels": self.pixels, "undistorted": self.undistorted,
            "normalized": self.normalized if self.normalized is not None else np.zeros((0, 2)),
            "has_normalized": np.array(self.normalized is not None), "size": self.size, "angle": self.angle,
            "response": self.response, "octave": self.octave, "descriptors": self.descriptors,
            "descriptor": np.array(self.descriptor),
        }  # fmt: skip

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> Features:
        """Inverse of :meth:`to_arrays`."""
        return cls(
            pixels=a["pixels"], undistorted=a["undistorted"],
            normalized=a["normalized"] if bool(a["has_normalized"]) else None, size=a["size"], angle=a["angle"],
            response=a["response"], octave=a["octave"], descriptors=a["descriptors"],
            descriptor=str(a["descriptor"]),
        )  # fmt: skip


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """An 8-bit grey image ``(H, W)`` from grey or BGR, uint8 or float in [0, 1]."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ValueError(f"expected a grey (H, W) or colour (H, W, 3) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.rint(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def undistort_pixels(pixels: np.ndarray, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels ``(N, 2)`` to ``(normalized x̄ (N, 2), undistorted pixels K x̄ (N, 2))``.

    ``cv2.undistortPoints`` with :data:`UNDISTORT_CRITERIA` (radtan ``(k1, k2, p1, p2)``).
    """
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if pts.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    dist = np.asarray(camera.distortion, dtype=np.float64)
    xn = cv2.undistortPoints(pts, camera.K, dist, criteria=UNDISTORT_CRITERIA)[:, 0, :].astype(np.float64)
    uv = np.stack([camera.fx * xn[:, 0] + camera.skew * xn[:, 1] + camera.cx, camera.fy * xn[:, 1] + camera.cy], -1)
    return xn, uv


def _sift(config: FrontEndConfig) -> cv2.SIFT:
    return cv2.SIFT.create(
        nfeatures=config.n_features, nOctaveLayers=config.n_octave_layers,
        contrastThreshold=config.contrast_threshold, edgeThreshold=config.edge_threshold, sigma=config.sigma,
        enable_precise_upscale=config.precise_upscale,
    )  # fmt: skip


def detect_and_describe(image: np.ndarray, config: FrontEndConfig, camera: PinholeCamera | None = None) -> Features:
    """Detect SIFT keypoints in ``image`` and describe them (the image work of the front end).

    Args:
        image: grey ``(H, W)`` (or BGR) image, uint8 or float in [0, 1]; the raw camera image
            (undistortion is applied to the keypoint coordinates, not to the image).
        config: detector and descriptor parameters.
        camera: intrinsics and radtan distortion; ``None`` for an uncalibrated image.

    Returns:
        :class:`Features`; zero keypoints (e.g. a blank image) give empty arrays.
    """
    gray = to_gray_u8(image)
    sift = _sift(config)
    desc: np.ndarray | None
    if config.descriptor == "sift":
        kps, desc = sift.detectAndCompute(gray, None)
    else:
        kps = sift.detect(gray, None)
        if config.icimgp.upright:  # SIFT's orientation duplicates would get identical descriptors
            seen: set[tuple[float, float, float]] = set()
            uniq = []
            for k in kps:
                key = (k.pt[0], k.pt[1], k.size)
                if key not in seen:
                    seen.add(key)
                    uniq.append(k)
            kps = tuple(uniq)
        desc = None
    n = len(kps)
    pix = np.array([k.pt for k in kps], dtype=np.float64).reshape(n, 2)
    size = np.array([k.size for k in kps], dtype=np.float32)
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    if config.descriptor == "icimgp":
        desc = describe_icimgp(gray, pix, size, angle, config.icimgp)
    if desc is None or n == 0:
        desc = np.zeros((0, 128), dtype=np.float32)
    if camera is not None:
        xn, uv = undistort_pixels(pix, camera)
        normalized: np.ndarray | None = xn
    else:
        uv, normalized = pix.copy(), None
    return Features(
        pixels=pix, undistorted=uv, normalized=normalized, size=size, angle=angle,
        response=np.array([k.response for k in kps], dtype=np.float32),
        octave=np.array([k.octave for k in kps], dtype=np.int32),
        descriptors=np.ascontiguousarray(desc, dtype=np.float32), descriptor=config.descriptor,
    )  # fmt: skip


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8, cross_check: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matching with Lowe's ratio test, L2 distance (brute force).

    Args:
        desc_a: ``(Na, D)`` float32 descriptors of image a; ``desc_b``: ``(Nb, D)`` of image b.
        ratio: keep a match when ``d1 < ratio · d2`` (``d1, d2`` the two nearest distances in b).
        cross_check: also require that the nearest neighbour in a of the matched b descriptor
            is the query itself (mutual nearest neighbours).

    Returns:
        ``(idx (K, 2) int64 (index in a, index in b), distance (K,) float32)``, sorted by the
        index in a.  Fewer than two descriptors in b: no match can pass the ratio test, so
        the result is empty.
    """
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.float32))
    if len(desc_a) == 0 or len(desc_b) < 2:
        return empty
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(np.ascontiguousarray(desc_a, np.float32), np.ascontiguousarray(desc_b, np.float32), k=2)
    qa, tb, dist = [], [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance:
            qa.append(m.queryIdx)
            tb.append(m.trainIdx)
            dist.append(m.distance)
    if not qa:
        return empty
    idx = np.stack([np.asarray(qa, np.int64), np.asarray(tb, np.int64)], axis=1)
    d = np.asarray(dist, np.float32)
    if cross_check:
        back = bf.match(np.ascontiguousarray(desc_b, np.float32), np.ascontiguousarray(desc_a, np.float32))
        best_a = np.full(len(desc_b), -1, dtype=np.int64)
        for m in back:
            best_a[m.queryIdx] = m.trainIdx
        keep = best_a[idx[:, 1]] == idx[:, 0]
        idx, d = idx[keep], d[keep]
    return idx, d


@dataclass(frozen=True, eq=False)
class PairMatch:
    """Matches between image a and image b after the geometric (RANSAC) check.

    Relative motion (``model == "essential"`` only): ``X_b = R_ba X_a + t_ba`` maps a point's
    camera-a coordinates to camera-b coordinates, so ``R_ba = C_{c_a}^{c_b}``; in terms of
    the navigation frame (MATH.md §6.1, ``A = R2ᵀ R1``, ``a4 = R2ᵀ (c1 − c2)``):
    ``R_ba = R_bᵀ R_a`` and ``t_ba ∝ R_bᵀ (c_a − c_b)``, scaled to unit length (the scale is
    not observable from two views).  This is OpenCV's ``recoverPose`` convention.

    Attributes:
        idx: ``(K, 2)`` int64 keypoint indices (a, b) of the RANSAC inliers.
        distance: ``(K,)`` float32 descriptor distances of those matches.
        n_putative: number of matches that passed the ratio test (and cross check).
        model: ``"essential"``, ``"fundamental"`` or ``"none"`` (too few matches for a model).
        matrix: ``(3, 3)`` E (normalized coordinates) or F (pixels), or ``None``.
        R_ba: ``(3, 3)`` rotation, or ``None``.
        t_ba: ``(3,)`` unit translation, or ``None``.
        n_pose_inliers: inliers that also pass ``recoverPose``'s cheirality test (0 for F).
    """

    idx: np.ndarray
    distance: np.ndarray
    n_putative: int
    model: str
    matrix: np.ndarray | None = None
    R_ba: np.ndarray | None = None
    t_ba: np.ndarray | None = None
    n_pose_inliers: int = 0

    @property
    def n_inliers(self) -> int:
        """Number of RANSAC inliers ``K``."""
        return int(self.idx.shape[0])

    @property
    def inlier_ratio(self) -> float:
        """``K / n_putative`` (0 when nothing was matched)."""
        return self.n_inliers / self.n_putative if self.n_putative else 0.0


#: Smallest number of correspondences each model needs (five-point E; RANSAC F).
MIN_MATCHES = {"essential": 5, "fundamental": 8}


def geometric_inliers(
    pa: np.ndarray, pb: np.ndarray, config: FrontEndConfig, model: str, camera: PinholeCamera | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """RANSAC on ``K`` correspondences ``pa, pb (K, 2)``: ``(inlier mask (K,) bool, E or F)``.

    ``pa, pb`` are normalized coordinates for ``model == "essential"`` (threshold
    ``ransac_threshold_px / ((fx + fy) / 2)``) and pixels for ``"fundamental"``.  Fewer than
    :data:`MIN_MATCHES` points, or a failed estimate, give an all-False mask.
    """
    k = pa.shape[0]
    if k < MIN_MATCHES[model]:
        return np.zeros(k, dtype=bool), None
    pa = np.ascontiguousarray(pa, np.float64)
    pb = np.ascontiguousarray(pb, np.float64)
    if model == "essential":
        assert camera is not None
        thr = config.ransac_threshold_px / (0.5 * (camera.fx + camera.fy))
        M, mask = cv2.findEssentialMat(
            pa, pb, np.eye(3), method=cv2.RANSAC, prob=config.confidence, threshold=thr,
            maxIters=config.ransac_max_iters,
        )  # fmt: skip
        if M is not None and M.shape[0] > 3:  # several solutions stacked: keep the first
            M = M[:3]
    else:
        M, mask = cv2.findFundamentalMat(
            pa, pb, cv2.FM_RANSAC, config.ransac_threshold_px, config.confidence, config.ransac_max_iters
        )
        if M is not None and M.shape[0] > 3:
            M = M[:3]
    if M is None or mask is None:
        return np.zeros(k, dtype=bool), None
    return mask.ravel().astype(bool), np.asarray(M, dtype=np.float64)


def match_features(
    fa: Features, fb: Features, config: FrontEndConfig, camera: PinholeCamera | None = None
) -> PairMatch:
    """Ratio-test matching plus the RANSAC check (and relative pose for E) of two images.

    Args:
        fa, fb: features of image a and image b (same descriptor).
        config: ratio, cross check, RANSAC parameters and model.
        camera: needed for the essential-matrix model (``fa.normalized`` must be present).

    Returns:
        :class:`PairMatch` (empty, ``model == "none"``, when there are too few matches).
    """
    if fa.descriptor != fb.descriptor:
        raise ValueError(f"cannot match {fa.descriptor} descriptors against {fb.descriptor} ones")
    model = config.model(camera)
    idx, dist = match_descriptors(fa.descriptors, fb.descriptors, config.ratio, config.cross_check)
    n_put = int(idx.shape[0])
    if model == "essential":
        if fa.normalized is None or fb.normalized is None:
            raise ValueError("essential-matrix model needs normalized coordinates (features computed with a camera)")
        pa, pb = fa.normalized[idx[:, 0]], fb.normalized[idx[:, 1]]
    else:
        pa, pb = fa.undistorted[idx[:, 0]], fb.undistorted[idx[:, 1]]
    inl, M = geometric_inliers(pa, pb, config, model, camera)
    if M is None:
        return PairMatch(idx=idx[:0], distance=dist[:0], n_putative=n_put, model="none")
    R = t = None
    n_pose = 0
    if model == "essential":
        n_pose, R, t, _ = cv2.recoverPose(M, pa[inl], pb[inl], np.eye(3))
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).ravel()
        t = t / max(float(np.linalg.norm(t)), 1e-300)
    return PairMatch(
        idx=idx[inl], distance=dist[inl], n_putative=n_put, model=model, matrix=M, R_ba=R, t_ba=t,
        n_pose_inliers=int(n_pose),
    )  # fmt: skip


def fit_pure_rotation(xa: np.ndarray, xb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation of a zero-baseline pair: ``x̄_b ∝ R_ba x̄_a`` (the infinite homography).

    For a camera that does not translate (or whose translation is negligible against the
    scene depth) the essential matrix and ``recoverPose`` are degenerate: any ``t`` fits, and
    the cheirality test can even return the "twisted pair" rotation, 180° away.  The
    rotation itself is well determined; this is Wahba's problem on the unit bearing vectors
    (Kabsch/Procrustes, SVD, no weighting).

    Args:
        xa, xb: ``(K, 2)`` normalized coordinates of matched points in images a and b.

    Returns:
        ``(R_ba (3, 3), residual (K, 2))``: the rotation (camera-a to camera-b coordinates,
        same convention as :class:`PairMatch`) and ``x̄_b`` minus the rotated and
        dehomogenized ``x̄_a``, in normalized units (multiply by ``f`` for pixels).
    """
    ba = np.concatenate([np.asarray(xa, np.float64), np.ones((len(xa), 1))], axis=1)
    bb = np.concatenate([np.asarray(xb, np.float64), np.ones((len(xb), 1))], axis=1)
    ba /= np.linalg.norm(ba, axis=1, keepdims=True)
    bb /= np.linalg.norm(bb, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(bb.T @ ba)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    pred = ba @ R.T
    return R, np.asarray(xb, np.float64) - pred[:, :2] / pred[:, 2:3]
