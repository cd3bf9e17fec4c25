"""Plain-NumPy reference of ``jaxnav.filter.run_filter`` for the default configuration.

Covered (``FilterConfig()`` defaults): ``method="trifocal"``, ``rows=3``, ``mode="clone"``,
``updates="sequential"``, χ² gate per feature (default 0.999), Gauss-Newton ``iterations``
(default 2), ``consensus=2``, ``normalize_scale=True``, ``discretization="closed_form"``.  Anything else
raises ``NotImplementedError`` (loop triplets, paper mode, the other residuals are not here).

What it computes, one step at a time in NumPy (float64), nothing traced or compiled:

* INS: the mechanization of ``jaxnav.ins.mechanize_step`` and the closed-form ``Φ``, ``Q_d``
  of ``closed_form_transition`` per IMU step (the same formulas as ``bench_ins.py``'s
  reference, which loops over a whole IMU record and so could not be imported as a step),
  ``P ← Φ P Φᵀ + Q_d`` (symmetrized) and ``Φ(t_k, t_k-1)`` accumulated for the clone cross
  terms ``P_lc ← Φ P_lc``.
* Clone bookkeeping of the two last keyframe poses (δp, φ) exactly as in ``_run_filter``.
* The trifocal residual of MATH.md §6.2 with the **analytic** Jacobians of MATH.md §11
  (``H1..H3``, ``D``; the four rows in :func:`trifocal4`),
  the rows=3 projection with the same deterministic basis ``Q`` as
  ``jaxnav.constraints.trifocal.project_rows`` (adjugate left null vector + Householder
  complement, held constant) and the scale normalization ``h / s`` with its analytic
  derivative (``∂s/∂c_k``, chained through the lever arm for the attitude columns).
  No numerical differentiation anywhere.
* The update of ``jaxnav.iekf.structured_update``: per-feature ``S_i`` and NIS gate,
  whitening by ``chol(R_i)``, information sums ``A``, ``b``, the eigen-square-root form
  ``P⁺ = Wᵀ W``; iterated as in ``_triplet_update`` (gate and NIS at the prior, later
  iterations re-linearize at ``x̂ ⊕ δ_j`` with the gated features), then the consensus
  re-gate (per round, the used feature with the largest leave-one-out NIS of the last
  Gauss-Newton step's post-fit residuals is dropped if above the gate and the update solved
  again from the prior).  Only the valid (masked
  in) features are evaluated, which gives the same numbers as JAX's zero-padded slots.

``run_filter_numpy(inputs, noise)`` takes the same :class:`~jaxnav.types.FilterInputs` and
:class:`~jaxnav.types.FilterNoise` (converted to NumPy on entry) and returns a dict with the
per-keyframe ``p, v, C, ba, bg`` (after updates), ``P`` ``(K, 15, 15)``, ``nis``, ``dof``,
``used`` ``(K,)`` of the sequential updates.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_triangular
from scipy.stats import chi2

from jaxnav.rotations import skew, so3_exp

POSE = np.array([0, 1, 2, 6, 7, 8])
_OTHER3 = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
_I3 = np.eye(3)
_Z3 = np.zeros((3, 3))


# ---- INS step -----------------------------------------------------------------------------------


def closed_form_transition(C: np.ndarray, f: np.ndarray, dt: float, q: tuple[float, ...]) -> tuple:
    """``(Φ, Q_d)`` of ``jaxnav.discretize.closed_form_transition``; ``q = (σ_a², σ_g², σ_ba², σ_bg²)``."""
    qa, qg, qba, qbg = q
    u = C @ f
    A = -skew(u)
    AAt = (u @ u) * _I3 - np.outer(u, u)
    AC = A @ C
    d2, d3, d4, d5, d6, d7 = dt**2, dt**3, dt**4, dt**5, dt**6, dt**7
    I, Z = _I3, _Z3
    Phi = np.block([
        [I, dt * I, 0.5 * d2 * A, -0.5 * d2 * C, -(d3 / 6) * AC],
        [Z, I, dt * A, -dt * C, -0.5 * d2 * AC],
        [Z, Z, I, Z, -dt * C],
        [Z, Z, Z, I, Z],
        [Z, Z, Z, Z, I],
    ])  # fmt: skip
    pp = (qa * d3 / 3 + qba * d5 / 20) * I + (qg * d5 / 20 + qbg * d7 / 252) * AAt
    pv = (qa * d2 / 2 + qba * d4 / 8) * I + (qg * d4 / 8 + qbg * d6 / 72) * AAt
    pphi = (qg * d3 / 6 + qbg * d5 / 30) * A
    pa = -(qba * d3 / 6) * C
    pg = -(qbg * d4 / 24) * AC
    vv = (qa * dt + qba * d3 / 3) * I + (qg * d3 / 3 + qbg * d5 / 20) * AAt
    vphi = (qg * d2 / 2 + qbg * d4 / 8) * A
    va = -(qba * d2 / 2) * C
    vg = -(qbg * d3 / 6) * AC
    phiphi = (qg * dt + qbg * d3 / 3) * I
    phig = -(qbg * d2 / 2) * C
    Qd = np.block([
        [pp, pv, pphi, pa, pg],
        [pv.T, vv, vphi, va, vg],
        [pphi.T, vphi.T, phiphi, Z, phig],
        [pa.T, va.T, Z, qba * dt * I, Z],
        [pg.T, vg.T, phig.T, Z, qbg * dt * I],
    ])  # fmt: skip
    return Phi, Qd


def ins_step(nav: list, P: np.ndarray, w: np.ndarray, f: np.ndarray, dt: float, g: np.ndarray, q: tuple) -> tuple:
    """``jaxnav.ins.ins_step_with_transition`` (random-walk biases): ``(nav⁺, P⁺, Φ)``."""
    p, v, C, ba, bg = nav
    Cn = C @ so3_exp((w - bg) * dt)
    fh = f - ba
    Cm = 0.5 * (C + Cn)
    vn = v + (Cm @ fh + g) * dt
    pn = p + 0.5 * (v + vn) * dt
    Phi, Qd = closed_form_transition(Cm, fh, dt, q)
    P = Phi @ P @ Phi.T + Qd
    return [pn, vn, Cn, ba, bg], 0.5 * (P + P.T), Phi


def inject(nav: list, dx: np.ndarray) -> list:
    p, v, C, ba, bg = nav
    return [p + dx[0:3], v + dx[3:6], so3_exp(dx[6:9]) @ C, ba + dx[9:12], bg + dx[12:15]]


# ---- trifocal residual (rows=3, scale-normalized) with analytic Jacobians --------------------------


def trifocal4(R: np.ndarray, c: np.ndarray, Cl: np.ndarray, y: np.ndarray) -> tuple:
    """The four rows ``h_ab`` of MATH.md §6.2 and their analytic ``H1..H3`` (N, 4, 15), ``D`` (N, 4, 6)
    (MATH.md §11; ``benchmarks/bench_constraints.py`` times it)."""
    n = y.shape[0]
    xh = np.concatenate([y, np.ones((n, 3, 1))], axis=-1)
    d = xh[:, 0] @ R[0].T  # (N, 3)
    l2 = np.zeros((n, 2, 3))
    l2[:, 0, 0] = l2[:, 1, 1] = 1.0
    l2[:, :, 2] = -xh[:, 1, :2]
    l3 = np.zeros((n, 2, 3))
    l3[:, 0, 0] = l3[:, 1, 1] = 1.0
    l3[:, :, 2] = -xh[:, 2, :2]
    m = l2 @ R[1].T  # (N, 2, 3)
    nn = l3 @ R[2].T
    b12, b13 = c[0] - c[1], c[0] - c[2]
    md = np.einsum("nai,ni->na", m, d)
    mb = m @ b12
    nd = np.einsum("nbi,ni->nb", nn, d)
    nb = nn @ b13
    h = (md[:, :, None] * nb[:, None, :] - mb[:, :, None] * nd[:, None, :]).reshape(n, 4)
    M = np.repeat(m, 2, axis=1)  # rows (a, b) = (0,0), (0,1), (1,0), (1,1)
    N_ = np.tile(nn, (1, 2, 1))
    mdr, mbr = np.repeat(md, 2, 1), np.repeat(mb, 2, 1)
    ndr, nbr = np.tile(nd, (1, 2)), np.tile(nb, (1, 2))
    g_d = nbr[..., None] * M - mbr[..., None] * N_
    g_m = nbr[..., None] * d[:, None] - ndr[..., None] * b12
    g_n = mdr[..., None] * b13 - mbr[..., None] * d[:, None]
    g_c = [mdr[..., None] * N_ - ndr[..., None] * M, ndr[..., None] * M, -mdr[..., None] * N_]
    dirs = [np.broadcast_to(d[:, None], M.shape), M, N_]
    gdir = [g_d, g_m, g_n]
    Hs = []
    for k in range(3):
        H = np.zeros((n, 4, 15))
        H[..., 0:3] = g_c[k]
        H[..., 6:9] = np.cross(dirs[k], gdir[k]) + np.cross(Cl[k], g_c[k])
        Hs.append(H)
    D = np.zeros((n, 4, 6))
    D[..., 0] = g_d @ R[0][:, 0]
    D[..., 1] = g_d @ R[0][:, 1]
    a_idx = np.array([0, 0, 1, 1])
    b_idx = np.array([0, 1, 0, 1])
    D[:, np.arange(4), 2 + a_idx] = -(g_m @ R[1][:, 2])
    D[:, np.arange(4), 4 + b_idx] = -(g_n @ R[2][:, 2])
    return h, Hs, D


def _projection_basis(D: np.ndarray) -> np.ndarray:
    """``Q (N, 4, 3)`` of ``jaxnav.constraints.trifocal.project_rows`` (same deterministic choice):
    left null vector of ``D`` from the adjugate of ``D Dᵀ``, then a Householder complement."""
    n = D.shape[0]
    G = D @ np.swapaxes(D, 1, 2)  # (N, 4, 4)
    sub = G[:, _OTHER3[:, None, :, None], _OTHER3[None, :, None, :]]  # (N, 4, 4, 3, 3)
    minors = (
        sub[..., 0, 0] * (sub[..., 1, 1] * sub[..., 2, 2] - sub[..., 1, 2] * sub[..., 2, 1])
        - sub[..., 0, 1] * (sub[..., 1, 0] * sub[..., 2, 2] - sub[..., 1, 2] * sub[..., 2, 0])
        + sub[..., 0, 2] * (sub[..., 1, 0] * sub[..., 2, 1] - sub[..., 1, 1] * sub[..., 2, 0])
    )
    sign = (-1.0) ** (np.arange(4)[:, None] + np.arange(4)[None, :])
    adj = np.swapaxes(sign * minors, 1, 2)
    j = np.argmax(np.abs(np.diagonal(adj, axis1=1, axis2=2)), axis=1)
    u = adj[np.arange(n), :, j]  # (N, 4) column j
    nrm = np.linalg.norm(u, axis=1)
    ok = nrm > np.finfo(np.float64).tiny ** 0.5
    u = np.where(ok[:, None], u / np.where(ok, nrm, 1.0)[:, None], np.array([0.0, 0.0, 0.0, 1.0]))
    mi = np.argmax(np.abs(u), axis=1)
    e = np.eye(4)[mi]
    w = u + np.where(u[np.arange(n), mi] < 0, -1.0, 1.0)[:, None] * e
    Hh = np.eye(4) - 2.0 * w[:, :, None] * w[:, None, :] / np.sum(w * w, axis=1)[:, None, None]
    return np.take_along_axis(Hh, _OTHER3[mi][:, None, :], axis=2)


def trifocal_rows3_normalized(
    p: np.ndarray, C: np.ndarray, y: np.ndarray, R_cb: np.ndarray, lever: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``scale_normalized(trifocal_residual(rows=3))`` and its Jacobians (the perturbation of
    ``residual_and_jacobians``: ``p_k + δp_k``, ``Exp(φ_k) C_k``): ``r (N, 3)``, ``H1..H3 (N, 3, 15)``,
    ``D (N, 3, 6)`` for ``p (3, 3)``, ``C (3, 3, 3)``, ``y (N, 3, 2)`` (views t1, t2, t3)."""
    R = C @ R_cb
    Cl = C @ lever
    c = p + Cl
    h, Hs, D4 = trifocal4(R, c, Cl, y)
    Q = _projection_basis(D4)
    QT = np.swapaxes(Q, 1, 2)
    diff = c[1:] - c[:1]
    s2 = float(np.sum(diff * diff))
    s = math.sqrt(max(s2, 1e-18))
    if s2 > 1e-18:
        gs = np.vstack([-(diff[0] + diff[1]), diff[0], diff[1]]) / s  # ∂s/∂c_k (3, 3)
    else:
        gs = np.zeros((3, 3))
    rq = np.einsum("nra,na->nr", QT, h)  # Qᵀ h (N, 3)
    r = rq / s
    Hout = []
    for k in range(3):
        ds = np.zeros(15)
        ds[0:3] = gs[k]
        ds[6:9] = np.cross(Cl[k], gs[k])
        Hout.append(QT @ Hs[k] / s - (rq / (s * s))[:, :, None] * ds[None, None, :])
    return r, Hout[0], Hout[1], Hout[2], QT @ D4 / s


# ---- structured update (jaxnav.iekf.structured_update) ---------------------------------------------


def prior_nis(P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Per-feature NIS ``zᵢᵀ (Hᵢ P Hᵢᵀ + Rᵢ)⁻¹ zᵢ`` (MATH.md §9.4), ``(N,)``."""
    S = np.einsum("fri,ij,fsj->frs", H, P, H) + R
    w = np.linalg.solve(np.linalg.cholesky(0.5 * (S + np.swapaxes(S, 1, 2))), z[..., None])[..., 0]
    return np.sum(w * w, axis=1)


def loo_nis(P_post: np.ndarray, H: np.ndarray, e: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Leave-one-out NIS ``eᵢᵀ (Rᵢ − Hᵢ P⁺ Hᵢᵀ)⁻¹ eᵢ`` of post-fit residuals, ``(N,)``; written
    directly (``jaxnav.iekf.leave_one_out_nis`` whitens by ``chol(Rᵢ)`` first and floors
    ``I − G`` at 1e-12, which changes nothing at these magnitudes)."""
    M = R - np.einsum("fri,ij,fsj->frs", H, P_post, H)
    return np.einsum("fr,fr->f", e, np.linalg.solve(0.5 * (M + np.swapaxes(M, 1, 2)), e[..., None])[..., 0])


def loo_corrections(P_post: np.ndarray, H: np.ndarray, e: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``P⁺ H̃ᵢᵀ (I − Gᵢ)⁻¹ ẽᵢ`` per feature ``(N, n)``: its own influence on the correction."""
    Lr = np.linalg.cholesky(0.5 * (R + np.swapaxes(R, 1, 2)))
    Ht = np.linalg.solve(Lr, H)
    et = np.linalg.solve(Lr, e[..., None])[..., 0]
    G = np.einsum("fri,ij,fsj->frs", Ht, P_post, Ht)
    w = np.linalg.solve(np.eye(H.shape[1]) - G, et[..., None])[..., 0]
    return np.einsum("ij,frj,fr->fi", P_post, Ht, w)


def structured_update(P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray, gate: float | None) -> tuple:
    """Information-form update over the given (valid) features: ``(dx, P⁺, nis, used, logdet)``."""
    n = P.shape[0]
    used = np.ones(len(z), dtype=bool) if gate is None else prior_nis(P, H, z, R) <= gate
    Lr = np.linalg.cholesky(0.5 * (R + np.swapaxes(R, 1, 2)))
    Ht = np.linalg.solve(Lr[used], H[used])
    zt = np.linalg.solve(Lr[used], z[used][..., None])[..., 0]
    A = np.einsum("fri,frj->ij", Ht, Ht)
    b = np.einsum("fri,fr->i", Ht, zt)
    lam, V = np.linalg.eigh(0.5 * (P + P.T))
    L = V * np.sqrt(np.maximum(lam, 0.0))[None, :]
    M = np.eye(n) + L.T @ A @ L
    Lm = np.linalg.cholesky(0.5 * (M + M.T))
    W = solve_triangular(Lm, L.T, lower=True)
    P_post = W.T @ W
    dx = P_post @ b
    nis = float(np.sum(zt * zt) - b @ P_post @ b)
    logdet = 2.0 * float(np.sum(np.log(np.diagonal(Lr[used], axis1=1, axis2=2)))) + 2.0 * float(
        np.sum(np.log(np.diagonal(Lm)))
    )
    return dx, P_post, nis, used, logdet


# ---- the whole filter --------------------------------------------------------------------------


def _check_config(config: object) -> object:
    if config is None:
        from jaxnav.types import FilterConfig

        config = FilterConfig()
    want = dict(method="trifocal", rows=3, mode="clone", updates="sequential", normalize_scale=True,
                discretization=("closed_form", "auto"), jacobians_at="estimate")  # fmt: skip
    for k, v in want.items():
        if getattr(config, k) not in (v if isinstance(v, tuple) else (v,)):
            raise NotImplementedError(f"numpy_filter covers {k}={v!r} only, got {getattr(config, k)!r}")
    if config.uses_second_order_noise:  # type: ignore[attr-defined]
        raise NotImplementedError("second-order image noise is not in the NumPy reference")
    return config


def sampson_points(r: np.ndarray, D: np.ndarray, y: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """``ŷ = ỹ − R_y Dᵀ (D R_y Dᵀ)⁻¹ r`` per feature (MATH.md §9.7), ``y (N, 3, 2)``."""
    S = np.einsum("fqi,fsi->fqs", D * sig**2, D)
    w = np.linalg.solve(S, r[..., None])[..., 0]
    return y - (sig**2 * np.einsum("fqi,fq->fi", D, w)).reshape(y.shape)


def invariant_map(p_live: np.ndarray, v_live: np.ndarray, p2: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """``N (27, 27)`` of the right-invariant coordinates (MATH.md §9.6) for the joint state
    ``[δx(t3), pose(t2), pose(t1)]``: ``[p]×`` in each ``(δp, φ)`` block, ``[v]×`` in ``(δv, φ)``."""
    N = np.zeros((27, 27))
    N[0:3, 6:9] = skew(p_live)
    N[3:6, 6:9] = skew(v_live)
    N[15:18, 18:21] = skew(p2)
    N[21:24, 24:27] = skew(p1)
    return N


def run_filter_numpy(inputs, noise, config=None) -> dict[str, np.ndarray]:  # noqa: ANN001
    """The default-configuration filter on ``FilterInputs`` (see the module docstring).

    ``config``: a :class:`~jaxnav.types.FilterConfig` (only its gate probability,
    iterations and consensus rounds may differ from the defaults); ``None`` means
    ``FilterConfig()``.
    """
    config = _check_config(config)
    gate_p, iterations, consensus = config.gate_probability, config.iterations, config.consensus  # type: ignore[attr-defined]
    sampson = config.image_points == "sampson"  # type: ignore[attr-defined]
    invariant = config.coordinates == "invariant"  # type: ignore[attr-defined]
    joint_p = config.joint_gate_probability  # type: ignore[attr-defined]
    inflate = config.on_inconsistent == "inflate"  # type: ignore[attr-defined]
    loo_points = config.mean_jacobian == "leave_one_out"  # type: ignore[attr-defined]
    gate = None if gate_p is None else float(chi2.ppf(gate_p, 3))
    a = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    nav = [a(inputs.nav0.p).copy(), a(inputs.nav0.v).copy(), a(inputs.nav0.C).copy(), a(inputs.nav0.ba).copy(),
           a(inputs.nav0.bg).copy()]  # fmt: skip
    P_ll = a(inputs.P0) * float(noise.P0_scale) ** 2
    dts, gyro, accel, g = a(inputs.dts), a(inputs.gyro), a(inputs.accel), a(inputs.g_n)
    cam = inputs.camera
    fx, fy, cx, cy = float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy)
    R_cb, lever = a(cam.R_cb), a(cam.lever_arm)
    sch = inputs.schedule
    do_seq, seq_idx = np.asarray(sch.do_seq), np.asarray(sch.seq_idx)
    seq_uv, seq_mask = a(sch.seq_uv), np.asarray(sch.seq_mask)
    if np.any(np.asarray(sch.do_loop)):
        raise NotImplementedError("loop triplets are not in the NumPy reference")
    imu = noise.imu
    q = tuple(float(x) ** 2 for x in (imu.sigma_a, imu.sigma_g, imu.sigma_ba, imu.sigma_bg))
    if not (math.isinf(float(imu.tau_a)) and math.isinf(float(imu.tau_g))):
        raise NotImplementedError("closed-form discretization needs random-walk biases")
    sig = np.array([float(noise.pixel_sigma) / fx, float(noise.pixel_sigma) / fy] * 3)
    K = do_seq.shape[0]
    L = dts.shape[0] // (K - 1)
    P_lc = np.zeros((15, 12))
    P_cc = np.zeros((12, 12))
    buf_p = np.zeros((K, 3))
    buf_C = np.zeros((K, 3, 3))
    out = {name: [] for name in ("p", "v", "C", "ba", "bg", "P", "nis", "dof", "used", "logdet")}

    def linearize(d: np.ndarray, p0: np.ndarray, C0: np.ndarray, y: np.ndarray) -> tuple:
        dp = np.stack([d[21:24], d[15:18], d[0:3]])
        dphi = np.stack([d[24:27], d[18:21], d[6:9]])
        Rs = [so3_exp(dphi[i]) for i in range(3)]
        pos = np.stack([Rs[i] @ p0[i] if invariant else p0[i] for i in range(3)]) + dp
        rot = np.stack([Rs[i] @ C0[i] for i in range(3)])
        y_lin = y
        if sampson:
            r0, _, _, _, D0 = trifocal_rows3_normalized(pos, rot, y, R_cb, lever)
            y_lin = sampson_points(r0, D0, y, sig)
        r, H1, H2, H3, D = trifocal_rows3_normalized(pos, rot, y_lin, R_cb, lever)
        if sampson:
            r = r + np.einsum("fri,fi->fr", D, (y - y_lin).reshape(len(y), 6))
        Hs = [H1, H2, H3]
        if invariant:  # H′_φ = H_φ − H_p [p]× (MATH.md §9.6)
            for i in range(3):
                Hs[i] = Hs[i].copy()
                Hs[i][..., 6:9] -= Hs[i][..., 0:3] @ skew(pos[i])
        Ds = D * sig
        R = np.einsum("fri,fsi->frs", Ds, Ds)
        H = np.concatenate([Hs[2], Hs[1][..., POSE], Hs[0][..., POSE]], axis=-1)
        return r, H, R

    for k in range(K):
        if k > 0:  # propagate over the L IMU steps since keyframe k-1
            Phi_acc = np.eye(15)
            for j in range((k - 1) * L, k * L):
                nav, P_ll, Phi = ins_step(nav, P_ll, gyro[j], accel[j], float(dts[j]), g, q)
                Phi_acc = Phi @ Phi_acc
            P_lc = Phi_acc @ P_lc
        nis = dof = logdet = 0.0
        n_used = 0
        if do_seq[k]:
            i1, i2 = int(seq_idx[k, 0]), int(seq_idx[k, 1])
            valid = seq_mask[k]
            uv = seq_uv[k][valid]
            y = np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], axis=-1)
            p0 = np.stack([buf_p[i1], buf_p[i2], nav[0]])
            C0 = np.stack([buf_C[i1], buf_C[i2], nav[2]])
            P = np.block([[P_ll, P_lc], [P_lc.T, P_cc]])
            if invariant:
                T = np.eye(27) + invariant_map(nav[0], nav[1], buf_p[i2], buf_p[i1])
                P = T @ P @ T.T
            r, H, R = linearize(np.zeros(27), p0, C0, y)

            def solve(used: np.ndarray, P=P, H=H, r=r, R=R, p0=p0, C0=C0, y=y) -> tuple:  # noqa: ANN001
                dx, P_post, nis, _, logdet = structured_update(P, H[used], -r[used], R[used], None)
                Hj, zj, Rj, zm = H, -r, R, -r
                dd = np.tile(dx, (len(r), 1))
                if loo_points:
                    dd[used] -= loo_corrections(P_post, H[used], (-r - H @ dx)[used], R[used])
                for _ in range(1, iterations):
                    if loo_points:  # feature i at the iterate without its own influence (MATH.md §9.8)
                        parts = [linearize(dd[i], p0, C0, y[i : i + 1]) for i in range(len(r))]
                        rj, Hj, Rj = (np.concatenate([p[j] for p in parts]) for j in range(3))
                        zj = -rj + np.einsum("frn,fn->fr", Hj, dd)
                    else:
                        rj, Hj, Rj = linearize(dx, p0, C0, y)
                        zj = -rj + np.einsum("frn,n->fr", Hj, dx)
                    dx, P_post, _, _, _ = structured_update(P, Hj[used], zj[used], Rj[used], None)
                    zm = zj
                    if loo_points:
                        dd = np.tile(dx, (len(r), 1))
                        dd[used] -= loo_corrections(P_post, Hj[used], (zj - Hj @ dx)[used], Rj[used])
                Pm, Hm, Rm, Hc, Rc = P_post, Hj, Rj, Hj, Rj
                e = zm - np.einsum("frn,n->fr", Hm, dx)  # post-fit residuals of the mean's last step
                return dx, P_post, nis, logdet, (Pm, Hm, e, Rm, Hc, Rc)

            def inject_pose(p: np.ndarray, C: np.ndarray, dpose: np.ndarray) -> tuple:
                Rd = so3_exp(dpose[3:])
                return (Rd @ p if invariant else p) + dpose[:3], Rd @ C

            used = np.ones(len(r), dtype=bool) if gate is None else prior_nis(P, H, -r, R) <= gate
            dx, P_post, nis, logdet, (Pm, Hm, e, Rm, Hc, Rc) = solve(used)
            for _ in range(consensus if gate is not None else 0):  # data snooping, one feature per round
                loo = np.full(len(r), -1.0)
                loo[used] = loo_nis(Pm, Hm[used], e[used], Rm[used])
                worst = int(np.argmax(loo))
                if loo[worst] > gate:
                    used = used.copy()
                    used[worst] = False
                    dx, P_post, nis, logdet, (Pm, Hm, e, Rm, Hc, Rc) = solve(used)
            if joint_p is not None and used.any():  # joint NIS test of the accepted features
                n_dof = 3 * int(used.sum())
                if nis > chi2.ppf(joint_p, n_dof):
                    if inflate:
                        lam = nis / n_dof
                        zl = e + np.einsum("frn,n->fr", Hm, dx)
                        dx, P_post, _, _, _ = structured_update(P, Hm[used], zl[used], lam * Rm[used], None)
                    else:
                        raise NotImplementedError("on_inconsistent='skip' is not in the NumPy reference")
            if invariant:
                Rl_ = so3_exp(dx[6:9])
                nav = [Rl_ @ nav[0] + dx[0:3], Rl_ @ nav[1] + dx[3:6], Rl_ @ nav[2], nav[3] + dx[9:12],
                       nav[4] + dx[12:15]]  # fmt: skip
            else:
                nav = inject(nav, dx[:15])
            buf_p[i2], buf_C[i2] = inject_pose(buf_p[i2], buf_C[i2], dx[15:21])
            buf_p[i1], buf_C[i1] = inject_pose(buf_p[i1], buf_C[i1], dx[21:27])
            if invariant:  # back to the coordinates of MATH.md §2.2 at the posterior estimates
                Ti = np.eye(27) - invariant_map(nav[0], nav[1], buf_p[i2], buf_p[i1])
                P_post = Ti @ P_post @ Ti.T
            P_post = 0.5 * (P_post + P_post.T)
            P_ll = P_post[:15, :15]
            P_lc, P_cc = P_post[:15, 15:].copy(), P_post[15:, 15:].copy()
            n_used = int(used.sum())
            dof = 3.0 * n_used
        # store the keyframe and shift the clones
        Ppose = P_ll[np.ix_(POSE, POSE)]
        buf_p[k] = nav[0]
        buf_C[k] = nav[2]
        A = P_ll[:, POSE]
        cross = P_lc[POSE, :6]
        P_cc = np.block([[Ppose, cross], [cross.T, P_cc[:6, :6]]])
        P_lc = np.concatenate([A, P_lc[:, :6]], axis=1)
        for name, val in zip(("p", "v", "C", "ba", "bg"), nav, strict=True):
            out[name].append(val.copy())
        out["P"].append(P_ll.copy())
        out["nis"].append(nis)
        out["dof"].append(dof)
        out["used"].append(n_used)
        out["logdet"].append(logdet)
    return {k: np.asarray(v) for k, v in out.items()}
