"""ICIMGP ("integral channel image patch") descriptor: a **reconstruction**, not the original.

Fang (IJMAV 2017, DOI 10.1177/1756829317708317) compares SIFT with "ICIMGP" features from
X. Dong (University of Manchester), whose code the authors used.  No public definition of
ICIMGP exists: the paper's references for it (its refs. 7 and 8) are missing from the text we
hold and no implementation could be found.  What is implemented here is the buildable spec v1
of ``shared/design/ICIMGP.md``:

* the channels and their constants follow Dollár, Tu, Perona, Belongie, "Integral Channel
  Features", BMVC 2009, as implemented in Piotr's Image & Video Toolbox (``pdollar/toolbox``,
  ``channels/chnsCompute.m``, ``gradientMag.m``, ``gradientHist.m``, ``convTri.m``;
  re-implemented from the description, no code copied): triangle pre-smoothing ``[1 2 1]/4``,
  central-difference gradients, magnitude normalised by ``M / (tri₅(M) + 0.005)``, six
  unsigned orientation channels over ``[0, π)`` with linear bin interpolation;
* the keypoints (SIFT's), the scale- and rotation-normalised patch (side ``6 · size``,
  resampled to 32 px plus an 8 px margin), the 4 × 4 grid of cell means (rectangle sums of
  the channels, :func:`cell_means` reads them from integral images; on the regular grid the
  descriptor uses the identical block sums, which are faster), the block-wise normalisation
  and the L2 distance are **our choices** [C in ICIMGP.md], made because the sources are
  silent.

Descriptor layout (``D = 8 G² = 128`` for ``G = 4``), channel-major, cells row-major::

    [ intensity I (G²) | normalised magnitude Mn (G²) | orientation H_0 … H_5 (6 G²) ]

Blocks: intensity zero-mean and L2-normalised (ε = 1e-3; exactly invariant to ``I → aI + b``,
``a > 0``), magnitude L2-normalised, orientation L2-normalised, clipped at 0.2 and
re-normalised; the three blocks weighted ``w`` and divided by ``‖w‖``, so ``‖d‖ ≤ 1``.  A flat
patch gives ``d = 0`` (finite, never NaN), which the ratio test rejects as ambiguous.

Patch geometry (pixels ``(x, y)``, ``x`` right, ``y`` down, OpenCV ``KeyPoint`` conventions):
for a keypoint at ``(x_k, y_k)`` with diameter ``size`` and orientation ``a`` (degrees, as in
``KeyPoint.angle``), patch pixel ``(r, c)`` of the ``S × S`` sample (``S = P + 2 margin``),
``u = c − (S−1)/2``, ``v = r − (S−1)/2``, is read at pyramid level ``o`` at::

    x = x_k / 2^o + s_o (u cos a − v sin a),   y = y_k / 2^o + s_o (u sin a + v cos a)

with ``s = m · size / P``, ``o = clamp(⌊log₂ s⌋, 0, L−1)``, ``s_o = s / 2^o`` (bilinear,
reflect-101 borders).  The sign of ``a`` matters: ``tests/test_vision.py`` checks that flipping
it destroys the matches on rotated images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Triangle filter of radius 1 (Dollár's ``convTri(I, 1)``): ``[1 2 1] / 4``.
TRI1 = np.array([1.0, 2.0, 1.0], dtype=np.float32) / 4.0
#: Triangle filter of radius 5 (``convTri(M, 5)``): ``[1 2 3 4 5 6 5 4 3 2 1] / 36``.
TRI5 = np.array([1, 2, 3, 4, 5, 6, 5, 4, 3, 2, 1], dtype=np.float32) / 36.0
#: Central difference ``(I[x+1] − I[x−1]) / 2`` as a correlation kernel.
CDIFF = np.array([-0.5, 0.0, 0.5], dtype=np.float32)
#: Number of unsigned orientation channels over ``[0, π)``.
N_ORIENTS = 6
#: Rows per ``cv2.remap`` call (OpenCV limits map sizes to below 32767).
_MAX_ROWS = 30000


@dataclass(frozen=True)
class ICIMGPParams:
    """Parameters of the ICIMGP reconstruction (ICIMGP.md §3; [S] from Dollár, [C] our choice).

    Attributes:
        support_factor: ``m``, patch side in the image = ``m · KeyPoint.size`` pixels [C].
        patch_px: ``P``, side of the canonical patch in samples [C].
        grid: ``G``, cells per side; ``D = 8 G²`` [C].
        margin_px: samples added on each side so that filter bleed never reaches the core;
            must be at least 7 (1 + 1 + 5: smoothing, gradient and normalisation radii) [C].
        norm_const: the constant of ``M / (tri₅(M) + c)``, intensities in [0, 1] [S].
        clip: orientation-block clipping value after the first L2 normalisation [C].
        weights: block weights ``(w_I, w_M, w_O)`` [C].
        upright: ignore keypoint orientations (only for near-zero relative rotation) [C].
    """

    support_factor: float = 6.0
    patch_px: int = 32
    grid: int = 4
    margin_px: int = 8
    norm_const: float = 0.005
    clip: float = 0.2
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    upright: bool = False

    def __post_init__(self) -> None:
        if self.patch_px % self.grid:
            raise ValueError(f"patch_px ({self.patch_px}) must be a multiple of grid ({self.grid})")
        if self.margin_px < 7:
            raise ValueError(f"margin_px must be at least 7 (filter radii 1 + 1 + 5), got {self.margin_px}")

    @property
    def dim(self) -> int:
        """Descriptor length ``8 G²``."""
        return (2 + N_ORIENTS) * self.grid * self.grid


def _as_float_image(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.ascontiguousarray(img, dtype=np.float32)


def gaussian_pyramid(image: np.ndarray, min_side: int = 8) -> list[np.ndarray]:
    """``cv2.pyrDown`` pyramid of a float32 grey image in [0, 1]; level ``o`` has pixel
    ``(x, y)`` at level-0 position ``(2^o x, 2^o y)`` (pixel centres at integers)."""
    levels = [_as_float_image(image)]
    while min(levels[-1].shape) >= 2 * min_side:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def sample_patches(
    pyramid: list[np.ndarray], pts: np.ndarray, sizes: np.ndarray, angles_deg: np.ndarray, params: ICIMGPParams
) -> np.ndarray:
    """Scale- and rotation-normalised grey patches ``(N, S, S)`` float32, ``S = P + 2 margin``
    (see the module docstring for the sampling map)."""
    n = pts.shape[0]
    S = params.patch_px + 2 * params.margin_px
    out = np.empty((n, S, S), dtype=np.float32)
    if n == 0:
        return out
    s = params.support_factor * np.asarray(sizes, np.float64) / params.patch_px
    level = np.clip(np.floor(np.log2(np.maximum(s, 1e-12))), 0, len(pyramid) - 1).astype(int)
    a = np.zeros(n) if params.upright else np.deg2rad(np.asarray(angles_deg, np.float64))
    off = np.arange(S, dtype=np.float64) - 0.5 * (S - 1)
    u, v = off[None, None, :], off[None, :, None]  # u along columns, v along rows
    per_call = max(1, _MAX_ROWS // S)
    for o in np.unique(level):
        sel = np.nonzero(level == o)[0]
        img = pyramid[o]
        so = (s[sel] / 2.0**o)[:, None, None]
        ca, sa = np.cos(a[sel])[:, None, None], np.sin(a[sel])[:, None, None]
        xk = (pts[sel, 0] / 2.0**o)[:, None, None]
        yk = (pts[sel, 1] / 2.0**o)[:, None, None]
        mx = (xk + so * (u * ca - v * sa)).astype(np.float32)
        my = (yk + so * (u * sa + v * ca)).astype(np.float32)
        for start in range(0, len(sel), per_call):
            sl = slice(start, start + per_call)
            k = mx[sl].shape[0]
            patch = cv2.remap(
                img, mx[sl].reshape(k * S, S), my[sl].reshape(k * S, S), cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT_101,
            )  # fmt: skip
            out[sel[sl]] = patch.reshape(k, S, S)
    return out


def integral_channels(patches: np.ndarray, params: ICIMGPParams) -> np.ndarray:
    """The 8 channels ``[I, Mn, H_0 … H_5]`` of sampled patches, cropped to the ``P × P`` core.

    Args:
        patches: ``(N, S, S)`` float32 grey patches, intensities in [0, 1].
        params: margin, normalisation constant.

    Returns:
        ``(N, 8, P, P)`` float32.  ``I`` is the ``[1 2 1]/4``-smoothed patch; ``M`` the
        magnitude of central-difference gradients of ``I``; ``Mn = M / (tri₅(M) + c)``;
        ``H_b = Mn · max(0, 1 − |((t − b + 3) mod 6) − 3|)`` with ``t = 6 θ / π``,
        ``θ = atan2(g_y, g_x) mod π`` (so ``Σ_b H_b = Mn``).  Filters run on the patches
        stacked into one ``(N S, S)`` mosaic; the margin absorbs the bleed between patches.
    """
    n, S, _ = patches.shape
    m, P = params.margin_px, params.patch_px
    if n == 0:
        return np.zeros((0, 2 + N_ORIENTS, P, P), dtype=np.float32)
    mosaic = np.ascontiguousarray(patches.reshape(n * S, S), dtype=np.float32)
    border = cv2.BORDER_REFLECT_101
    one = np.ones(1, np.float32)
    intensity = cv2.sepFilter2D(mosaic, cv2.CV_32F, TRI1, TRI1, borderType=border)
    gx = cv2.sepFilter2D(intensity, cv2.CV_32F, CDIFF, one, borderType=border)
    gy = cv2.sepFilter2D(intensity, cv2.CV_32F, one, CDIFF, borderType=border)
    mag = cv2.magnitude(gx, gy)
    mn = mag / (cv2.sepFilter2D(mag, cv2.CV_32F, TRI5, TRI5, borderType=border) + np.float32(params.norm_const))

    def core(ch: np.ndarray) -> np.ndarray:
        return ch.reshape(n, S, S)[:, m : m + P, m : m + P]

    theta = np.mod(np.arctan2(core(gy), core(gx)), np.float32(np.pi))
    t = theta * np.float32(N_ORIENTS / np.pi)
    b = np.arange(N_ORIENTS, dtype=np.float32)[None, :, None, None]
    # distance of t to bin b on the circle of N_ORIENTS bins, in [-3, 3]; same weights as
    # max(0, 1 − |((t − b + 3) mod 6) − 3|) without the slow float modulo
    d = t[:, None] - b
    d -= np.float32(N_ORIENTS) * np.rint(d / np.float32(N_ORIENTS))
    mnc = core(mn)
    out = np.empty((n, 2 + N_ORIENTS, P, P), dtype=np.float32)
    out[:, 0] = core(intensity)
    out[:, 1] = mnc
    np.multiply(np.maximum(np.float32(0.0), np.float32(1.0) - np.abs(d)), mnc[:, None], out=out[:, 2:])
    return out


def integral_image(channels: np.ndarray) -> np.ndarray:
    """Integral images ``(..., P+1, P+1)`` float64 with a zero first row and column:
    ``ii[..., y, x] = Σ_{r<y, c<x} ch[..., r, c]`` (as ``cv2.integral``)."""
    ch = np.asarray(channels, dtype=np.float64)
    ii = np.zeros((*ch.shape[:-2], ch.shape[-2] + 1, ch.shape[-1] + 1))
    ii[..., 1:, 1:] = ch.cumsum(-2).cumsum(-1)
    return ii


def cell_means(channels: np.ndarray, grid: int) -> np.ndarray:
    """Mean of each channel over a ``grid × grid`` array of equal cells, by the four-lookup
    rectangle sum on integral images; ``(..., P, P) -> (..., grid, grid)`` float64."""
    P = channels.shape[-1]
    if channels.shape[-2] != P or P % grid:
        raise ValueError(f"channels must be square with a side divisible by {grid}, got {channels.shape[-2:]}")
    ii = integral_image(channels)
    e = np.arange(0, P + 1, P // grid)
    y0, y1 = e[:-1, None], e[1:, None]
    x0, x1 = e[None, :-1], e[None, 1:]
    sums = ii[..., y1, x1] - ii[..., y0, x1] - ii[..., y1, x0] + ii[..., y0, x0]
    return sums / float((P // grid) ** 2)


def _l2(x: np.ndarray, eps2: float) -> np.ndarray:
    return x / np.sqrt(np.sum(x * x, axis=1, keepdims=True) + eps2)


def descriptor_from_channels(channels: np.ndarray, params: ICIMGPParams) -> np.ndarray:
    """Cells and block normalisation (ICIMGP.md §2.4-2.5): ``(N, 8, P, P) -> (N, 8 G²)`` float32."""
    n, nch, P, _ = channels.shape
    G, G2 = params.grid, params.grid * params.grid
    # cell means: the four-lookup sums of :func:`cell_means` on a regular grid equal plain
    # block sums (checked in the tests to 1e-12); the block sums are 10x faster here
    c = P // G
    cells = channels.reshape(n, nch, G, c, G, c).sum(axis=(3, 5), dtype=np.float64).reshape(n, nch, G2) / (c * c)
    f_i = cells[:, 0] - cells[:, 0].mean(axis=1, keepdims=True)
    f_i = _l2(f_i, 1e-6)
    f_m = _l2(cells[:, 1], 1e-12)
    f_o = _l2(cells[:, 2:].reshape(n, N_ORIENTS * G2), 1e-12)
    f_o = _l2(np.minimum(f_o, params.clip), 1e-12)
    w_i, w_m, w_o = params.weights
    d = np.concatenate([w_i * f_i, w_m * f_m, w_o * f_o], axis=1) / math.sqrt(w_i**2 + w_m**2 + w_o**2)
    return np.ascontiguousarray(d, dtype=np.float32)


def describe_icimgp(
    image: np.ndarray,
    pts: np.ndarray,
    sizes: np.ndarray,
    angles_deg: np.ndarray,
    params: ICIMGPParams | None = None,
) -> np.ndarray:
    """ICIMGP descriptors of keypoints in one image.

    Args:
        image: grey ``(H, W)`` image, uint8 or float32 with intensities in [0, 1].
        pts: ``(N, 2)`` keypoint pixels ``(x, y)`` (OpenCV ``KeyPoint.pt``).
        sizes: ``(N,)`` keypoint diameters in pixels (``KeyPoint.size``).
        angles_deg: ``(N,)`` orientations in degrees (``KeyPoint.angle``).
        params: :class:`ICIMGPParams` (defaults of ICIMGP.md §3).

    Returns:
        ``(N, 8 G²)`` float32, C-contiguous, deterministic; ``N = 0`` gives ``(0, 8 G²)``.
    """
    params = params or ICIMGPParams()
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return np.zeros((0, params.dim), dtype=np.float32)
    pyr = gaussian_pyramid(image)
    patches = sample_patches(pyr, pts, np.asarray(sizes).ravel(), np.asarray(angles_deg).ravel(), params)
    return descriptor_from_channels(integral_channels(patches, params), params)


def describe_keypoints(image: np.ndarray, keypoints: list[cv2.KeyPoint] | tuple[cv2.KeyPoint, ...],
                       params: ICIMGPParams | None = None) -> np.ndarray:  # fmt: skip
    """:func:`describe_icimgp` for a list of OpenCV keypoints."""
    pts = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    return describe_icimgp(
        image, pts, np.array([k.size for k in keypoints]), np.array([k.angle for k in keypoints]), params
    )
