"""Pinhole camera model, pixel ↔ normalized coordinates, extrinsics and radtan distortion.

Frames (MATH.md §1.1, §1.3): the camera frame c has its origin at the optical centre,
``z_c`` along the optical axis towards the scene, ``x_c`` to the right of the image and
``y_c`` down the image.  ``C_c^b`` (``R_cb`` in code) maps camera to body coordinates and the
lever arm ``ℓ^b`` is the optical centre in the body frame, in metres.

For a point ``X`` in n and an IMU pose ``(p, C_b^n)``::

    R = C_b^n C_c^b,   c = p + C_b^n ℓ^b,   λ x̄ = Rᵀ (X − c),   λ > 0 the depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a pinhole camera with optional radial-tangential distortion.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
        width, height: image size in pixels (used for the field-of-view test).
        skew: pixel skew ``s`` of ``K`` (default 0).
        distortion: radtan coefficients ``(k1, k2, p1, p2)`` as in OpenCV/EuRoC; zeros mean
            an ideal pinhole.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    skew: float = 0.0
    distortion: tuple[float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0))

    @property
    def K(self) -> np.ndarray:
        """The 3×3 calibration matrix."""
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_to_normalized(self, uv: ArrayLike) -> Array:
        """Pixels ``(..., 2)`` to normalized coordinates ``(..., 2)`` (no undistortion)."""
        return pixel_to_normalized(uv, self.fx, self.fy, self.cx, self.cy, self.skew)

    def normalized_to_pixel(self, xy: ArrayLike) -> Array:
        """Normalized ``(..., 2)`` to pixels ``(..., 2)`` (no distortion)."""
        return normalized_to_pixel(xy, self.fx, self.fy, self.cx, self.cy, self.skew)

    def in_image(self, uv: ArrayLike, margin: float = 0.0) -> Array:
        """Boolean ``(...)``: pixel inside ``[margin, size - margin)``."""
        uv = jnp.asarray(uv)
        return (
            (uv[..., 0] >= margin)
            & (uv[..., 0] < self.width - margin)
            & (uv[..., 1] >= margin)
            & (uv[..., 1] < self.height - margin)
        )


def pixel_to_normalized(uv: ArrayLike, fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> Array:
    """``x̄ = K⁻¹ (u, v, 1)ᵀ`` (MATH.md §1.3); ``(..., 2) px -> (..., 2)`` normalized."""
    uv = jnp.asarray(uv)
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return jnp.stack([x, y], axis=-1)


def normalized_to_pixel(xy: ArrayLike, fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> Array:
    """``(u, v) = K (x, y, 1)ᵀ``; ``(..., 2) -> (..., 2)`` px."""
    xy = jnp.asarray(xy)
    u = fx * xy[..., 0] + skew * xy[..., 1] + cx
    v = fy * xy[..., 1] + cy
    return jnp.stack([u, v], axis=-1)


def camera_pose(p: ArrayLike, C_bn: ArrayLike, R_cb: ArrayLike, lever_arm: ArrayLike) -> tuple[Array, Array]:
    """Camera rotation ``R = C_b^n C_c^b`` and centre ``c = p + C_b^n ℓ^b`` in n (MATH.md §6.1).

    Args:
        p: IMU position in n, ``(..., 3)`` m.
        C_bn: body-to-navigation DCM, ``(..., 3, 3)``.
        R_cb: camera-to-body DCM ``C_c^b``, ``(3, 3)``.
        lever_arm: optical centre in b, ``(3,)`` m.

    Returns:
        ``(R_cn (..., 3, 3), c (..., 3))``.
    """
    C_bn = jnp.asarray(C_bn)
    R = C_bn @ jnp.asarray(R_cb)
    c = jnp.asarray(p) + jnp.einsum("...ij,j->...i", C_bn, jnp.asarray(lever_arm))
    return R, c


def project(points_n: ArrayLike, R_cn: ArrayLike, c: ArrayLike) -> tuple[Array, Array]:
    """Project navigation-frame points into one camera: ``λ x̄ = Rᵀ (X − c)`` (MATH.md §1.3).

    Args:
        points_n: ``(..., 3)`` points in n, m.
        R_cn: camera-to-navigation rotation ``(3, 3)``.
        c: camera centre in n ``(3,)``.

    Returns:
        ``(xy (..., 2) normalized coordinates, depth (...) m)``.  Points behind the camera
        get a negative depth; their ``xy`` is computed with a safe divisor and must be
        masked by the caller (``depth > 0``).
    """
    X_c = jnp.einsum("ji,...j->...i", jnp.asarray(R_cn), jnp.asarray(points_n) - c)
    depth = X_c[..., 2]
    safe = jnp.where(jnp.abs(depth) > 1e-12, depth, 1.0)
    return X_c[..., :2] / safe[..., None], depth


def distort_radtan(xy: ArrayLike, coeffs: ArrayLike) -> Array:
    """Apply radial-tangential distortion ``(k1, k2, p1, p2)`` to normalized ``(..., 2)`` points.

    Same model as OpenCV (with ``k3 = 0``) and EuRoC/Kalibr ``radial-tangential``::

        r² = x² + y²,  s = 1 + k1 r² + k2 r⁴
        x_d = x s + 2 p1 x y + p2 (r² + 2 x²)
        y_d = y s + p1 (r² + 2 y²) + 2 p2 x y
    """
    xy = jnp.asarray(xy)
    k1, k2, p1, p2 = (jnp.asarray(coeffs)[i] for i in range(4))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    s = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * s + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * s + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def undistort_radtan(xy_d: ArrayLike, coeffs: ArrayLike, iterations: int = 20) -> Array:
    """Invert :func:`distort_radtan` by Gauss-Newton on each point (pure JAX, jit-able).

    ``(..., 2)`` distorted normalized coordinates to undistorted ones.  Each iteration
    solves the 2×2 linearized system from ``jax.jacfwd`` of the forward model; 20
    iterations reach rounding level for the distortion of real lenses (EuRoC's cam0 at the
    image corners included).  For batches of pixel data OpenCV's ``cv2.undistortPoints``
    gives the same result (the tests check this).
    """
    xy_d = jnp.asarray(xy_d)
    coeffs = jnp.asarray(coeffs, dtype=xy_d.dtype)
    flat = xy_d.reshape(-1, 2)

    def one(target: Array) -> Array:
        f = lambda z: distort_radtan(z, coeffs)  # noqa: E731

        def body(_: int, z: Array) -> Array:
            r = f(z) - target
            J = jax.jacfwd(f)(z)
            return z - jnp.linalg.solve(J, r)

        return jax.lax.fori_loop(0, iterations, body, target)

    return jax.vmap(one)(flat).reshape(xy_d.shape)


def downward_camera_R_cb() -> np.ndarray:
    """``C_c^b`` of a downward-looking camera on a body with x forward, y left, z up (FLU).

    Image right (``x_c``) = body right (``-y_b``), image down (``y_c``) = body backward
    (``-x_b``), optical axis (``z_c``) = body down (``-z_b``); so the top of the image points
    forward.
    """
    return np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
