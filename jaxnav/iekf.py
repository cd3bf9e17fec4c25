"""Implicit-EKF measurement update with a cost linear in the number of features (MATH.md §9).

The pseudo-measurement of N features (MATH.md §9.1) is ``z = −h(x̂, ỹ) ≈ H δX − D v`` with
``v ~ N(0, R_y)`` per feature, so the effective noise ``D R_y Dᵀ`` is block-diagonal with one
``r × r`` block ``R_i = D_i R_y D_iᵀ`` per feature.  The update here never forms the dense
``(rN) × (rN)`` innovation covariance (the performance prototype measured that 125× slower at
N = 1000).  Instead each feature is whitened with the Cholesky factor of its own block,
``H̃_i = L_i⁻¹ H_i``, ``z̃_i = L_i⁻¹ z_i``, and only ``n × n`` sums are formed::

    A = Σ_i H̃_iᵀ H̃_i,     b = Σ_i H̃_iᵀ z̃_i                       O(N r n²)
    P⁺ = (P⁻¹ + A)⁻¹ = L (I + Lᵀ A L)⁻¹ Lᵀ,    δX = P⁺ b              O(n³)

with ``P = L Lᵀ`` a square root (:func:`prior_sqrt`), so no ``P⁻¹`` is needed (``P`` may be singular right
after a stochastic clone).  This square-root form is as stable as the Joseph form and is
positive semi-definite by construction: ``P⁺ = Wᵀ W`` with ``W = chol(I + LᵀAL)⁻¹ Lᵀ``, even
when a row's noise is tiny and ``A`` has entries of 1e17 (a Joseph form built from
``(I + P A)⁻¹`` lost definiteness there in the filter).  The NIS of the whole update
comes from Woodbury, ``zᵀ S⁻¹ z = z̃ᵀ z̃ − bᵀ P⁺ b``; the NIS of each feature from its own
``S_i = H_i P H_iᵀ + R_i`` (used for χ² gating, MATH.md §9.4).

All small per-feature factorizations are written out in closed form (``r ≤ 4``), so that no
batched LAPACK kernel runs under ``vmap`` (jaxlib's batched LAPACK was seen to deadlock on
this 2-core machine), and the ``n × n`` ones are plain XLA loops (:mod:`jaxnav.linalg`):
with no LAPACK call in it, XLA:CPU compiles each into one kernel (``jaxnav.jax_setup``).
A feature's Jacobian may hold only the state columns it can be nonzero in (``spans``,
:func:`select`); ``A`` and ``b`` are then ``k × k`` and ``k`` (``k = 18`` of ``n = 27`` in the
filter), which saves most of the products with ``H``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.linalg import cholesky, lower_solve_dense, psd_sqrt, psd_sqrt_checked
from jaxnav.smallmat import gemm_nt, gemm_tn, mm, mmt, tmm
from jaxnav.stats import GRID_STEP, chi2_quantile

#: column spans ``((start, stop), ...)`` of the state that a Jacobian holds (``None``: all)
Spans = tuple[tuple[int, int], ...] | None


def select(x: Array, spans: Spans, axis: int = -1) -> Array:
    """The entries of ``x`` along ``axis`` in ``spans`` (static slices, concatenated; no gather);
    ``x`` itself for ``spans = None``."""
    if spans is None:
        return x
    ax = axis % x.ndim
    parts = [jax.lax.slice_in_dim(x, a, b, axis=ax) for a, b in spans]
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=ax)


class UpdateResult(NamedTuple):
    """Outcome of one structured update.

    Attributes:
        dx: ``(n,)`` correction of the joint error state (inject it, then reset to zero).
        P: ``(n, n)`` posterior covariance (square-root form, symmetric PSD).
        nis: scalar NIS of the whole update over the accepted features.
        nis_per_feature: ``(N,)`` NIS of each feature with its own ``S_i`` (0 where masked).
        used: ``(N,)`` bool, feature entered the update (valid and inside the gate).
        dof: number of scalar rows used (``rows × used.sum()``).
        logdet: ``log det S`` of the innovation covariance of the accepted rows (0 when none),
            from the determinant lemma ``det S = det R · det(I + Lᵀ A L)``; with ``nis`` it
            gives the Gaussian log-likelihood ``−½ (nis + logdet + dof log 2π)`` of the update.
    """

    dx: Array
    P: Array
    nis: Array
    nis_per_feature: Array
    used: Array
    dof: Array
    logdet: Array


def small_cholesky(S: Array) -> Array:
    """Lower Cholesky factor of a symmetric positive definite ``(..., r, r)`` with ``r ≤ 4``,
    written out element by element (no LAPACK call; batches cleanly under ``vmap``)."""
    r = S.shape[-1]
    L = [[jnp.zeros_like(S[..., 0, 0]) for _ in range(r)] for _ in range(r)]
    for j in range(r):
        s = S[..., j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(s, jnp.finfo(S.dtype).tiny))
        for i in range(j + 1, r):
            L[i][j] = (S[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return jnp.stack([jnp.stack(row, axis=-1) for row in L], axis=-2)


def lower_solve(L: Array, B: Array) -> Array:
    """Forward substitution ``L X = B`` for ``L (..., r, r)`` lower triangular, ``B (..., r, m)``."""
    r = L.shape[-1]
    rows: list[Array] = []
    for i in range(r):
        acc = B[..., i, :]
        for k in range(i):
            acc = acc - L[..., i, k, None] * rows[k]
        rows.append(acc / L[..., i, i, None])
    return jnp.stack(rows, axis=-2)


def chi2_gate(rows: int, probability: float = 0.999) -> float:
    """χ² threshold for per-feature gating with ``rows`` degrees of freedom (exact quantile)."""
    return chi2_quantile(probability, rows)


def feature_nis(P: ArrayLike, H: ArrayLike, z: ArrayLike, R: ArrayLike, mask: ArrayLike | None = None) -> Array:
    """Per-feature NIS ``zᵢᵀ Sᵢ⁻¹ zᵢ`` with ``Sᵢ = Hᵢ P Hᵢᵀ + Rᵢ`` (MATH.md §9.4): ``(N,)``, 0 where
    ``mask`` is False.  Shapes as in :func:`structured_update`."""
    P, H, z, R = (jnp.asarray(a) for a in (P, H, z, R))
    valid = jnp.ones(H.shape[0], dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    R = jnp.where(valid[:, None, None], R, jnp.eye(R.shape[-1], dtype=R.dtype))
    H = jnp.where(valid[:, None, None], H, 0.0)
    z = jnp.where(valid[:, None], z, 0.0)
    S_i = mmt(H @ P, H) + R  # H P Hᵀ per feature (P symmetric)
    S_i = 0.5 * (S_i + jnp.swapaxes(S_i, -1, -2))
    w = lower_solve(small_cholesky(S_i), z[..., None])[..., 0]
    return jnp.where(valid, jnp.sum(w * w, axis=-1), 0.0)


def leave_one_out_nis(
    P_post: ArrayLike, H: ArrayLike, e: ArrayLike, R: ArrayLike, mask: ArrayLike | None = None
) -> Array:
    """Per-feature NIS of a feature that *took part* in an update, against the estimate of all
    the others (MATH.md §9.4, consensus gate): ``(N,)``, 0 where ``mask`` is False.

    For a linear update the post-fit residual ``eᵢ = zᵢ − Hᵢ δx⁺`` has covariance
    ``Rᵢ − Hᵢ P⁺ Hᵢᵀ``, and ``eᵢᵀ (Rᵢ − Hᵢ P⁺ Hᵢᵀ)⁻¹ eᵢ`` equals the NIS of feature ``i``
    against the posterior formed *without* it (prior plus the other features), so it is
    χ²(r) for a feature that agrees with the rest, however much it moved the state itself.
    Computed whitened, ``ẽ = Lᵣ⁻¹ e``, ``G = H̃ P⁺ H̃ᵀ`` (eigenvalues in [0, 1): the
    feature's leverage), ``ẽᵀ (I − G)⁻¹ ẽ``; a floor of 1e-12 on ``I − G`` keeps a feature
    that alone fixes a direction (leverage → 1, residual → 0) finite.

    Args:
        P_post: ``(n, n)`` posterior covariance.  H: ``(N, r, n)``, R: ``(N, r, r)`` and
            e: ``(N, r)`` post-fit residuals ``zᵢ − Hᵢ δx⁺`` of the linear problem ``P_post``
            solves (in the filter: the last Gauss-Newton step's).
    """
    P_post, H, e, R = (jnp.asarray(a) for a in (P_post, H, e, R))
    valid = jnp.ones(H.shape[0], dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    w = whiten(H, e, R, valid)
    nis, _ = leave_one_out(P_post, w.H, w.z, valid, corrections=False)
    assert nis is not None
    return nis


def leave_one_out_corrections(P_post: ArrayLike, H: ArrayLike, e: ArrayLike, R: ArrayLike, used: ArrayLike) -> Array:
    """``(N, n)``: how much each used feature moved a linear update's correction,
    ``δx⁺ − δx⁺₋ᵢ = P⁺ H̃_iᵀ (I − G_i)⁻¹ ẽ_i`` (rows of unused features are 0).

    ``δx⁺₋ᵢ`` is the correction without feature ``i`` (Woodbury on the information form:
    ``P₋ᵢ = P⁺ + P⁺H̃ᵢᵀ(I − Gᵢ)⁻¹H̃ᵢP⁺``), with ``H̃_i``, ``ẽ_i`` whitened by ``chol(R_i)`` and
    ``G_i = H̃_i P⁺ H̃_iᵀ`` (floored as in :func:`leave_one_out_nis`).  Arguments as there.
    """
    P_post, H, e, R = (jnp.asarray(a) for a in (P_post, H, e, R))
    valid = jnp.asarray(used, dtype=bool)
    w = whiten(H, e, R, valid)
    _, corr = leave_one_out(P_post, w.H, w.z, valid, nis=False)
    assert corr is not None
    return corr


def leave_one_out(
    P_post: Array,
    Ht: Array,
    et: Array,
    valid: Array,
    *,
    nis: bool = True,
    corrections: bool = True,
    spans: Spans = None,
) -> tuple[Array | None, Array | None]:
    """:func:`leave_one_out_nis` and :func:`leave_one_out_corrections` from one whitening
    (:func:`whiten`) and one ``G_i = H̃_i P⁺ H̃_iᵀ``: ``(nis (N,), corrections (N, n))``, either
    ``None`` when not asked for.  ``Ht (N, r, k)``, ``et (N, r)``: the whitened Jacobians (in
    the state columns ``spans``, all ``n`` for ``None``: :func:`information_update`) and
    post-fit residuals; rows of invalid features are 0 in both outputs."""
    r = Ht.shape[1]
    eye = jnp.eye(r, dtype=P_post.dtype)
    P_kn = select(P_post, spans, axis=0)  # (k, n): the rows of P⁺ that H̃ holds
    G = mmt(Ht @ select(P_kn, spans, axis=1), Ht)  # H̃ P⁺ H̃ᵀ from the k × k block
    Lm = small_cholesky(eye - 0.5 * (G + jnp.swapaxes(G, -1, -2)) + 1e-12 * eye)
    u = lower_solve(Lm, et[..., None])  # (N, r, 1): L⁻¹ ẽ
    out_nis = out_corr = None
    if nis:  # ẽᵀ (I − G)⁻¹ ẽ = ‖L⁻¹ ẽ‖²
        out_nis = jnp.where(valid, jnp.sum(u[..., 0] ** 2, axis=-1), 0.0)
    if corrections:
        w = lower_solve(jnp.swapaxes(Lm, -1, -2)[..., ::-1, ::-1], u[..., ::-1, :])[..., ::-1, 0]  # (I − G)⁻¹ ẽ
        v = tmm(Ht, w[..., None])[..., 0]  # (N, k): H̃ᵢᵀ wᵢ
        out_corr = jnp.where(valid[:, None], gemm_nt(v, select(P_post, spans, axis=1)), 0.0)  # P⁺ H̃ᵀ w (P⁺ = P⁺ᵀ)
    return out_nis, out_corr


class Whitened(NamedTuple):
    """Features whitened by the Cholesky factor of their own noise, ``R_i = L_i L_iᵀ``:
    ``H (N, r, n) = L⁻¹ H``, ``z (N, r) = L⁻¹ z``, and ``log_diag (N, r)`` the logarithms of
    ``diag L_i`` (``log det R_i = 2 Σ log_diag``).  Invalid features: ``H = z = 0``, ``L = I``."""

    H: Array
    z: Array
    log_diag: Array


def whiten(H: Array, z: Array, R: Array, valid: Array) -> Whitened:
    """:class:`Whitened` of ``H (N, r, n)``, ``z (N, r)``, ``R (N, r, r)``; ``valid (N,)``."""
    eye = jnp.eye(R.shape[-1], dtype=R.dtype)
    R = jnp.where(valid[:, None, None], R, eye)
    Lr = small_cholesky(0.5 * (R + jnp.swapaxes(R, -1, -2)))
    Ht = lower_solve(Lr, jnp.where(valid[:, None, None], H, 0.0))
    zt = lower_solve(Lr, jnp.where(valid[:, None], z, 0.0)[..., None])[..., 0]
    return Whitened(Ht, zt, jnp.log(jnp.diagonal(Lr, axis1=-2, axis2=-1)))


def structured_update(
    P: ArrayLike,
    H: ArrayLike,
    z: ArrayLike,
    R: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    gate: float | None = None,
    spans: Spans = None,
) -> UpdateResult:
    """Kalman update with block-diagonal measurement noise, linear in the number of blocks.

    Args:
        P: ``(n, n)`` prior covariance of the (joint) error state.
        H: ``(N, r, n)`` measurement Jacobian of each feature block.
        z: ``(N, r)`` pseudo-measurements (``−h``).
        R: ``(N, r, r)`` effective noise of each block (``D_i R_y D_iᵀ``), positive definite
            for valid features.
        mask: ``(N,)`` valid features (default all).
        gate: per-feature NIS threshold (e.g. :func:`chi2_gate`); ``None`` disables gating.
        spans: when ``H`` holds only some state columns (the others are zero), their spans
            ``((start, stop), ...)``: ``H (N, r, k)`` with ``k`` their total (:func:`select`).

    Returns:
        :class:`UpdateResult`.  It equals the dense Kalman update on the stacked rows of the
        used features (the tests check this to 1e-9).
    """
    P = jnp.asarray(P)
    H = jnp.asarray(H)
    z = jnp.asarray(z)
    R = jnp.asarray(R)
    valid = jnp.ones(H.shape[0], dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    nis_i = feature_nis(select(select(P, spans, 0), spans, 1), H, z, R, valid)
    used = valid if gate is None else valid & (nis_i <= gate)
    # whiten gives invalid blocks a harmless identity noise: nothing sees a zero pivot
    res = information_update(P, whiten(H, z, R, valid), used, spans=spans)
    return res._replace(nis_per_feature=nis_i)


def prior_sqrt(P: Array) -> Array:
    """``L (n, n)`` with ``L Lᵀ = P``: the semi-definite Cholesky factor of the symmetrized
    prior (:func:`jaxnav.linalg.psd_sqrt`; valid for the singular ``P`` of a fresh clone), as
    :func:`information_update` uses it."""
    return psd_sqrt(0.5 * (P + P.T))


def prior_sqrt_checked(P: Array) -> tuple[Array, Array]:
    """:func:`prior_sqrt` and the count of the prior's pivots that were negative beyond
    rounding (:func:`jaxnav.linalg.psd_sqrt_checked`, MATH.md §9.10): ``(L, count)``."""
    return psd_sqrt_checked(0.5 * (P + P.T))


#: the soft threshold ``ε`` of :func:`state_statistic` on the eigenvalues of ``M̃`` (MATH.md §9.10)
STATE_TEST_EPS = 0.1


def state_statistic(
    L: Array, info: Information, spans: Spans = None, eps: float = STATE_TEST_EPS
) -> tuple[Array, Array, Array]:
    """The state-space statistic of one update (MATH.md §9.10): the correction against what the
    prior and the update say it should be.  ``(stat, s1, s2)``.

    In the square-root frame of the prior ``P = L Lᵀ`` the correction is
    ``δ̃ = M⁻¹ Lᵀ b`` with ``M = I + Lᵀ A L`` (``P⁺ = L M⁻¹ Lᵀ``, :func:`information_posterior`),
    and under the model ``δ̃ ~ N(0, M̃)``, ``M̃ = I − M⁻¹ = L⁺(P⁻ − P⁺)L⁺ᵀ``, whose eigenvalues
    ``m ∈ [0, 1)`` say how much of each direction the update informed.  The statistic is
    ``δ̃ᵀ (M̃ + εI)⁻¹ δ̃ = Σ wᵢ χ²₁`` with weights ``wᵢ = mᵢ / (mᵢ + ε)``: the pseudo-inverse
    ``δᵀ (P⁻ − P⁺)⁺ δ`` over the informed directions with a soft threshold ``ε`` in place of
    a hard one on the eigenvalues (no eigendecomposition: two Cholesky factorizations, which
    stay XLA loops, :mod:`jaxnav.linalg`).  ``s1 = Σ wᵢ`` (the informed degrees of freedom,
    the statistic's mean) and ``s2 = Σ wᵢ²`` give its Satterthwaite approximation
    ``(s2/s1) χ²(s1²/s2)`` (:func:`state_test_fails`).  ``info`` and ``spans`` as in
    :func:`information_posterior`."""
    n = L.shape[0]
    eye = jnp.eye(n, dtype=L.dtype)
    Lk = select(L, spans, axis=0)
    M = eye + gemm_tn(Lk, gemm_tn(info.A, Lk))
    Lm = cholesky(0.5 * (M + M.T))
    X = lower_solve_dense(Lm, eye)  # Lm⁻¹
    Minv = gemm_tn(X, X)  # M⁻¹ = Lm⁻ᵀ Lm⁻¹
    dt = Minv @ (Lk.T @ info.b)  # δ̃ = M⁻¹ Lᵀ b
    Mt = eye - 0.5 * (Minv + Minv.T)
    Lr = cholesky(Mt + eps * eye)
    Z = lower_solve_dense(Lr, eye)  # Lr⁻¹: (M̃ + εI)⁻¹ = Zᵀ Z
    w = Z @ dt
    stat = w @ w
    trY = jnp.sum(Z * Z)
    trY2 = jnp.sum(jnp.square(gemm_nt(Z, Z)))
    s1 = n - eps * trY
    s2 = n - 2.0 * eps * trY + eps * eps * trY2
    return stat, s1, s2


def state_test_threshold(s1: Array, s2: Array, table: Array) -> Array:
    """The quantile that :func:`state_statistic`'s ``stat`` is tested against: its Satterthwaite
    approximation ``c χ²(ν)``, ``c = s2/s1``, ``ν = s1²/s2``, at the test's probability;
    ``table``: that probability's quantiles on :func:`jaxnav.stats.chi2_quantile_grid`'s grid
    (``ν`` is traced: read by linear interpolation).  ``inf`` when nothing was informed."""
    ok = s1 > 1e-6
    s1s, s2s = jnp.where(ok, s1, 1.0), jnp.where(ok, s2, 1.0)
    c, nu = s2s / s1s, s1s * s1s / s2s
    grid = GRID_STEP * jnp.arange(table.shape[0], dtype=s1.dtype)
    return jnp.where(ok, c * jnp.interp(nu, grid, table), jnp.inf)


class Information(NamedTuple):
    """The information sums of whitened features (:func:`information_sums`): ``A (k, k) =
    Σ H̃ᵢᵀ H̃ᵢ``, ``b (k,) = Σ H̃ᵢᵀ z̃ᵢ``, ``ztz = Σ z̃ᵢᵀ z̃ᵢ``, ``logdet_R = Σ log det Rᵢ``
    and ``dof`` (scalar rows) over the used features, in the state columns the Jacobians
    hold (``spans``)."""

    A: Array
    b: Array
    ztz: Array
    logdet_R: Array
    dof: Array

    def scaled(self, lam: Array) -> Information:
        """The sums of the same features with every noise scaled, ``Rᵢ → λ Rᵢ`` (``H̃ᵢ``,
        ``z̃ᵢ`` divided by ``√λ``): the covariance-matching re-solve needs no features."""
        return Information(self.A / lam, self.b / lam, self.ztz / lam, self.logdet_R + self.dof * jnp.log(lam),
                           self.dof)  # fmt: skip


def information_sums(w: Whitened, used: Array) -> Information:
    """:class:`Information` of the features ``used (N,)`` of :func:`whiten`'s output ``w``."""
    Ht, zt = w.H, w.z
    u = used.astype(Ht.dtype)
    Hu = u[:, None, None] * Ht  # the used features' rows (a three-operand einsum is slower)
    A = jnp.einsum("fri,frj->ij", Hu, Ht)
    b = jnp.einsum("fri,fr->i", Hu, zt)
    ztz, logdet_R = jnp.sum(u[:, None] * zt * zt), 2.0 * jnp.sum(u[:, None] * w.log_diag)
    return Information(A, b, ztz, logdet_R, (Ht.shape[1] * jnp.sum(used)).astype(Ht.dtype))


def information_posterior(
    P: Array, info: Information, L: Array | None = None, spans: Spans = None
) -> tuple[Array, Array, Array, Array]:
    """``(dx (n,), P⁺ (n, n), nis, log det S)`` of the update with the sums ``info`` from the
    prior ``P`` (square root ``L``, :func:`prior_sqrt`, computed when ``None``); ``spans``: the
    state columns of ``info`` (``Lᵀ A L = L_kᵀ A_k L_k`` with ``L_k`` the rows of ``L`` in them)."""
    n = P.shape[0]
    # square-root form: P = L Lᵀ (psd_sqrt, valid for a singular P after cloning),
    # M = I + Lᵀ A L ≥ I, P⁺ = L M⁻¹ Lᵀ = Wᵀ W with W = chol(M)⁻¹ Lᵀ: symmetric positive
    # semi-definite by construction however large A is (measurement rows with tiny noise)
    if L is None:
        L = prior_sqrt(P)
    Lk = select(L, spans, axis=0)  # (k, n)
    M = jnp.eye(n, dtype=P.dtype) + gemm_tn(Lk, gemm_tn(info.A, Lk))  # Lkᵀ A Lk (A symmetric)
    Lm = cholesky(0.5 * (M + M.T))
    W = lower_solve_dense(Lm, L.T)
    P_post = gemm_tn(W, W)  # Wᵀ W as a library call (jaxnav.smallmat.gemm_tn): symmetric to
    P_post = 0.5 * (P_post + P_post.T)  # rounding only, so averaged with its transpose
    dx = select(P_post, spans) @ info.b
    nis = info.ztz - info.b @ select(dx, spans)
    # log det S = log det R + log det M (determinant lemma with P = L Lᵀ)
    logdet = info.logdet_R + 2.0 * jnp.sum(jnp.log(jnp.diagonal(Lm)))
    return dx, P_post, nis, logdet


def information_update(P: Array, w: Whitened, used: Array, L: Array | None = None, spans: Spans = None) -> UpdateResult:
    """The update of :func:`structured_update` from whitened features (:func:`whiten`) and the
    features ``used (N,)`` to fuse; ``nis_per_feature`` is returned as zeros (not computed).
    ``L``: :func:`prior_sqrt` of ``P`` when the caller already has it (an iterated solve
    updates from the same prior at every step).  ``spans``: the state columns ``w.H`` holds
    (:func:`structured_update`); ``A`` and ``b`` are then formed in those columns only.
    It is :func:`information_sums` followed by :func:`information_posterior`."""
    dx, P_post, nis, logdet = information_posterior(P, information_sums(w, used), L, spans)
    dof = w.H.shape[1] * jnp.sum(used)
    return UpdateResult(dx, P_post, nis, jnp.zeros(used.shape, P.dtype), used, dof, logdet)


def effective_noise(D: ArrayLike, pixel_sigma_normalized: ArrayLike) -> Array:
    """``R_i = D_i R_y D_iᵀ`` for isotropic image noise (MATH.md §6.3): ``(N, r, 6) -> (N, r, r)``.

    ``pixel_sigma_normalized`` is ``σ_px / f`` (scalar) or a ``(6,)`` vector of per-coordinate
    standard deviations in normalized units.
    """
    D = jnp.asarray(D)
    s = jnp.broadcast_to(jnp.asarray(pixel_sigma_normalized, dtype=D.dtype), (6,))
    Ds = D * s
    return mm(Ds, jnp.swapaxes(Ds, -1, -2))
