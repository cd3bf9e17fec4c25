"""Trifocal, three-view and epipolar constraints and their Jacobians (MATH.md §5-8, §11, §13 items 1-9)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnav import epipolar_residual, measurement_jacobians, threeview_residual, trifocal_residual
from jaxnav.constraints.common import homogeneous
from jaxnav.constraints.jacobians import (
    epipolar_jacobians_analytic,
    threeview_jacobians_analytic,
    trifocal_jacobians_analytic,
)
from jaxnav.constraints.trifocal import (
    navigation_cameras,
    point_point_point,
    tensor_from_poses,
    transfer_point,
    trifocal_residual_indelman_form,
    trifocal_tensor,
    trilinearities,
)
from jaxnav.rotations import skew, so3_exp
from tests.geometry import config, rot

TRI4 = jax.jit(lambda p, C, y, Rcb, lev: trifocal_residual(p, C, y, R_cb=Rcb, lever_arm=lev, rows=4))
TRI3 = jax.jit(lambda p, C, y, Rcb, lev: trifocal_residual(p, C, y, R_cb=Rcb, lever_arm=lev, rows=3))
TV = jax.jit(lambda p, C, y, Rcb, lev: threeview_residual(p, C, y, R_cb=Rcb, lever_arm=lev))
EP13 = jax.jit(lambda p, C, y, Rcb, lev: epipolar_residual(p, C, y, R_cb=Rcb, lever_arm=lev, views=(1, 3)))


def _hx(y):
    return homogeneous(jnp.asarray(y))


# ---- item 1: noise-free zero --------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_noise_free_residuals_vanish(seed):
    p, C, Rcb, lev, _, y = config(seed, n=20)
    for f in (TRI4, TRI3, TV, EP13):
        assert float(jnp.abs(f(p, C, y, Rcb, lev)).max()) < 1e-12
    for views in ((1, 2), (2, 3)):
        r = epipolar_residual(p, C, y, R_cb=Rcb, lever_arm=lev, views=views)
        assert float(jnp.abs(r).max()) < 1e-12


def test_simulated_keyframe_triplets_satisfy_all_constraints(short_world):
    w, _ = short_world
    s = w.schedule
    k = int(np.nonzero(s.seq_valid)[0][3])
    kfs = [s.seq_idx[k][0], s.seq_idx[k][1], k]
    imu = s.kf_imu[kfs]
    slots = s.seq_slots[k][s.seq_mask[k]]
    uv = np.stack([w.obs_uv[s.kf_frame[kf], slots[:, v]] for v, kf in enumerate(kfs)], axis=1)
    y = np.asarray(w.camera.pixel_to_normalized(uv))
    args = (w.p[imu], w.C[imu], y, w.R_cb, w.lever_arm)
    scale = float(np.linalg.norm(w.p[imu[2]] - w.p[imu[0]]))  # residuals are linear in baselines
    for f in (TRI4, TRI3, TV, EP13):
        assert float(jnp.abs(f(*args)).max()) < 1e-12 * max(1.0, scale)
    # one pixel of error in view 3 makes them clearly non-zero
    y2 = y.copy()
    y2[:, 2, 0] += 1.0 / w.camera.fx
    assert float(jnp.abs(TRI3(w.p[imu], w.C[imu], y2, w.R_cb, w.lever_arm)).max()) > 1e-6


# ---- item 2: tensor consistency ------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_canonical_tensor_equals_determinant_formula(seed):
    p, C, Rcb, lev, _, y = config(seed)
    T = tensor_from_poses(p, C, Rcb, lev)
    P = navigation_cameras(p, C, Rcb, lev)
    np.testing.assert_allclose(np.asarray(trifocal_tensor(P[0], P[1], P[2])), np.asarray(T), atol=1e-12)
    # the determinant formula scales by det H under a common right-multiplication
    H = np.eye(4)
    H[:3, :3] = rot(np.random.default_rng(seed), 1.0) * 1.7
    H[:3, 3] = [0.3, -1.0, 2.0]
    TH = trifocal_tensor(P[0] @ H, P[1] @ H, P[2] @ H)
    np.testing.assert_allclose(np.asarray(TH), np.linalg.det(H) * np.asarray(T), atol=1e-11)
    # with P1 = [I|0]: T_i = a_i b4ᵀ − a4 b_iᵀ
    A, a4, B, b4 = (np.asarray(P[1][:, :3]), np.asarray(P[1][:, 3]), np.asarray(P[2][:, :3]), np.asarray(P[2][:, 3]))
    T0 = np.asarray(trifocal_tensor(np.eye(3, 4), P[1], P[2]))
    for i in range(3):
        np.testing.assert_allclose(T0[i], np.outer(A[:, i], b4) - np.outer(a4, B[:, i]), atol=1e-12)
    # incidence: the nine point-point-point trilinearities vanish; transfer returns x''
    x = _hx(y)
    assert float(jnp.abs(point_point_point(T, x[:, 0], x[:, 1], x[:, 2])).max()) < 1e-12
    np.testing.assert_allclose(np.asarray(transfer_point(T, x[:, 0], x[:, 1])), np.asarray(x[:, 2]), atol=1e-10)
    vertical = jnp.stack([jnp.ones(len(y)), jnp.zeros(len(y)), -x[:, 1, 0]], -1)
    np.testing.assert_allclose(
        np.asarray(transfer_point(T, x[:, 0], x[:, 1], vertical)), np.asarray(x[:, 2]), atol=1e-9
    )


# ---- item 3: global form = tensor form -------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-4, 1e-1))
def test_global_form_equals_tensor_form_and_indelman_form(seed, noise):
    p, C, Rcb, lev, _, y = config(seed)
    yn = y + np.random.default_rng(seed + 1).normal(size=y.shape) * noise
    h = TRI4(p, C, yn, Rcb, lev)
    x = _hx(yn)
    tl = trilinearities(tensor_from_poses(p, C, Rcb, lev), x[:, 0], x[:, 1], x[:, 2])
    scale = float(jnp.abs(h).max())
    np.testing.assert_allclose(np.asarray(h), np.asarray(tl), atol=1e-12 * max(scale, 1.0))
    ind = trifocal_residual_indelman_form(p, C, yn, R_cb=Rcb, lever_arm=lev)
    np.testing.assert_allclose(np.asarray(h), np.asarray(ind), atol=1e-12 * max(scale, 1.0))


# ---- item 4: invariances ---------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_invariances(seed):
    p, C, Rcb, lev, _, y = config(seed)
    yn = y + np.random.default_rng(seed).normal(size=y.shape) * 1e-2
    rng = np.random.default_rng(seed + 7)
    for f in (TRI4, TRI3, TV):
        h = np.asarray(f(p, C, yn, Rcb, lev))
        tol = 1e-11 * max(1.0, np.abs(h).max())
        shifted = np.asarray(f(p + rng.normal(size=3) * 10, C, yn, Rcb, lev))
        np.testing.assert_allclose(shifted, h, atol=tol)
        Q = rot(rng)
        rotated = np.asarray(f(p @ Q.T, np.einsum("ij,kjl->kil", Q, C), yn, Rcb, lev))
        np.testing.assert_allclose(rotated, h, atol=tol)
    # scaling every baseline by α scales the rows by α (ℓ = 0; MATH §6.4 item 3)
    p0, C0, Rcb0, _, _, y0 = config(seed, lever=False)
    yn0 = y0 + np.random.default_rng(seed).normal(size=y0.shape) * 1e-2
    alpha = 2.5
    ps = p0[0] + alpha * (p0 - p0[0])
    for f in (TRI4, TRI3):
        h = np.asarray(f(p0, C0, yn0, Rcb0, np.zeros(3)))
        np.testing.assert_allclose(
            np.asarray(f(ps, C0, yn0, Rcb0, np.zeros(3))), alpha * h, atol=1e-11 * max(1.0, np.abs(h).max())
        )


# ---- item 5: pixel versus normalized --------------------------------------------------------


def test_pixel_rows_are_scaled_normalized_rows():
    p, C, Rcb, lev, _, y = config(3)
    yn = y + np.random.default_rng(0).normal(size=y.shape) * 1e-2
    fx, fy, cx, cy = 450.0, 430.0, 320.0, 240.0
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    uv = np.stack([fx * yn[..., 0] + cx, fy * yn[..., 1] + cy], -1)
    hp = np.asarray(trifocal_residual(p, C, uv, R_cb=Rcb, lever_arm=lev, rows=4, K=K))
    hn = np.asarray(TRI4(p, C, yn, Rcb, lev))
    f = np.array([fx, fy])
    factor = np.linalg.det(K) * np.array([f[a] * f[b] for a in range(2) for b in range(2)])
    np.testing.assert_allclose(hp, hn * factor, rtol=1e-9, atol=1e-9 * np.abs(hp).max())


# ---- item 6: the sufficiency lemma -----------------------------------------------------------


def test_lemma_trifocal_zero_implies_threeview_zero_and_counterexample():
    for seed in range(5):
        p, C, Rcb, lev, _, y = config(seed)
        assert float(jnp.abs(TRI4(p, C, y, Rcb, lev)).max()) < 1e-12
        assert float(jnp.abs(TV(p, C, y, Rcb, lev)).max()) < 1e-12
        d = np.random.default_rng(seed).normal(size=y.shape)
        ratios = []
        for eps in (1e-2, 1e-3, 1e-4):  # near-consistent data: both go to zero together, linearly
            t = float(jnp.abs(TRI4(p, C, y + eps * d, Rcb, lev)).max())
            v = float(jnp.abs(TV(p, C, y + eps * d, Rcb, lev)).max())
            ratios.append((t, v))
        for (t1, v1), (t2, v2) in zip(ratios, ratios[1:], strict=False):
            assert 7 < t1 / t2 < 13 and 7 < v1 / v2 < 13
    # counterexample: the landmark on the line c1 c2, x'' arbitrary
    p, C, Rcb, lev, _, y = config(11, n=1, lever=False)
    R = np.einsum("kij,jl->kil", C, Rcb)
    c = p
    X = c[0] + 1.7 * (c[1] - c[0])
    yc = np.zeros((1, 3, 2))
    for k in range(2):
        Xc = R[k].T @ (X - c[k])
        yc[0, k] = Xc[:2] / Xc[2]
    yc[0, 2] = [0.123, -0.321]
    h = float(jnp.abs(TRI4(p, C, yc, Rcb, np.zeros(3))).max())
    r = np.asarray(TV(p, C, yc, Rcb, np.zeros(3)))[0]
    assert h < 1e-12 and abs(r[1]) > 1e-3  # r_23 ≠ 0 although every h_ab vanishes


# ---- item 7: rank ----------------------------------------------------------------------------


def test_four_rows_have_rank_three_and_projection_fixes_it():
    for seed in range(4):
        p, C, Rcb, lev, _, y = config(seed, n=5)
        H1, H2, H3, D = measurement_jacobians(trifocal_residual, p, C, y, R_cb=Rcb, lever_arm=lev, rows=4)
        for i in range(5):
            J = np.concatenate([H1[i][:, [0, 1, 2, 6, 7, 8]], H2[i][:, [0, 1, 2, 6, 7, 8]],
                                H3[i][:, [0, 1, 2, 6, 7, 8]], D[i]], axis=1)  # fmt: skip
            s = np.linalg.svd(J, compute_uv=False)
            assert s[3] / s[0] < 1e-9 and s[2] / s[0] > 1e-4
            sd = np.linalg.svd(np.asarray(D[i]), compute_uv=False)
            assert sd[3] / sd[0] < 1e-9
        _, _, _, D3 = measurement_jacobians(trifocal_residual, p, C, y, R_cb=Rcb, lever_arm=lev, rows=3)
        for i in range(5):
            s3 = np.linalg.svd(np.asarray(D3[i]), compute_uv=False)
            assert s3.shape == (3,) and s3[2] / s3[0] > 1e-4


# ---- item 8: Jacobians -----------------------------------------------------------------------


def _fd_jacobians(residual, p, C, y, eps=1e-6, **kw):
    """Central finite differences in the §2.2 perturbation (δp, φ) and in y."""
    n = y.shape[0]
    rows = np.asarray(residual(p, C, y, **kw)).shape[1]
    H = np.zeros((3, n, rows, 15))
    for k in range(3):
        for j, col in enumerate([0, 1, 2, 6, 7, 8]):
            dp = np.zeros((3, 3))
            phi = np.zeros((3, 3))
            if j < 3:
                dp[k, j] = eps
            else:
                phi[k, j - 3] = eps
            plus = residual(p + dp, np.asarray(so3_exp(phi)) @ C, y, **kw)
            minus = residual(p - dp, np.asarray(so3_exp(-phi)) @ C, y, **kw)
            H[k, :, :, col] = (np.asarray(plus) - np.asarray(minus)) / (2 * eps)
    D = np.zeros((n, rows, 6))
    for v in range(3):
        for a in range(2):
            dy = np.zeros_like(y)
            dy[:, v, a] = eps
            D[:, :, 2 * v + a] = (
                np.asarray(residual(p, C, y + dy, **kw)) - np.asarray(residual(p, C, y - dy, **kw))
            ) / (2 * eps)
    return H[0], H[1], H[2], D


def _jacrev(residual, p, C, y, **kw):
    def f(delta, yy):
        return residual(p + delta[:, :3], so3_exp(delta[:, 3:]) @ C, yy, **kw)

    Jd, Jy = jax.jacrev(f, argnums=(0, 1))(jnp.zeros((3, 6)), jnp.asarray(y))
    n, rows = Jd.shape[:2]
    H = np.zeros((3, n, rows, 15))
    for k in range(3):
        idx = np.arange(n)
        H[k][..., [0, 1, 2]] = np.asarray(Jd[:, :, k, :3])
        H[k][..., [6, 7, 8]] = np.asarray(Jd[:, :, k, 3:])
    D = np.asarray(Jy)[idx, :, idx].reshape(n, rows, 6)
    return H[0], H[1], H[2], D


CASES = {
    "random": dict(seed=1, baseline=1.0),
    "tiny baseline": dict(seed=2, baseline=1e-3),
}


def _configs():
    out = {}
    for name, kw in CASES.items():
        p, C, Rcb, lev, X, y = config(kw["seed"], n=6, baseline=kw["baseline"])
        out[name] = (p, C, Rcb, lev, y + np.random.default_rng(0).normal(size=y.shape) * 1e-2)
    # landmark near the c1-c2 baseline
    p, C, Rcb, lev, X, y = config(4, n=6)
    R = np.einsum("kij,jl->kil", C, Rcb)
    c = p + np.einsum("kij,j->ki", C, lev)
    Xb = c[0] + 1.5 * (c[1] - c[0]) + 1e-3
    for k in range(3):
        Xc = R[k].T @ (Xb - c[k])
        y[0, k] = Xc[:2] / Xc[2]
    out["landmark near baseline"] = (p, C, Rcb, lev, y + 1e-3)
    # collinear camera centres (straight flight)
    p, C, Rcb, lev, X, y = config(5, n=6, lever=False)
    p = np.stack([p[0], p[0] + [1.0, 0.2, 0.0], p[0] + [2.5, 0.5, 0.0]])
    out["collinear centres"] = (p, C, Rcb, lev, y + 1e-2)
    return out


@pytest.mark.parametrize("case", list(_configs()))
@pytest.mark.parametrize("which", ["trifocal", "threeview", "epipolar"])
def test_jacobians_autodiff_analytic_fd(case, which):
    p, C, Rcb, lev, y = _configs()[case]
    if which == "trifocal":
        res, an, kw = trifocal_residual, trifocal_jacobians_analytic, dict(rows=4)
    elif which == "threeview":
        res, an, kw = threeview_residual, threeview_jacobians_analytic, {}
    else:
        res, an, kw = epipolar_residual, epipolar_jacobians_analytic, dict(views=(2, 3))
    fwd = measurement_jacobians(res, p, C, y, R_cb=Rcb, lever_arm=lev, **kw)
    ana = an(p, C, y, R_cb=Rcb, lever_arm=lev, **({"views": (2, 3)} if which == "epipolar" else {}))
    rev = _jacrev(res, p, C, y, R_cb=Rcb, lever_arm=lev, **kw)
    # the library's own reverse mode (what the update takes for a feature at its own point)
    lib_rev = measurement_jacobians(res, p, C, y, R_cb=Rcb, lever_arm=lev, reverse=True, **kw)
    fd = _fd_jacobians(lambda pp, CC, yy, **k: np.asarray(res(pp, CC, yy, **k)), p, C, y, R_cb=Rcb, lever_arm=lev, **kw)
    for a, b, r, lr, f in zip(fwd, ana, rev, lib_rev, fd, strict=True):
        a, b, r, lr = np.asarray(a), np.asarray(b), np.asarray(r), np.asarray(lr)
        scale = max(np.abs(b).max(), 1e-300)
        assert np.abs(a - b).max() <= 1e-9 * scale + 1e-15
        assert np.abs(a - r).max() <= 1e-12 * scale + 1e-15
        assert np.abs(a - lr).max() <= 1e-12 * scale + 1e-15
        # central differences, step 1e-6: truncation ~1e-12 |h'''|, rounding ~1e-10 |h|
        assert np.abs(a - f).max() <= 1e-6 * scale + 1e-9
        assert np.all(a[..., 3:6] == 0) and np.all(a[..., 9:15] == 0) if a.shape[-1] == 15 else True
    H1, H2, H3, _ = fwd
    # MATH §11.5: Σ_k H_p,k = 0 and Σ_k (H_φ,k − H_p,k [p̂_k]_×) = 0, exactly
    Hp = [np.asarray(H)[..., 0:3] for H in fwd[:3]]
    Hphi = [np.asarray(H)[..., 6:9] for H in fwd[:3]]
    scale = max(np.abs(np.asarray(H1)).max(), np.abs(np.asarray(H3)).max())
    assert np.abs(sum(Hp)).max() <= 1e-12 * scale
    rot_id = sum(Hphi[k] - Hp[k] @ np.asarray(skew(p[k])) for k in range(3))
    assert np.abs(rot_id).max() <= 1e-12 * scale * max(1.0, np.abs(p).max())


def test_masked_features_have_zero_jacobians():
    p, C, Rcb, lev, _, y = config(0, n=4)
    mask = np.array([True, False, True, False])
    H1, _, H3, D = measurement_jacobians(trifocal_residual, p, C, y, R_cb=Rcb, lever_arm=lev, mask=mask)
    assert np.all(np.asarray(H1)[~mask] == 0) and np.all(np.asarray(D)[~mask] == 0)
    assert np.abs(np.asarray(H3)[mask]).max() > 0
    assert H1.shape == (4, 3, 15) and D.shape == (4, 3, 6)


# ---- item 9: scale observability -------------------------------------------------------------


def test_trifocal_sees_scale_that_epipolar_does_not():
    p, C, Rcb, _, _, y = config(6, lever=False)
    lev = np.zeros(3)
    u = (p[2] - p[0]) / np.linalg.norm(p[2] - p[0])
    eps = 1e-4
    p2 = p.copy()
    p2[2] += eps * u
    dt = np.abs(np.asarray(TRI4(p2, C, y, Rcb, lev))).max()
    de = np.abs(np.asarray(EP13(p2, C, y, Rcb, lev))).max()
    assert dt > 1e-2 * eps  # first order in eps
    assert de < 1e-12


# ---- OpenCV: a check that does not trust jaxnav's camera code ---------------------------------


def test_constraints_vanish_on_opencv_projections():
    rng = np.random.default_rng(42)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = rng.uniform([-2, -2, 6], [2, 2, 10], (25, 3))
    rvecs = [rng.normal(size=3) * 0.1 for _ in range(3)]
    tvecs = [rng.normal(size=3) * 0.7 for _ in range(3)]
    uv = np.stack(
        [cv2.projectPoints(X, r, t, K, np.zeros(5))[0][:, 0, :] for r, t in zip(rvecs, tvecs, strict=True)], 1
    )
    # world-to-camera [R | t] -> camera-to-n rotation Rᵀ, centre −Rᵀ t (body = camera here)
    Rwc = [cv2.Rodrigues(r)[0] for r in rvecs]
    C = np.stack([R.T for R in Rwc])
    p = np.stack([-R.T @ t for R, t in zip(Rwc, tvecs, strict=True)])
    y = np.stack([(uv[..., 0] - 320) / 500.0, (uv[..., 1] - 240) / 500.0], -1)
    I3, z = np.eye(3), np.zeros(3)
    T = trifocal_tensor(*[K @ np.c_[R, t] for R, t in zip(Rwc, tvecs, strict=True)])
    u = homogeneous(jnp.asarray(uv))
    tl = trilinearities(T, u[:, 0], u[:, 1], u[:, 2])
    assert float(jnp.abs(tl).max()) < 1e-9 * float(jnp.abs(T).max()) * 640**2
    for f in (TRI4, TRI3, TV):
        assert float(jnp.abs(f(p, C, y, I3, z)).max()) < 1e-12
    uv2 = uv.copy()
    uv2[3, 2, 1] += 1.0  # one pixel
    y2 = np.stack([(uv2[..., 0] - 320) / 500.0, (uv2[..., 1] - 240) / 500.0], -1)
    assert float(jnp.abs(TRI3(p, C, y2, I3, z)[3]).max()) > 1e-5
    assert float(jnp.abs(trilinearities(T, *(homogeneous(jnp.asarray(uv2))[:, v] for v in range(3)))[3]).max()) > 1e-3


# ---- gradients at degenerate inputs ---------------------------------------------------------


def test_gradients_finite_at_degenerate_inputs():
    """No NaN in the gradients at degenerate inputs; with no motion at all every baseline is
    exactly zero, so every residual is exactly zero and so is the gradient of its square."""
    p, C, Rcb, lev, _, y = config(7, n=4)
    degenerate = [
        (np.repeat(p[:1], 3, axis=0), np.repeat(C[:1], 3, axis=0), y, True),  # no motion at all
        (p, C, np.zeros_like(y), False),  # every point at the principal point
    ]
    for pp, CC, yy, static in degenerate:
        for rows in (3, 4):

            def loss(pp, CC, yy, rows=rows):
                return jnp.sum(trifocal_residual(pp, CC, yy, R_cb=Rcb, lever_arm=lev, rows=rows) ** 2)

            grads = jax.grad(loss, argnums=(0, 1, 2))(jnp.asarray(pp), jnp.asarray(CC), jnp.asarray(yy))
            assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
            if static:
                assert all(bool(jnp.all(g == 0.0)) for g in grads), rows
        for res in (threeview_residual, epipolar_residual):

            def loss2(pp, CC=CC, yy=yy, res=res):
                return jnp.sum(res(pp, CC, yy, R_cb=Rcb, lever_arm=lev) ** 2)

            g = jax.grad(loss2)(jnp.asarray(pp))
            assert bool(jnp.all(jnp.isfinite(g)))
            if static:
                assert bool(jnp.all(g == 0.0)), res.__name__


def test_bad_arguments():
    p, C, Rcb, lev, _, y = config(0, n=2)
    with pytest.raises(ValueError, match="rows must be 3 or 4"):
        trifocal_residual(p, C, y, rows=5)
    with pytest.raises(ValueError, match="views"):
        epipolar_residual(p, C, y, views=(2, 2))
