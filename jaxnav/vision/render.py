"""Synthetic images with known truth: a pinhole camera looking at a textured ground plane.

Frames and conventions (MATH.md §1, ``jaxnav.rotations``, ``jaxnav.camera``):

* Navigation frame n: **ENU** (x east, y north, z up); the ground is the plane ``z = 0``.
* Camera frame c: ``z_c`` along the optical axis, ``x_c`` right in the image, ``y_c`` down.
* ``R_cn`` is the **camera-to-navigation** rotation ``C_c^n`` (``a^n = C_c^n a^c``), the same
  argument as :func:`jaxnav.camera.project` takes and the ``R_k`` of MATH.md §1.2; its
  transpose ``C_n^c`` maps navigation to camera coordinates.  (In this repository ``R_xy``
  always names ``C_x^y``, e.g. ``R_cb = C_c^b``.)  A camera with centre ``c_n`` sees
  ``λ x̄ = R_cnᵀ (X − c_n)``.
* Pixels ``(u, v) = K x̄`` with the centre of the top-left pixel at ``(0, 0)``, the convention
  of ``cv2.warpPerspective`` and of SIFT's ``KeyPoint.pt``.

Texture placement: texture pixel ``(s, r)`` (column ``s`` to the right, row ``r`` down, pixel
centres at integers) lies at the ground point

    X = (s − (W − 1)/2) · m,   Y = ((H − 1)/2 − r) · m,   Z = 0

(``m`` metres per texture pixel): the texture is centred on the n origin, its top edge faces
north, like a map.  Beyond its edges it is mirrored (``cv2.BORDER_REFLECT_101``) by default,
a seamless tiling of the plane.

Rendering maps the texture through the plane homography ``H = K [r₁ r₂ t] A`` (``r₁, r₂`` the
first two columns of ``R_cnᵀ``, ``t = −R_cnᵀ c_n``, ``A`` the texture-to-ground map above)
with ``cv2.warpPerspective`` (bilinear).  No anti-aliasing: keep the camera's ground sampling
distance (``height / f``) near ``m`` or coarser textures alias.  The default texture is the
Grace Hopper photograph shipped in matplotlib's sample data (a U.S. Navy photograph, public
domain), read as 8-bit grey.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.rotations import rot_axis

Intrinsics = PinholeCamera | tuple[float, float, float, float, int, int]
Border = Literal["reflect", "wrap", "constant"]
_BORDERS = {"reflect": cv2.BORDER_REFLECT_101, "wrap": cv2.BORDER_WRAP, "constant": cv2.BORDER_CONSTANT}


def grace_hopper_texture() -> np.ndarray:
    """matplotlib's ``sample_data/grace_hopper.jpg`` as an 8-bit grey ``(600, 512)`` array."""
    from matplotlib import cbook

    path = cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:  # pragma: no cover - matplotlib installs it
        raise FileNotFoundError(f"cannot read matplotlib sample image {path}")
    return img


def _intrinsics(camera: Intrinsics) -> tuple[np.ndarray, int, int]:
    if isinstance(camera, PinholeCamera):
        if any(camera.distortion):
            raise ValueError("render_view draws an ideal pinhole image: pass a camera without distortion")
        return camera.K, int(camera.width), int(camera.height)
    fx, fy, cx, cy, w, h = camera
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), int(w), int(h)


def texture_to_ground_matrix(texture_shape: tuple[int, ...], texture_m_per_px: float) -> np.ndarray:
    """``A (3, 3)``: homogeneous texture pixel ``(s, r, 1)`` to ground ``(X, Y, 1)`` in n, m."""
    H, W = texture_shape[:2]
    m = float(texture_m_per_px)
    return np.array([[m, 0.0, -m * (W - 1) / 2.0], [0.0, -m, m * (H - 1) / 2.0], [0.0, 0.0, 1.0]])


def texture_to_ground(sr: np.ndarray, texture_shape: tuple[int, ...], texture_m_per_px: float) -> np.ndarray:
    """Texture pixels ``(N, 2)`` ``(s, r)`` to ground points ``(N, 3)`` in n (m, ``z = 0``)."""
    sr = np.asarray(sr, dtype=np.float64).reshape(-1, 2)
    A = texture_to_ground_matrix(texture_shape, texture_m_per_px)
    xy = sr @ A[:2, :2].T + A[:2, 2]
    return np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1)


def ground_to_texture(points_n: np.ndarray, texture_shape: tuple[int, ...], texture_m_per_px: float) -> np.ndarray:
    """Ground points ``(N, 3)`` (or ``(N, 2)``) in n to texture pixels ``(N, 2)``."""
    p = np.asarray(points_n, dtype=np.float64)
    A = texture_to_ground_matrix(texture_shape, texture_m_per_px)
    return (p[:, :2] - A[:2, 2]) @ np.linalg.inv(A[:2, :2]).T


def plane_homography(
    camera: Intrinsics, R_cn: np.ndarray, c_n: np.ndarray, texture_shape: tuple[int, ...], texture_m_per_px: float
) -> np.ndarray:
    """``H (3, 3)`` mapping homogeneous texture pixels to image pixels (up to scale)."""
    K, _, _ = _intrinsics(camera)
    R_nc = np.asarray(R_cn, dtype=np.float64).T  # C_n^c
    t = -R_nc @ np.asarray(c_n, dtype=np.float64)
    return K @ np.column_stack([R_nc[:, 0], R_nc[:, 1], t]) @ texture_to_ground_matrix(texture_shape, texture_m_per_px)


def project_points(points_n: np.ndarray, camera: Intrinsics, R_cn: np.ndarray, c_n: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """True pixels of navigation-frame points: ``(uv (N, 2) px, depth (N,) m)``.

    Same model as :func:`jaxnav.camera.project` (``λ x̄ = R_cnᵀ (X − c_n)``), then ``K``; NumPy.
    """
    K, _, _ = _intrinsics(camera)
    Xc = (np.asarray(points_n, dtype=np.float64).reshape(-1, 3) - np.asarray(c_n, dtype=np.float64)) @ np.asarray(
        R_cn, dtype=np.float64
    )
    depth = Xc[:, 2]
    uvw = Xc @ K.T
    safe = np.where(np.abs(uvw[:, 2]) > 1e-12, uvw[:, 2], 1.0)
    return uvw[:, :2] / safe[:, None], depth


def ground_point_of_pixel(uv: np.ndarray, camera: Intrinsics, R_cn: np.ndarray, c_n: np.ndarray) -> np.ndarray:
    """Ground points ``(N, 3)`` in n (``z = 0``) seen at pixels ``uv (N, 2)``: the ray
    ``c_n + μ R_cn K⁻¹ (u, v, 1)ᵀ`` meets the plane at ``μ = −c_z / d_z``.  Rays that miss the
    ground (``μ ≤ 0``) give NaN rows; the caller checks them."""
    K, _, _ = _intrinsics(camera)
    uv1 = np.concatenate([np.asarray(uv, dtype=np.float64).reshape(-1, 2), np.ones((len(uv), 1))], axis=1)
    d = (uv1 @ np.linalg.inv(K).T) @ np.asarray(R_cn, dtype=np.float64).T
    c = np.asarray(c_n, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = -c[2] / d[:, 2]
    X = c + mu[:, None] * d
    X[~(mu > 0)] = np.nan
    X[:, 2] = np.where(np.isnan(X[:, 0]), np.nan, 0.0)
    return X


def texture_point_pixel(
    sr: np.ndarray, texture_shape: tuple[int, ...], texture_m_per_px: float,
    camera: Intrinsics, R_cn: np.ndarray, c_n: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """True ground points ``(N, 3)`` and image pixels ``(N, 2)`` of texture pixels ``sr (N, 2)``."""
    X = texture_to_ground(sr, texture_shape, texture_m_per_px)
    uv, _ = project_points(X, camera, R_cn, c_n)
    return X, uv


def render_view(
    texture: np.ndarray,
    texture_m_per_px: float,
    camera: Intrinsics,
    R_cn: np.ndarray,
    c_n: np.ndarray,
    *,
    border: Border = "reflect",
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Render the camera's view of the textured ground plane ``z = 0``.

    Args:
        texture: grey ``(H, W)`` uint8 texture (see the module docstring for its placement).
        texture_m_per_px: metres per texture pixel.
        camera: :class:`~jaxnav.camera.PinholeCamera` without distortion, or
            ``(fx, fy, cx, cy, width, height)`` in pixels.
        R_cn: ``(3, 3)`` camera-to-navigation rotation ``C_c^n``.
        c_n: ``(3,)`` camera centre in n, m (``c_z > 0``: above the ground).
        border: texture beyond its edges: ``"reflect"`` (mirrored tiling), ``"wrap"``
            (periodic tiling) or ``"constant"`` (black).
        noise_sigma: standard deviation of additive Gaussian image noise in grey levels.
        rng: generator for the noise (default ``np.random.default_rng(0)``).

    Returns:
        ``(height, width)`` uint8 grey image.

    Raises:
        ValueError: when the camera is not above the plane or a corner ray misses the ground
            (the horizon would be in view and the homography would fold the image).
    """
    tex = np.asarray(texture)
    if tex.ndim != 2:
        raise ValueError(f"texture must be a grey (H, W) array, got shape {tex.shape}")
    K, w, h = _intrinsics(camera)
    c = np.asarray(c_n, dtype=np.float64).reshape(3)
    if c[2] <= 0:
        raise ValueError(f"camera centre must be above the ground plane z = 0, got z = {c[2]}")
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    if np.isnan(ground_point_of_pixel(corners, camera, R_cn, c)).any():
        raise ValueError("a corner ray of the image misses the ground plane (horizon in view)")
    H = plane_homography(camera, R_cn, c, tex.shape, texture_m_per_px)
    img = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=_BORDERS[border], borderValue=0)
    if noise_sigma > 0:
        gen = rng if rng is not None else np.random.default_rng(0)
        noisy = img.astype(np.float64) + gen.normal(0.0, noise_sigma, img.shape)
        img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return img


def downward_R_cn(yaw: float = 0.0, tilt_x: float = 0.0, tilt_y: float = 0.0) -> np.ndarray:
    """``C_c^n`` of a camera looking down, rad.

    ``yaw = 0``: ``x_c`` east, ``y_c`` south, ``z_c`` down, so the image shows the texture
    north-up.  ``yaw`` rotates the camera about the n z axis (counter-clockwise seen from
    above, so the scene turns clockwise in the image); ``tilt_x``, ``tilt_y`` then rotate it
    about its own ``x_c`` and ``y_c`` axes:  ``C_c^n = Rz(yaw) · diag(1, −1, −1) · Rx(tilt_x) · Ry(tilt_y)``.
    """
    return rot_axis(2, yaw) @ np.diag([1.0, -1.0, -1.0]) @ rot_axis(0, tilt_x) @ rot_axis(1, tilt_y)
