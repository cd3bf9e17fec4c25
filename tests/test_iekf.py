"""The structured (whitened information) IEKF update against the dense textbook Kalman update
(MATH.md §9, §13 item 13)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.iekf import (
    chi2_gate,
    effective_noise,
    information_posterior,
    information_sums,
    leave_one_out_nis,
    lower_solve,
    small_cholesky,
    structured_update,
    whiten,
)
from jaxnav.stats import nees_band
from tests.reference.dense import dense_update

UPDATE = jax.jit(structured_update, static_argnames=())


def _problem(seed: int, N: int = 40, r: int = 3, n: int = 27):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + 0.1 * np.eye(n)
    H = rng.normal(size=(N, r, n))
    B = rng.normal(size=(N, r, r))
    R = np.einsum("fij,fkj->fik", B, B) + 0.5 * np.eye(r)
    z = rng.normal(size=(N, r))
    return P, H, z, R


def test_small_cholesky_and_solve_match_numpy():
    _, _, _, R = _problem(0, N=10, r=4)
    L = np.asarray(small_cholesky(jnp.asarray(R)))
    np.testing.assert_allclose(L, np.linalg.cholesky(R), rtol=1e-12, atol=1e-14)
    B = np.random.default_rng(1).normal(size=(10, 4, 5))
    np.testing.assert_allclose(
        np.asarray(lower_solve(jnp.asarray(L), jnp.asarray(B))), np.linalg.solve(L, B), rtol=1e-10
    )


@pytest.mark.parametrize("r", [1, 3, 4])
def test_structured_equals_dense_reference(r):
    P, H, z, R = _problem(2, r=r)
    res = UPDATE(P, H, z, R)
    dx, Pd, nis = dense_update(P, H, z, R)
    np.testing.assert_allclose(np.asarray(res.dx), np.asarray(dx), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.P), np.asarray(Pd), rtol=1e-9, atol=1e-12)
    assert float(res.nis) == pytest.approx(float(nis), rel=1e-9)
    Pp = np.asarray(res.P)
    assert np.array_equal(Pp, Pp.T)
    assert np.linalg.eigvalsh(Pp).min() > 0
    assert np.trace(Pp) <= np.trace(P)
    assert int(res.dof) == 40 * r
    # log det S by the determinant lemma equals the dense (rN × rN) log-determinant
    Hs = H.reshape(-1, P.shape[0])
    S = Hs @ P @ Hs.T + np.asarray(jax.scipy.linalg.block_diag(*R))
    assert float(res.logdet) == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-10)


def test_scaled_information_is_the_update_with_scaled_noise():
    """The joint test's covariance-matching re-solve (jaxnav.consistency.joint_test) scales the
    information sums instead of re-whitening the features: A / λ, b / λ must give the dense
    update with every used R_i replaced by λ R_i, NIS and log det S included."""
    P, H, z, R = _problem(4, N=12)
    used = np.arange(12) % 5 != 0
    lam = 2.7
    info = information_sums(
        whiten(jnp.asarray(H), jnp.asarray(z), jnp.asarray(R), jnp.asarray(used)), jnp.asarray(used)
    )
    dx, Pp, nis, logdet = information_posterior(jnp.asarray(P), info.scaled(jnp.asarray(lam)))
    Hu, zu, Ru = H[used], z[used], lam * R[used]
    dxd, Pd, nisd = dense_update(P, Hu, zu, Ru)
    np.testing.assert_allclose(np.asarray(dx), np.asarray(dxd), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(Pp), np.asarray(Pd), rtol=1e-9, atol=1e-12)
    assert float(nis) == pytest.approx(float(nisd), rel=1e-9)
    Hs = Hu.reshape(-1, P.shape[0])
    S = Hs @ P @ Hs.T + np.asarray(jax.scipy.linalg.block_diag(*Ru))
    assert float(logdet) == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-10)
    assert float(info.dof) == 3 * used.sum()


def test_leave_one_out_nis_is_the_nis_against_the_other_features():
    """MATH.md §9.4 consensus gate: for a linear update over all N features, the leave-one-out
    NIS of feature i's post-fit residual equals feature i's NIS against the update without it
    (an exact identity; checked to 1e-8 relative for every i), and a corrupted feature that
    the wide prior gate lets through stands out against it while the others do not."""
    P, H, z, R = _problem(3, N=12)
    P = 25.0 * P  # a wide prior, as at the first updates
    full = UPDATE(P, H, z, R)
    e = z - np.einsum("fri,i->fr", H, np.asarray(full.dx))
    loo = np.asarray(leave_one_out_nis(full.P, H, e, R))
    for i in range(len(z)):
        others = np.arange(len(z)) != i
        rest = UPDATE(P, H, z, R, mask=others)
        zi = z[i] - H[i] @ np.asarray(rest.dx)
        Si = H[i] @ np.asarray(rest.P) @ H[i].T + R[i]
        assert loo[i] == pytest.approx(zi @ np.linalg.solve(Si, zi), rel=1e-8)
    # consistent synthetic features plus one gross error in feature 0
    rng = np.random.default_rng(4)
    x = rng.multivariate_normal(np.zeros(P.shape[0]), P)
    z = np.einsum("fri,i->fr", H, x) + np.stack([rng.multivariate_normal(np.zeros(3), Ri) for Ri in R])
    z[0] += 6.0 * np.sqrt(np.diag(R[0]))
    gate = chi2_gate(3)
    full = UPDATE(P, H, z, R, gate=gate)
    assert bool(full.used[0])  # the prior gate cannot see it: S_0 is dominated by H P Hᵀ
    e = z - np.einsum("fri,i->fr", H, np.asarray(full.dx))
    loo = np.asarray(leave_one_out_nis(full.P, H, e, R, full.used))
    assert loo[0] > gate
    assert np.all(loo[1:] < gate)


def test_linear_gaussian_problem_equals_kalman_filter():
    """y = G x + v; implicit h(x, y) = y − G x, so H = −G, D = I, z = −h(x̂, ỹ) (MATH §9.1)."""
    rng = np.random.default_rng(3)
    n, N, r = 15, 30, 3
    P = np.diag(rng.uniform(0.1, 2.0, n))
    G = rng.normal(size=(N, r, n))
    Ry = np.diag([0.2, 0.3, 0.4])
    x_hat = rng.normal(size=n)
    y = np.einsum("fri,i->fr", G, rng.normal(size=n)) + rng.normal(size=(N, r)) * 0.3
    z = -(y - np.einsum("fri,i->fr", G, x_hat))
    res = UPDATE(P, -G, z, np.broadcast_to(Ry, (N, r, r)))
    Gs, ys = G.reshape(N * r, n), y.reshape(N * r)
    Rs = np.kron(np.eye(N), Ry)
    S = Gs @ P @ Gs.T + Rs
    K = P @ Gs.T @ np.linalg.inv(S)
    x_kf = x_hat + K @ (ys - Gs @ x_hat)
    P_kf = (np.eye(n) - K @ Gs) @ P
    np.testing.assert_allclose(x_hat + np.asarray(res.dx), x_kf, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.P), P_kf, rtol=1e-9, atol=1e-12)


def test_row_scaling_leaves_update_unchanged():
    P, H, z, R = _problem(4)
    s = np.random.default_rng(5).uniform(0.01, 100.0, size=(40, 3))  # MATH §6.4 item 4
    Hs, zs = H * s[..., None], z * s
    Rs = R * s[:, :, None] * s[:, None, :]
    a, b = UPDATE(P, H, z, R), UPDATE(P, Hs, zs, Rs)
    np.testing.assert_allclose(np.asarray(a.dx), np.asarray(b.dx), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.P), np.asarray(b.P), rtol=1e-9, atol=1e-12)
    assert float(a.nis) == pytest.approx(float(b.nis), rel=1e-9)


def test_mask_and_gate():
    P, H, z, R = _problem(6)
    mask = np.ones(40, dtype=bool)
    mask[[3, 17]] = False
    H_bad, z_bad = H.copy(), z.copy()
    H_bad[3] = np.nan  # masked slots may hold anything finite or not: they are never used
    z_bad[17] = 1e9
    res = UPDATE(P, H_bad, z_bad, R, mask=mask)
    sub = dense_update(P, H[mask], z[mask], R[mask])
    np.testing.assert_allclose(np.asarray(res.dx), np.asarray(sub[0]), rtol=1e-9, atol=1e-12)
    assert int(res.used.sum()) == 38 and float(res.nis_per_feature[17]) == 0.0
    # an outlier inside the mask is removed by the χ² gate
    z_out = z.copy()
    z_out[8] += 1e3
    gated = UPDATE(P, H, z_out, R, gate=chi2_gate(3))
    assert not bool(gated.used[8]) and float(gated.nis_per_feature[8]) > chi2_gate(3)
    keep = np.asarray(gated.used)
    ref = dense_update(P, H[keep], z_out[keep], R[keep])
    np.testing.assert_allclose(np.asarray(gated.dx), np.asarray(ref[0]), rtol=1e-9, atol=1e-12)


def test_singular_prior_after_cloning_is_fine():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(15, 15))
    P15 = A @ A.T / 15 + 0.1 * np.eye(15)
    S = np.zeros((6, 15))
    S[[0, 1, 2, 3, 4, 5], [0, 1, 2, 6, 7, 8]] = 1.0
    J = np.vstack([np.eye(15), S])
    P = J @ P15 @ J.T  # 21×21, rank 15: the clone is an exact copy (MATH §9.3)
    H = rng.normal(size=(20, 3, 21))
    R = np.broadcast_to(np.eye(3) * 0.5, (20, 3, 3))
    z = rng.normal(size=(20, 3))
    res = UPDATE(P, H, z, R)
    ref = dense_update(P, H, z, R)
    assert np.all(np.isfinite(np.asarray(res.P)))
    np.testing.assert_allclose(np.asarray(res.dx), np.asarray(ref[0]), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(res.P), np.asarray(ref[1]), rtol=1e-8, atol=1e-10)


def test_nis_is_chi_square_on_a_consistent_linear_problem():
    """z = H δx + noise with δx ~ N(0, P), noise ~ N(0, R): the run-averaged NIS over 200 trials
    lies in the 95 % band of χ²₍ᵣₙ₎ (MATH §13 item 14 on a linear model)."""
    P, H, _, R = _problem(8, N=10)
    Lp = np.linalg.cholesky(P)
    Lr = np.linalg.cholesky(R)
    rng = np.random.default_rng(9)
    dx = rng.normal(size=(200, P.shape[0])) @ Lp.T
    v = np.einsum("fij,tfj->tfi", Lr, rng.normal(size=(200, 10, 3)))
    z = np.einsum("fri,ti->tfr", H, dx) + v
    # one call per trial, not vmap: a batched n×n LAPACK solve under vmap is what was seen
    # to deadlock in jaxlib on this 2-core machine
    nis = np.array([float(UPDATE(P, H, z[t], R).nis) for t in range(200)])
    lo, hi = nees_band(30, 200)
    assert lo < nis.mean() < hi


def test_effective_noise_is_D_R_Dt():
    D = np.random.default_rng(10).normal(size=(5, 3, 6))
    sig = 1.0 / 400.0
    np.testing.assert_allclose(np.asarray(effective_noise(D, sig)), D @ D.transpose(0, 2, 1) * sig**2, rtol=1e-12)


def test_clone_joint_form_restricted_to_current_state_equals_section_9_2():
    """MATH §13 item 13: the joint update on [δx3, pose2, pose1] (clone mode), restricted to
    δx3, equals the §9.2 formulas P_x3z = P33 H3ᵀ + P32 H2ᵀ + P31 H1ᵀ, K = P_x3z S⁻¹,
    δx3 = K z, P33⁺ = P33 − K S Kᵀ with the full S including the cross terms."""
    P, H, z, R = _problem(7, N=25, r=3, n=27)
    res = UPDATE(P, H, z, R)
    H3, H2, H1 = H[..., :15], H[..., 15:21], H[..., 21:27]
    P33, P32, P31 = P[:15, :15], P[:15, 15:21], P[:15, 21:27]
    Hs = [h.reshape(-1, h.shape[-1]) for h in (H3, H2, H1)]
    Rs = np.asarray(jax.scipy.linalg.block_diag(*R))
    Pxz = P33 @ Hs[0].T + P32 @ Hs[1].T + P31 @ Hs[2].T
    H21 = np.concatenate([Hs[1], Hs[2]], axis=1)
    P2211 = P[15:, 15:]
    S = (Hs[0] @ P33 @ Hs[0].T + Hs[0] @ P32 @ Hs[1].T + Hs[0] @ P31 @ Hs[2].T
         + Hs[1] @ P32.T @ Hs[0].T + Hs[2] @ P31.T @ Hs[0].T + H21 @ P2211 @ H21.T + Rs)  # fmt: skip
    K = np.linalg.solve(S, Pxz.T).T
    np.testing.assert_allclose(np.asarray(res.dx)[:15], K @ z.reshape(-1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.P)[:15, :15], P33 - K @ S @ K.T, rtol=1e-9, atol=1e-12)
