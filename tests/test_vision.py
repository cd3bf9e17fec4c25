"""Image front end (jaxnav.vision): SIFT/ICIMGP + ratio test + RANSAC, triplets, cache, renders.

Oracles:

* real EuRoC images (static MAV, rotors spinning up): matches, inlier ratio, and a
  zero-baseline oracle, the pure-rotation model ``x̄_b ∝ R x̄_a`` (the essential matrix and
  ``recoverPose`` are degenerate without a baseline, so they cannot be the oracle);
* renders of a textured ground plane along a known motion: true ground points reprojected,
  and the trifocal residual of MATH.md §6 at the true poses against the residual of exact
  projections plus known pixel noise;
* synthetic correspondences of a non-planar point cloud for the relative-pose convention.

Numbers quoted in comments were measured on this machine (OpenCV 5.1, 2 shared cores).
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

import jaxnav.vision.features as vfeatures
from jaxnav.camera import PinholeCamera, undistort_radtan
from jaxnav.constraints import trifocal_residual
from jaxnav.datasets import read_euroc_asl
from jaxnav.episodes.features import sequence_frames
from jaxnav.vision import (
    Features,
    Frame,
    FrontEnd,
    FrontEndConfig,
    ICIMGPParams,
    NoMatchesError,
    PairMatch,
    chain_triplets,
    describe_icimgp,
    detect_and_describe,
    downward_R_cn,
    fit_pure_rotation,
    grace_hopper_texture,
    ground_point_of_pixel,
    match_descriptors,
    match_features,
    pad_triplets,
    project_points,
    render_view,
    texture_point_pixel,
    undistort_pixels,
)
from jaxnav.vision import icimgp as ic
from tests.conftest import require_data

CAM = PinholeCamera(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
M_PER_PX = 0.01  # texture pixel = 1 cm; at 3 m height one image pixel covers 1 cm too (no aliasing)
#: Three views of a downward camera: 0.3 m steps, 3.4° yaw per step, tilts of about 1°.
POSES = [
    (downward_R_cn(0.00, 0.02, -0.01), np.array([-0.3, 0.0, 3.0])),
    (downward_R_cn(0.06, -0.01, 0.02), np.array([0.0, 0.1, 3.1])),
    (downward_R_cn(0.12, 0.01, 0.00), np.array([0.3, 0.2, 2.9])),
]


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return grace_hopper_texture()


@pytest.fixture(scope="module")
def renders(texture) -> list[np.ndarray]:
    # 1 grey level of sensor noise, different in every image
    return [
        render_view(texture, M_PER_PX, CAM, R, c, noise_sigma=1.0, rng=np.random.default_rng(k))
        for k, (R, c) in enumerate(POSES)
    ]


EUROC_IMAGES = "euroc_V1_01_easy_micro/MicroEurocDataset/mav0/cam0/data"


@pytest.fixture(scope="module")
def euroc_fronts():
    """One front end per descriptor (in-memory only, shared by the EuRoC tests)."""
    return {}


def _euroc(fronts: dict) -> tuple[list[Frame], PinholeCamera, dict[str, FrontEnd]]:
    """Frames, calibration and shared front ends.  Called in each test's body, not from a
    fixture, so that under ``CI=true`` missing data FAILS the test (tests/conftest.py)."""
    require_data(EUROC_IMAGES)
    seq = read_euroc_asl(require_data("euroc_V1_01_easy_micro/MicroEurocDataset"))
    frames, cam = sequence_frames(seq), seq.camera
    assert len(frames) == 95
    if not fronts:
        fronts.update({d: FrontEnd(FrontEndConfig(descriptor=d), cam, use_cache=False) for d in ("sift", "icimgp")})
    return frames, cam, fronts


# ---------------------------------------------------------------------------------------
# Real EuRoC images (static vehicle)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("descriptor", ["sift", "icimgp"])
@pytest.mark.parametrize("j", [10, 94])
def test_euroc_static_pairs(euroc_fronts, descriptor, j):
    frames, cam, fronts = _euroc(euroc_fronts)
    fe = fronts[descriptor]
    m = fe.match(frames[0], frames[j])
    fa, fb = fe.features(frames[0]), fe.features(frames[j])
    # Measured with 1000 features: 650-725 ratio-test matches (SIFT and ICIMGP alike).  300
    # leaves room for other OpenCV versions; a broken descriptor or index mix-up gives far
    # fewer, because random pairs rarely pass the 0.8 ratio test.
    assert m.n_putative >= 300
    # Measured 0.96-0.97: the scene is textured and static.  0.8 is the brief's bar.
    assert m.inlier_ratio >= 0.8
    # Zero-baseline oracle.  The MAV sits on the ground (GT moves < 2.5 mm, scene 1-5 m
    # away: parallax < 1 px), but the rotors spin up and the camera rotates by up to about
    # 0.25° (about 2 px) over the 95 frames.  So the inliers must fit a pure rotation to
    # the keypoint noise (measured median 0.10-0.31 px) with a small angle (0.04-0.25°).
    R, res = fit_pure_rotation(fa.normalized[m.idx[:, 0]], fb.normalized[m.idx[:, 1]])
    res_px = np.linalg.norm(res * np.array([cam.fx, cam.fy]), axis=1)
    assert np.median(res_px) < 0.5
    assert _angle_deg(R) < 0.5
    if j == 10:
        # 0.5 s apart, little vibration yet: inliers move by a median of 0.41 px
        disp = np.linalg.norm(fb.undistorted[m.idx[:, 1]] - fa.undistorted[m.idx[:, 0]], axis=1)
        assert np.median(disp) < 1.0


def test_euroc_undistortion_agrees_with_jax(euroc_fronts):
    frames, cam, fronts = _euroc(euroc_fronts)
    f = fronts["sift"].features(frames[0])
    sel = np.linspace(0, len(f) - 1, 200).astype(int)
    pix = np.concatenate([f.pixels[sel], [[0.0, 0.0], [751.0, 479.0]]])  # plus the image corners
    xn, uv = undistort_pixels(pix, cam)
    xd = (pix - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    ref = np.asarray(undistort_radtan(xd, np.asarray(cam.distortion)))
    # two independent inverses of the same radtan model (fixed point vs Gauss-Newton): 1e-9
    # normalized = 5e-7 px
    np.testing.assert_allclose(xn, ref, atol=1e-9)
    np.testing.assert_allclose(uv, ref * [cam.fx, cam.fy] + [cam.cx, cam.cy], atol=1e-6)
    # and undistortion matters: EuRoC's cam0 corners move by tens of pixels
    assert np.abs(uv[-1] - pix[-1]).max() > 20


def test_euroc_triplets_and_padding(euroc_fronts):
    frames, cam, fronts = _euroc(euroc_fronts)
    tri = fronts["sift"].triplets(frames[0], frames[10], frames[20])
    assert tri.frame_ids == (frames[0].frame_id, frames[10].frame_id, frames[20].frame_id)
    # measured 474 triplets from about 700 inliers per pair; chaining loses those seen in
    # only two images
    assert tri.count >= 200
    assert tri.info["chained"] >= tri.count >= 0.9 * tri.info["chained"]  # the 1-3 check drops few
    # the two coordinate outputs are the same points: uv = K x̄
    np.testing.assert_allclose(tri.uv, tri.normalized * [cam.fx, cam.fy] + [cam.cx, cam.cy], atol=1e-9)
    uv, mask = tri.padded(1000)
    assert uv.shape == (1000, 3, 2) and mask.sum() == tri.count
    np.testing.assert_array_equal(uv[: tri.count], tri.uv)


# ---------------------------------------------------------------------------------------
# Renders with known truth
# ---------------------------------------------------------------------------------------


def test_render_places_texture_points_at_their_true_pixels():
    # A Gaussian blob in an otherwise black texture; under a general pose its rendered
    # centroid is the true pixel of the blob's centre up to the perspective skew of a blob
    # 3 cm wide (measured 0.01 px), far below any convention error (0.5 px, a flipped axis).
    yy, xx = np.mgrid[:400, :400]
    st = (231.0, 164.0)
    tex = np.clip(200.0 * np.exp(-((xx - st[0]) ** 2 + (yy - st[1]) ** 2) / (2 * 3.0**2)), 0, 255).astype(np.uint8)
    R, c = downward_R_cn(0.3, 0.05, -0.04), np.array([0.2, -0.1, 2.5])
    img = render_view(tex, M_PER_PX, CAM, R, c, border="constant").astype(float)
    v, u = np.mgrid[: CAM.height, : CAM.width]
    centroid = np.array([(img * u).sum(), (img * v).sum()]) / img.sum()
    X, uv = texture_point_pixel(np.array([st]), tex.shape, M_PER_PX, CAM, R, c)
    np.testing.assert_allclose(centroid, uv[0], atol=0.05)
    # the ground point is on z = 0 and the pixel's ray comes back to it
    np.testing.assert_allclose(ground_point_of_pixel(uv, CAM, R, c), X, atol=1e-9)
    # texture north-up: the blob right of and above the texture centre is east and north
    assert X[0, 0] > 0 and X[0, 1] > 0
    with pytest.raises(ValueError, match="above the ground"):
        render_view(tex, M_PER_PX, CAM, R, np.array([0.0, 0.0, -1.0]))
    with pytest.raises(ValueError, match="horizon"):
        render_view(tex, M_PER_PX, CAM, downward_R_cn(0.0, 1.4, 0.0), c)


@pytest.mark.parametrize("tracker", ["sift", "icimgp", "klt"])
def test_render_triplets_satisfy_the_true_geometry(renders, tracker):
    cfg = FrontEndConfig(tracker="klt") if tracker == "klt" else FrontEndConfig(descriptor=tracker)
    fe = FrontEnd(cfg, CAM, use_cache=False)
    frames = [Frame(f"view{k}", image=im) for k, im in enumerate(renders)]
    tri = fe.triplets(*frames)
    # measured 206 (SIFT), 206 (ICIMGP) of about 500 keypoints per 320x240 image, 174 KLT
    # tracks of 276 corners
    assert tri.count >= 100
    # Reprojection: view-1 pixel -> true ground point -> views 2 and 3.  SIFT localizes
    # keypoints to about 0.1 px on these images (measured median 0.11-0.13 px, 95th
    # percentile 0.46 px, mean offset below 0.02 px with precise upscaling); a wrong match or
    # a convention error costs pixels.  KLT detects in view 2 and tracks to views 1 and 3,
    # so the reference is view 2 there (measured median 0.19 / 0.24 px, 95th percentile
    # 0.46 / 0.54 px, mean offset below 0.03 px).
    ref = 1 if tracker == "klt" else 0
    X = ground_point_of_pixel(tri.uv[:, ref], CAM, *POSES[ref])
    for k in {0, 1, 2} - {ref}:
        err = tri.uv[:, k] - project_points(X, CAM, *POSES[k])[0]
        e = np.linalg.norm(err, axis=1)
        assert np.median(e) < 0.3
        assert np.percentile(e, 95) < 1.0
        assert np.all(np.abs(err.mean(axis=0)) < 0.1)  # no systematic pixel-centre offset
    # Trifocal residual (MATH.md §6.2, rows of one feature as one vector) at the true poses.
    # Reference: the same ground points projected exactly into the three views plus
    # N(0, 0.3 px) noise per coordinate.  Measured: the pipeline's median equals that of
    # about 0.08 px noise (0.27e-3 vs 1.03e-3 at 0.3 px), so the bound has a 3.7x margin.
    # With R_cb = I and no lever arm, the "rotations" are the cameras' C_c^n.
    P = np.stack([c for _, c in POSES])
    Rs = np.stack([R for R, _ in POSES])
    h = np.linalg.norm(np.asarray(trifocal_residual(P, Rs, tri.normalized, rows=4)), axis=1)
    rng = np.random.default_rng(7)
    exact = np.stack([project_points(X, CAM, *POSES[k])[0] for k in range(3)], axis=1)
    noisy = exact + rng.normal(0.0, 0.3, exact.shape)
    h_ref = np.linalg.norm(np.asarray(trifocal_residual(P, Rs, (noisy - [CAM.cx, CAM.cy]) / CAM.fx, rows=4)), axis=1)
    assert np.median(h) <= np.median(h_ref)
    # negative control: triplets with view 3 shuffled are off by orders of magnitude
    # (measured 375x), so the residual really sees the correspondences
    bad = tri.normalized.copy()
    bad[:, 2] = bad[rng.permutation(tri.count), 2]
    h_bad = np.linalg.norm(np.asarray(trifocal_residual(P, Rs, bad, rows=4)), axis=1)
    assert np.median(h_bad) > 30 * np.median(h)


def test_icimgp_pair_on_renders(renders):
    cfg = FrontEndConfig(descriptor="icimgp")
    fa, fb = (detect_and_describe(renders[k], cfg, CAM) for k in (0, 1))
    m = match_features(fa, fb, cfg, CAM)
    # measured 320 ratio-test matches, inlier ratio 0.95 (SIFT 0.95 on the same keypoints)
    assert m.n_putative >= 150
    assert m.inlier_ratio >= 0.8
    X = ground_point_of_pixel(fa.undistorted[m.idx[:, 0]], CAM, *POSES[0])
    e = np.linalg.norm(project_points(X, CAM, *POSES[1])[0] - fb.undistorted[m.idx[:, 1]], axis=1)
    assert np.mean(e < 1.5) >= 0.95  # RANSAC inliers are true matches (1 px RANSAC threshold)


def test_icimgp_rotation_convention(texture):
    # 30° relative yaw: the descriptor must follow the keypoint orientation with the sign of
    # ICIMGP.md §2.2.  Measured: 241 correct matches (SIFT 239); with the angle sign flipped, 5.
    pa = (downward_R_cn(0.0), np.array([0.0, 0.0, 3.0]))
    pb = (downward_R_cn(np.radians(30.0)), np.array([0.1, 0.05, 3.0]))
    ia, ib = render_view(texture, M_PER_PX, CAM, *pa), render_view(texture, M_PER_PX, CAM, *pb)

    def n_correct(cfg: FrontEndConfig, flip: bool = False) -> int:
        fa, fb = detect_and_describe(ia, cfg, CAM), detect_and_describe(ib, cfg, CAM)
        da, db = fa.descriptors, fb.descriptors
        if flip:
            da = describe_icimgp(ia, fa.pixels, fa.size, -fa.angle)
            db = describe_icimgp(ib, fb.pixels, fb.size, -fb.angle)
        idx, _ = match_descriptors(da, db, 0.8)
        X = ground_point_of_pixel(fa.undistorted[idx[:, 0]], CAM, *pa)
        e = np.linalg.norm(project_points(X, CAM, *pb)[0] - fb.undistorted[idx[:, 1]], axis=1)
        return int((e < 2.0).sum())

    n_ic = n_correct(FrontEndConfig(descriptor="icimgp"))
    n_sift = n_correct(FrontEndConfig(descriptor="sift"))
    assert n_ic >= 0.8 * n_sift  # ICIMGP.md §5.4
    assert n_correct(FrontEndConfig(descriptor="icimgp"), flip=True) < 0.1 * n_ic


def test_icimgp_brightness_invariance(renders):
    # ICIMGP.md §5.3: image rescaled into [0.2, 0.6] so nothing clips, same keypoints.
    f = detect_and_describe(renders[0], FrontEndConfig(), CAM)
    img = renders[0].astype(np.float32) / 255.0 * 0.4 + 0.2
    d0 = describe_icimgp(img, f.pixels, f.size, f.angle)
    for a, b in [(0.5, 0.2), (0.3, 0.1), (1.5, -0.1)]:
        d1 = describe_icimgp(a * img + b, f.pixels, f.size, f.angle)
        # the intensity block is exactly invariant up to its ε (measured 3e-5 - 1e-4)
        assert np.median(np.linalg.norm(d1[:, :16] - d0[:, :16], axis=1)) <= 0.01
        # the rest only through the 0.005 constant of M / (tri5(M) + 0.005): measured
        # 0.02-0.075, against 0.5 to the nearest other keypoint
        assert np.median(np.linalg.norm(d1 - d0, axis=1)) <= 0.1
        nn = np.argmin(((d1[:, None, :] - d0[None, :, :]) ** 2).sum(-1), axis=1)
        assert np.mean(nn == np.arange(len(d0))) >= 0.99


def test_icimgp_channels_on_ramps():
    p = ICIMGPParams()
    S = p.patch_px + 2 * p.margin_px
    r, c = np.mgrid[:S, :S].astype(np.float32)
    alpha = 0.01
    ramp = alpha * c + 0.1  # gradient along +x: θ = 0, all mass in bin 0
    ch = ic.integral_channels(ramp[None], p)[0]
    np.testing.assert_allclose(ch[0], ramp[p.margin_px : -p.margin_px, p.margin_px : -p.margin_px], atol=1e-6)
    # constant M = α in the core, so tri5(M) = α and Mn = α / (α + 0.005)
    np.testing.assert_allclose(ch[1], alpha / (alpha + p.norm_const), rtol=1e-5)
    np.testing.assert_allclose(ch[2], ch[1], rtol=1e-5)
    assert np.abs(ch[3:]).max() < 1e-6
    # a ramp at φ = 40°: t = 6φ/π = 4/3, mass 2/3 in bin 1, 1/3 in bin 2
    phi = np.radians(40.0)
    ch = ic.integral_channels((alpha * (np.cos(phi) * c + np.sin(phi) * r))[None], p)[0]
    mn = ch[1]
    np.testing.assert_allclose(ch[3] / mn, 2.0 / 3.0, atol=1e-4)
    np.testing.assert_allclose(ch[4] / mn, 1.0 / 3.0, atol=1e-4)
    # on a random patch the six orientation channels sum to Mn
    rnd = np.random.default_rng(0).random((3, S, S)).astype(np.float32)
    ch = ic.integral_channels(rnd, p)
    np.testing.assert_allclose(ch[:, 2:].sum(axis=1), ch[:, 1], rtol=1e-5, atol=1e-6)


def test_icimgp_cells_and_layout():
    x = np.random.default_rng(1).random((5, 8, 32, 32))
    direct = x.reshape(5, 8, 4, 8, 4, 8).mean(axis=(3, 5))
    np.testing.assert_allclose(ic.cell_means(x, 4), direct, atol=1e-12)  # integral-image lookup
    img = (np.random.default_rng(2).random((80, 90)) * 255).astype(np.uint8)
    pts, sizes, angles = np.array([[40.0, 40.0], [1.0, 2.0], [88.0, 79.0]]), np.array([6.0, 3.0, 500.0]), np.zeros(3)
    d = describe_icimgp(img, pts, sizes, angles, ICIMGPParams(patch_px=24, grid=3))
    assert d.shape == (3, 72)  # D = 8 G²
    d = describe_icimgp(img, pts, sizes, angles)  # near the border, larger than the image
    assert d.shape == (3, 128) and d.dtype == np.float32 and d.flags.c_contiguous and np.isfinite(d).all()
    np.testing.assert_array_equal(d, describe_icimgp(img, pts, sizes, angles))  # deterministic
    # ‖d‖ ≤ 1, and close to 1 unless a block is nearly flat (the ε of the intensity block)
    assert np.all(np.linalg.norm(d, axis=1) <= 1 + 1e-6) and np.all(np.linalg.norm(d, axis=1) > 0.99)
    assert describe_icimgp(img, np.zeros((0, 2)), [], []).shape == (0, 128)
    flat = describe_icimgp(np.full((60, 60), 128, np.uint8), pts[:1] * 0 + 30, sizes[:1], angles[:1])
    assert np.isfinite(flat).all() and np.abs(flat).max() < 1e-3  # flat patch: d ≈ 0, never NaN


# ---------------------------------------------------------------------------------------
# Matching, relative pose, chaining, padding
# ---------------------------------------------------------------------------------------


def _synthetic_features(xn: np.ndarray, desc: np.ndarray) -> Features:
    n = len(xn)
    uv = xn * [CAM.fx, CAM.fy] + [CAM.cx, CAM.cy]
    z = np.zeros(n, np.float32)
    return Features(uv, uv, xn, z + 3, z, z, z.astype(np.int32), desc.astype(np.float32), "sift")


def test_relative_pose_convention_on_a_non_planar_scene():
    # For a plane (the renders) the five-point E has a twin solution and recoverPose may
    # return it (measured on the renders: 6° off); a 3D point cloud has none.
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1.5, 1.5, (300, 2)), rng.uniform(0.0, 1.5, 300)]
    (Ra, ca), (Rb, cb) = POSES[0], POSES[1]
    ua, ub = project_points(X, CAM, Ra, ca)[0], project_points(X, CAM, Rb, cb)[0]
    ua, ub = ua + rng.normal(0, 0.3, ua.shape), ub + rng.normal(0, 0.3, ub.shape)
    desc = rng.normal(size=(300, 128))
    outl = np.arange(0, 300, 10)  # 10 % wrong correspondences
    ub[outl] = ub[np.roll(outl, 1)]
    fa = _synthetic_features((ua - [CAM.cx, CAM.cy]) / CAM.fx, desc)
    fb = _synthetic_features((ub - [CAM.cx, CAM.cy]) / CAM.fx, desc + 0.01 * rng.normal(size=desc.shape))
    m = match_features(fa, fb, FrontEndConfig(), CAM)
    assert m.n_putative == 300
    # 270 true correspondences with 0.3 px noise against a 1 px threshold: measured 267
    # inliers, one of the 30 outliers accepted (it happened to lie near its epipolar line)
    assert 255 <= m.n_inliers <= 275
    assert np.isin(outl, m.idx[:, 0]).sum() <= 3
    # X_b = R_ba X_a + t_ba with R_ba = R_bᵀ R_a, t_ba ∝ R_bᵀ (c_a − c_b).  Measured errors
    # 0.36° and 0.8°.  The relative rotation is 3.6°, so a transposed R would be off by about
    # 7°, and a swapped pair would flip t by about 180°; the bounds sit between.
    assert _angle_deg(m.R_ba.T @ (Rb.T @ Ra)) < 1.0
    t_true = Rb.T @ (ca - cb)
    assert np.degrees(np.arccos(m.t_ba @ t_true / np.linalg.norm(t_true))) < 5.0


def test_ratio_test_and_cross_check():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    b = np.concatenate([a[:40] + 0.01, rng.normal(size=(10, 128))]).astype(np.float32)
    b[5] = b[4] + 1e-3  # a[4] has two near-identical candidates: the ratio test must drop it
    idx, d = match_descriptors(a, b, 0.8)
    assert 4 not in idx[:, 0] and {0, 1, 2, 3, 6} <= set(idx[:, 0].tolist())
    assert np.all(idx[idx[:, 0] < 40, 1] == idx[idx[:, 0] < 40, 0])
    # cross check: a3[0] and a3[1] both have b3[0] as their clear nearest neighbour (the
    # ratio test passes both), but b3[0]'s nearest neighbour in a3 is a3[0] only
    p = a[0]
    a3 = np.stack([p, p + 0.05]).astype(np.float32)
    b3 = np.stack([p + 0.02, a[1], a[2]]).astype(np.float32)
    assert match_descriptors(a3, b3, 0.8)[0].tolist() == [[0, 0], [1, 0]]
    assert match_descriptors(a3, b3, 0.8, cross_check=True)[0].tolist() == [[0, 0]]
    assert match_descriptors(a[:0], b, 0.8)[0].shape == (0, 2)
    assert match_descriptors(a, b[:1], 0.8)[0].shape == (0, 2)


def test_chaining_joins_on_view2_locations_and_drops_ambiguity():
    xn = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.1]])
    f = _synthetic_features(xn, np.zeros((5, 128)))
    # view 2 keypoints 3 and 4 are SIFT orientation duplicates (same position)
    px2 = f.pixels.copy()
    px2[4] = px2[3]
    f2 = Features(px2, px2, xn, f.size, f.angle, f.response, f.octave, f.descriptors, "sift")
    d = np.zeros(4, np.float32)
    # 1->2: 0-0, 1-1, 2-3 ; 3-1 makes view-2 keypoint 1 ambiguous
    m12 = PairMatch(np.array([[0, 0], [1, 1], [2, 3], [3, 1]]), d, 4, "essential")
    # 2->3: 0-0, 1-1, 4-2 (the duplicate of 3)
    m23 = PairMatch(np.array([[0, 0], [1, 1], [4, 2]]), d[:3], 3, "essential")
    tri = chain_triplets((f, f2, f), m12, m23, FrontEndConfig(verify_13=False), CAM)
    assert sorted(map(tuple, tri.keypoint_idx.tolist())) == [(0, 0, 0), (2, 3, 2)]
    assert tri.info["chained"] == 2


def test_klt_tracks_on_renders(renders):
    """Forward-backward KLT from view 1 to view 2 of the renders against the true motion."""
    from jaxnav.vision.klt import KLTParams, detect_corners, track_fb

    p = KLTParams()
    c = detect_corners(renders[0], p)
    assert 100 <= len(c) <= p.max_corners
    # the per-cell cap spreads corners: no cell of the 8 x 5 grid holds more than its share
    cell = (c[:, 0] * 8 // CAM.width).astype(int) * 5 + (c[:, 1] * 5 // CAM.height).astype(int)
    assert np.bincount(cell).max() <= -(-p.max_corners // 40)
    pb, ok, fb = track_fb(renders[0], renders[1], c, p)
    # measured 0.77 kept: the 30 px shift takes about 10 % of the corners out of the image,
    # the 3.4° yaw and 3 % scale change fail the forward-backward check of some more
    assert ok.mean() > 0.6 and np.all(fb[ok] < p.fb_threshold_px)
    X = ground_point_of_pixel(c[ok].astype(np.float64), CAM, *POSES[0])
    e = np.linalg.norm(pb[ok] - project_points(X, CAM, *POSES[1])[0], axis=1)
    # LK on 1-grey-level noise: sub-pixel (a convention error, e.g. a half-pixel shift, or a
    # lost track costs 0.5 px and more)
    assert np.median(e) < 0.3 and np.percentile(e, 95) < 1.0
    # a blank middle view has no corners: the triplet says so
    fe = FrontEnd(FrontEndConfig(tracker="klt"), CAM, use_cache=False)
    blank = Frame("blank", image=np.full((240, 320), 90, np.uint8))
    with pytest.raises(NoMatchesError, match="'blank'.*no corners"):
        fe.triplets(Frame("a", image=renders[0]), blank, Frame("c", image=renders[2]))


def test_spread_order_fills_every_cell_first():
    from jaxnav.vision.triplets import spread_order

    rng = np.random.default_rng(3)
    # 50 points crowded in the top-left cell (the best scores) and one in each of 3 others
    pts = np.concatenate([rng.uniform(0, 20, (50, 2)), [[300.0, 10.0], [10.0, 230.0], [300.0, 230.0]]])
    score = np.concatenate([np.arange(50.0), [100.0, 101.0, 102.0]])
    order = spread_order(pts, score, (320, 240), grid=(4, 3))
    assert sorted(order.tolist()) == list(range(53))
    # round one: the best of each of the 4 occupied cells, in score order; then the crowd
    assert order[:4].tolist() == [0, 50, 51, 52]
    assert order[4:].tolist() == list(range(1, 50))
    # one cell: plain score order
    np.testing.assert_array_equal(spread_order(pts, score, (320, 240), grid=(1, 1)), np.argsort(score))
    uv = np.repeat(pts[:, None, :], 3, axis=1)
    out, mask = pad_triplets(uv, 4, score, spread=(pts, (320, 240), (4, 3)))
    np.testing.assert_array_equal(out[:, 1], pts[[0, 50, 51, 52]])
    assert mask.all()


def test_pad_triplets_keeps_the_best():
    uv = np.arange(5 * 6, dtype=float).reshape(5, 3, 2)
    out, mask = pad_triplets(uv, 3, score=np.array([5.0, 1.0, 4.0, 2.0, 3.0]))
    np.testing.assert_array_equal(out, uv[[1, 3, 4]])  # the 3 best, in their original order
    assert mask.all()
    out, mask = pad_triplets(uv[:0], 4)
    assert out.shape == (4, 3, 2) and not mask.any() and np.isfinite(out).all()


# ---------------------------------------------------------------------------------------
# No matches, cache
# ---------------------------------------------------------------------------------------


def test_blank_frame_gives_a_clear_error_or_an_empty_mask(renders):
    fe = FrontEnd(FrontEndConfig(), CAM, use_cache=False)
    frames = [Frame("a", image=renders[0]), Frame("blank", image=np.full((240, 320), 90, np.uint8)),
              Frame("c", image=renders[2])]  # fmt: skip
    with pytest.raises(NoMatchesError, match="'blank'.*no keypoints") as err:
        fe.triplets(*frames)
    assert "blank" in err.value.frame_ids
    uv, mask, count = fe.triplets_padded(*frames, m_max=64)
    assert count == 0 and uv.shape == (64, 3, 2) and not mask.any() and np.isfinite(uv).all()
    tri = fe.triplets(*frames, strict=False)
    assert tri.count == 0 and "no keypoints" in tri.reason and tri.padded(8)[1].sum() == 0
    # a pair with keypoints but nothing in common: pair-level error naming both frames
    noise = (np.random.default_rng(5).random((240, 320)) * 255).astype(np.uint8)
    with pytest.raises(NoMatchesError, match=r"pair 1-2 \('a', 'noise'\): no inlier matches"):
        fe.triplets(frames[0], Frame("noise", image=noise), frames[2])


def test_disk_cache_skips_the_image_work(renders, tmp_path, monkeypatch):
    paths = []
    for k, im in enumerate(renders):
        p = tmp_path / "images" / f"{k:03d}.png"
        p.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(p), im)
        paths.append(p)
    frames = [Frame(p.stem, path=p) for p in paths]
    cache = tmp_path / "cache"
    fe1 = FrontEnd(FrontEndConfig(), CAM, dataset="render", cache_dir=cache)
    t1 = fe1.triplets(*frames)
    assert fe1.detector_calls == 3 and fe1.cache is not None and fe1.cache.writes == 4  # 3 features + 1 triplets

    # second run, new object, same folder: no detector call and no image read at all
    def boom(*a, **k):
        raise AssertionError("image work on a cache hit")

    with monkeypatch.context() as mp:
        mp.setattr(vfeatures, "detect_and_describe", boom)
        mp.setattr(cv2, "imread", boom)
        fe2 = FrontEnd(FrontEndConfig(), CAM, dataset="render", cache_dir=cache)
        t2 = fe2.triplets(*frames)
    assert fe2.detector_calls == 0
    np.testing.assert_array_equal(t2.uv, t1.uv)
    np.testing.assert_array_equal(t2.keypoint_idx, t1.keypoint_idx)
    assert t2.info == t1.info and t2.frame_ids == t1.frame_ids

    # a matching parameter changes the triplets key but not the features key
    fe3 = FrontEnd(FrontEndConfig(ratio=0.7), CAM, dataset="render", cache_dir=cache)
    assert fe3.triplets(*frames).count <= t1.count and fe3.detector_calls == 0
    # a detector parameter changes both
    fe4 = FrontEnd(FrontEndConfig(n_features=400), CAM, dataset="render", cache_dir=cache)
    fe4.triplets(*frames)
    assert fe4.detector_calls == 3
    # a touched image file (new mtime) is processed again, the others come from the cache
    st = os.stat(paths[1])
    os.utime(paths[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    fe5 = FrontEnd(FrontEndConfig(), CAM, dataset="render", cache_dir=cache)
    fe5.triplets(*frames)
    assert fe5.detector_calls == 1
    # another dataset name is another key
    fe6 = FrontEnd(FrontEndConfig(), CAM, dataset="other", cache_dir=cache)
    fe6.triplets(*frames)
    assert fe6.detector_calls == 3
    # a corrupt entry is a miss, not a crash
    for p in (cache / "render").glob("triplets-*.npz"):
        p.write_bytes(b"not a zip")
    fe7 = FrontEnd(FrontEndConfig(), CAM, dataset="render", cache_dir=cache)
    np.testing.assert_array_equal(fe7.triplets(*frames).uv, fe5.triplets(*frames).uv)
