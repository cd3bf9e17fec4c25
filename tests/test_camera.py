"""Pinhole camera, extrinsics and radtan distortion, checked against OpenCV."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from jaxnav import camera as cam
from jaxnav.rotations import so3_exp

EUROC_DIST = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)


def test_pixel_normalized_roundtrip_with_skew():
    c = cam.PinholeCamera(fx=400.0, fy=390.0, cx=320.0, cy=240.0, width=640, height=480, skew=1.5)
    uv = np.random.default_rng(0).uniform(0, 640, (50, 2))
    xy = c.pixel_to_normalized(uv)
    ref = (np.linalg.inv(c.K) @ np.c_[uv, np.ones(50)].T).T
    np.testing.assert_allclose(np.asarray(xy), ref[:, :2], atol=1e-14)
    np.testing.assert_allclose(np.asarray(c.normalized_to_pixel(xy)), uv, atol=1e-10)


def test_projection_matches_opencv_projectpoints():
    rng = np.random.default_rng(1)
    C_bn = np.asarray(so3_exp(jnp.array([0.1, -0.2, 1.3])))
    p = np.array([3.0, -2.0, 5.0])
    R_cb = cam.downward_camera_R_cb()
    lever = np.array([0.1, 0.02, -0.05])
    R_cn, c = cam.camera_pose(p, C_bn, R_cb, lever)
    R_cn, c = np.asarray(R_cn), np.asarray(c)
    X = c + (R_cn @ np.c_[rng.uniform(-2, 2, (30, 2)), rng.uniform(3, 8, 30)].T).T
    xy, depth = cam.project(X, R_cn, c)
    assert np.all(np.asarray(depth) > 0)
    K = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    rvec, _ = cv2.Rodrigues(R_cn.T)
    tvec = -R_cn.T @ c
    ref, _ = cv2.projectPoints(X, rvec, tvec, K, np.zeros(5))
    uv = np.asarray(cam.normalized_to_pixel(xy, 400.0, 400.0, 320.0, 240.0))
    np.testing.assert_allclose(uv, ref[:, 0, :], atol=1e-9)


def test_downward_camera_looks_down_with_image_top_forward():
    R_cb = cam.downward_camera_R_cb()
    np.testing.assert_allclose(R_cb @ R_cb.T, np.eye(3), atol=0)
    assert np.linalg.det(R_cb) == 1.0
    np.testing.assert_allclose(R_cb @ [0, 0, 1], [0, 0, -1])  # optical axis = body down
    np.testing.assert_allclose(R_cb @ [0, -1, 0], [1, 0, 0])  # image up = body forward


def test_distortion_matches_opencv_and_undistort_inverts_it():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-0.7, 0.7, (200, 2))  # EuRoC cam0 corners are near |x| = 0.8
    k = np.array([*EUROC_DIST, 0.0])
    ref, _ = cv2.projectPoints(np.c_[xy, np.ones(200)], np.zeros(3), np.zeros(3), np.eye(3), k)
    xd = np.asarray(cam.distort_radtan(xy, EUROC_DIST))
    np.testing.assert_allclose(xd, ref[:, 0, :], atol=1e-12)
    back = np.asarray(cam.undistort_radtan(xd, EUROC_DIST))
    np.testing.assert_allclose(back, xy, atol=1e-10)
    cv_back = cv2.undistortPoints(
        xd.reshape(-1, 1, 2), np.eye(3), k, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    )[:, 0, :]
    np.testing.assert_allclose(back, cv_back, atol=1e-6)  # OpenCV's fixed-point iteration


def test_project_points_behind_camera_are_flagged_not_nan():
    xy, depth = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]), np.eye(3), np.zeros(3))
    assert np.all(np.isfinite(np.asarray(xy)))
    assert float(depth[0]) < 0 and float(depth[1]) == 0.0
