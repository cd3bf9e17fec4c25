"""Discretization of the 15-state INS error model (MATH.md §4.1-4.2): the continuous ``F``,
``G``, ``Q_c``, and ``(Φ, Q_d)`` of one IMU step by Van Loan's matrix exponential, by a
truncated series (any bias correlation time), or in closed form for random-walk biases, with
the closed-form ``Φ``'s 9 × 12 coupling block that the filter's inner loop multiplies by
(:func:`apply_coupling`); :func:`resolve_method` picks one from the noise.

Split out of :mod:`jaxnav.ins` (which re-exports every name here) so that the mechanization
and the propagation loops stay apart from the error model's algebra.
"""

from __future__ import annotations

import math
import warnings
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxnav.rotations import skew
from jaxnav.types import IDX_BA, IDX_BG, IDX_P, IDX_PHI, IDX_V, ImuNoise, NavState


def error_state_F(
    C_bn: ArrayLike,
    f_b: ArrayLike,
    tau_a: ArrayLike = math.inf,
    tau_g: ArrayLike = math.inf,
) -> Array:
    """Continuous error-state matrix ``F`` (15×15) of MATH.md §4.1.

    Args:
        C_bn: ``Ĉ_b^n`` (3×3).
        f_b: bias-compensated specific force ``f̂`` in b, ``(3,)`` m/s².
        tau_a, tau_g: bias correlation times (``inf`` → ``F_ba = F_bg = 0``).
    """
    C = jnp.asarray(C_bn)
    dtype = C.dtype
    F = jnp.zeros((15, 15), dtype=dtype)
    eye = jnp.eye(3, dtype=dtype)
    F = F.at[IDX_P, IDX_V].set(eye)
    F = F.at[IDX_V, IDX_PHI].set(-skew(C @ jnp.asarray(f_b)))
    F = F.at[IDX_V, IDX_BA].set(-C)
    F = F.at[IDX_PHI, IDX_BG].set(-C)
    F = F.at[IDX_BA, IDX_BA].set(-eye / jnp.asarray(tau_a, dtype=dtype))
    F = F.at[IDX_BG, IDX_BG].set(-eye / jnp.asarray(tau_g, dtype=dtype))
    return F


def noise_G(C_bn: ArrayLike) -> Array:
    """Noise input matrix ``G`` (15×12) of MATH.md §4.1, for ``w = (n_a, n_g, n_ba, n_bg)``."""
    C = jnp.asarray(C_bn)
    G = jnp.zeros((15, 12), dtype=C.dtype)
    eye = jnp.eye(3, dtype=C.dtype)
    G = G.at[IDX_V, 0:3].set(-C)
    G = G.at[IDX_PHI, 3:6].set(-C)
    G = G.at[IDX_BA, 6:9].set(eye)
    G = G.at[IDX_BG, 9:12].set(eye)
    return G


def noise_Qc(noise: ImuNoise, dtype: jnp.dtype = jnp.float64) -> Array:
    """``Q_c = diag(σ_a² I, σ_g² I, σ_ba² I, σ_bg² I)`` (12×12), MATH.md §4.1."""
    s = jnp.stack(
        [jnp.asarray(noise.sigma_a), jnp.asarray(noise.sigma_g),
         jnp.asarray(noise.sigma_ba), jnp.asarray(noise.sigma_bg)]
    ).astype(dtype)  # fmt: skip
    return jnp.diag(jnp.repeat(s * s, 3))


def van_loan(F: ArrayLike, GQGt: ArrayLike, dt: ArrayLike) -> tuple[Array, Array]:
    """Van Loan's discretization (MATH.md §4.2).

    ``M = [[-F, G Q_c Gᵀ], [0, Fᵀ]] dt``, ``e^M = [[·, B12], [0, B22]]``, ``Φ = B22ᵀ``,
    ``Q_d = Φ B12``.  Exact for ``F`` and ``G Q_c Gᵀ`` constant over the step.
    """
    F = jnp.asarray(F)
    n = F.shape[0]
    M = jnp.zeros((2 * n, 2 * n), dtype=F.dtype)
    M = M.at[:n, :n].set(-F).at[:n, n:].set(jnp.asarray(GQGt)).at[n:, n:].set(F.T)
    E = jax.scipy.linalg.expm(M * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


def discretize_series(F: ArrayLike, GQGt: ArrayLike, dt: ArrayLike, order: int = 7) -> tuple[Array, Array]:
    """Taylor-series discretization, valid for any ``F`` (Gauss-Markov biases included).

    ``Φ = Σ_{k≤order} (F dt)^k / k!`` and
    ``Q_d = Σ_{k<order} dt^{k+1}/(k+1)! · L^k(Q)`` with ``L(X) = F X + X Fᵀ``, ``Q = G Q_c Gᵀ``.

    With random-walk biases the flat-Earth ``F`` is nilpotent (``F⁴ = 0``), so
    ``L^k(Q) = 0`` for ``k ≥ 7`` and the default ``order = 7`` is exact (like
    :func:`closed_form_transition`).  For Gauss-Markov biases the truncation error is of
    order ``(dt/τ)^order``.
    """
    F = jnp.asarray(F)
    Q = jnp.asarray(GQGt)
    n = F.shape[0]
    Fdt = F * dt
    Phi = jnp.eye(n, dtype=F.dtype)
    term = jnp.eye(n, dtype=F.dtype)
    for k in range(1, order + 1):
        term = term @ Fdt / k
        Phi = Phi + term
    Qd = Q * dt
    Lk = Q
    fact = 1.0
    for k in range(1, order):
        Lk = F @ Lk + Lk @ F.T
        fact *= k + 1
        Qd = Qd + Lk * (dt ** (k + 1) / fact)
    return Phi, 0.5 * (Qd + Qd.T)


def closed_form_transition(
    C_bn: ArrayLike,
    f_b: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
) -> tuple[Array, Array]:
    """Exact ``(Φ, Q_d)`` of one step for random-walk biases and isotropic noise (MATH.md §4.2).

    With ``F_ba = F_bg = 0`` the flat-Earth ``F`` of §4.1 is nilpotent (``F⁴ = 0``), so
    ``Φ = I + F dt + F² dt²/2 + F³ dt³/6`` exactly, and since ``C Cᵀ = I`` the noise input
    ``G Q_c Gᵀ = diag(0, σ_a² I, σ_g² I, σ_ba² I, σ_bg² I)`` does not depend on the attitude.
    Integrating ``Q_d = ∫₀^dt Φ(s) G Q_c Gᵀ Φ(s)ᵀ ds`` block by block gives the polynomials
    below, with ``A = −[Ĉ f̂]_×`` and ``A Aᵀ = |u|² I − u uᵀ`` (``u = Ĉ f̂``).  This is Van
    Loan's result in closed form (the tests check them against each other to 1e-15); it needs
    no matrix exponential and no scatter, which makes the scan body about 4× cheaper.

    Args:
        C_bn: attitude the step is linearized at (3×3).
        f_b: bias-compensated specific force in b, ``(3,)`` m/s².
        dt: step, s.
        noise: densities (``tau_a``/``tau_g`` are ignored: random walk assumed).
    """
    C = jnp.asarray(C_bn)
    u = C @ jnp.asarray(f_b)
    dt = jnp.asarray(dt)
    N = closed_form_coupling(C, u, dt)
    Phi = jnp.eye(15, dtype=C.dtype) + jnp.pad(N, ((0, 6), (3, 0)))
    return Phi, closed_form_noise(C, u, dt, noise)


def closed_form_noise(C_bn: Array, u: Array, dt: Array, noise: ImuNoise) -> Array:
    """The ``Q_d`` (15×15) of :func:`closed_form_transition`, for ``u = Ĉ f̂`` ``(3,)`` (MATH.md §4.2)."""
    C = C_bn
    qa, qg, qba, qbg = (
        jnp.asarray(s, dtype=C.dtype) ** 2 for s in (noise.sigma_a, noise.sigma_g, noise.sigma_ba, noise.sigma_bg)
    )
    A = -skew(u)
    AAt = jnp.dot(u, u) * jnp.eye(3, dtype=C.dtype) - jnp.outer(u, u)
    AC = A @ C
    I = jnp.eye(3, dtype=C.dtype)
    Z = jnp.zeros((3, 3), dtype=C.dtype)
    d2, d3, d4, d5, d6, d7 = dt**2, dt**3, dt**4, dt**5, dt**6, dt**7
    # fmt: off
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
    aa = qba * dt * I
    gg = qbg * dt * I
    return jnp.block([
        [pp, pv, pphi, pa, pg],
        [pv.T, vv, vphi, va, vg],
        [pphi.T, vphi.T, phiphi, Z, phig],
        [pa.T, va.T, Z, aa, Z],
        [pg.T, vg.T, phig.T, Z, gg],
    ])
    # fmt: on


def closed_form_coupling(C_bn: Array, u: Array, dt: Array) -> Array:
    """The coupling block ``N = Φ[0:9, 3:15]`` ``(9, 12)`` of the closed-form ``Φ`` of
    :func:`closed_form_transition` (``u = Ĉ f̂``): ``Φ = I`` outside it, so ``Φ`` is unit upper
    triangular and the rows of p, v, φ take ``N`` times the rows of v, φ, b_a, b_g (MATH.md §4.2)."""
    A = -skew(u)
    AC = A @ C_bn
    I = jnp.eye(3, dtype=C_bn.dtype)
    Z = jnp.zeros((3, 3), dtype=C_bn.dtype)
    d2, d3 = dt**2, dt**3
    # fmt: off
    return jnp.block([
        [dt * I, 0.5 * d2 * A, -0.5 * d2 * C_bn, -(d3 / 6) * AC],
        [Z, dt * A, -dt * C_bn, -0.5 * d2 * AC],
        [Z, Z, Z, -dt * C_bn],
    ])
    # fmt: on


def apply_coupling(N: Array, X: Array) -> Array:
    """``Φ X`` for ``Φ = I + [[0, N], [0, 0]]`` (``N = Φ[0:9, 3:15]``,
    :func:`closed_form_coupling`) and ``X (15, m)``: rows 0:9 become ``X[0:9] + N X[3:15]``,
    written as 12 broadcast multiply-adds, the bias rows stay.  1,620 multiply-adds for
    ``m = 15`` instead of the dense 3,375, in one fused loop (issue 15: the INS inner loop;
    XLA:CPU runs it about 2.5× faster than its dense 15×15 dot).  Equal to ``Φ @ X`` to
    rounding (``tests/test_ins.py``)."""
    top = X[0:9]
    for k in range(12):
        top = top + N[:, k, None] * X[3 + k][None, :]
    return jnp.concatenate([top, X[9:]], axis=0)


DiscretizationMethod = Literal["closed_form", "series", "van_loan"]


def step_point(nav: NavState, nav_next: NavState, accel: ArrayLike) -> tuple[Array, Array]:
    """``(Ĉ, f̂)`` at which one IMU step's ``F`` and ``G`` are frozen: the mean attitude
    ``½ (Ĉ_j + Ĉ_{j+1})`` (the mean the mechanization applies to the specific force, so the
    linearization matches the discrete mechanization to second order in ``dt``) and the
    bias-compensated specific force ``f̂ = f̃ − b̂_a`` in b, m/s²."""
    return 0.5 * (nav.C + nav_next.C), jnp.asarray(accel) - nav.ba


def step_transition(
    nav: NavState,
    nav_next: NavState,
    accel: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
    method: DiscretizationMethod = "closed_form",
) -> tuple[Array, Array]:
    """``(Φ_j, Q_d,j)`` of one IMU step, with ``F``, ``G`` frozen at :func:`step_point`.

    ``method``: ``"closed_form"`` (random-walk biases only; exact and fastest),
    ``"series"`` (any ``τ``; truncated Taylor series) or ``"van_loan"`` (any ``τ``; matrix
    exponential of the 30×30 Van Loan matrix).
    """
    C_mean, f_hat = step_point(nav, nav_next, accel)
    if method == "closed_form":
        return closed_form_transition(C_mean, f_hat, dt, noise)
    F = error_state_F(C_mean, f_hat, noise.tau_a, noise.tau_g)
    G = noise_G(C_mean)
    GQGt = G @ noise_Qc(noise, F.dtype) @ G.T
    if method == "van_loan":
        return van_loan(F, GQGt, dt)
    if method == "series":
        return discretize_series(F, GQGt, dt)
    raise ValueError(f"method must be 'closed_form', 'series' or 'van_loan', got {method!r}")


class TracedCorrelationTimeWarning(UserWarning):
    """``discretization="auto"`` met traced bias correlation times and fell back to the series."""


def resolve_method(noise: ImuNoise, method: str = "auto") -> DiscretizationMethod:
    """Pick the discretization: ``"auto"`` → closed form for random-walk biases, else series
    (with a :class:`TracedCorrelationTimeWarning` when the correlation times are traced, so
    that which one holds is not known).

    Raises ``ValueError`` when ``"closed_form"`` is asked for with a finite bias correlation
    time, which it cannot represent.
    """

    def is_rw(tau: object) -> bool | None:
        try:
            return bool(np.all(np.isinf(np.asarray(tau))))
        except (TypeError, jax.errors.TracerArrayConversionError):
            return None

    rw = [is_rw(noise.tau_a), is_rw(noise.tau_g)]
    if method == "auto":
        if all(r is True for r in rw):
            return "closed_form"
        if not any(r is False for r in rw):  # traced, so not known to be random walks
            warnings.warn(
                "discretization='auto' cannot see the bias correlation times (tau_a, tau_g are traced: "
                "the noise is an argument of jit/grad/vmap), so it uses the Taylor series, which is right "
                "for any tau but about 12x slower in the INS loop (3x for a 215 s trifocal run). "
                "For random-walk biases pass the noise with concrete taus (jaxnav.tune.NoiseParams keeps "
                "them out of the traced leaves) or set discretization='closed_form'.",
                TracedCorrelationTimeWarning,
                stacklevel=3,
            )
        return "series"
    if method == "closed_form" and any(r is False for r in rw):
        raise ValueError(
            "method='closed_form' needs random-walk biases (tau_a = tau_g = inf); "
            "use method='series' or 'van_loan' for Gauss-Markov biases"
        )
    if method not in ("closed_form", "series", "van_loan"):
        raise ValueError(f"method must be 'auto', 'closed_form', 'series' or 'van_loan', got {method!r}")
    return method  # type: ignore[return-value]


__all__ = [
    "DiscretizationMethod",
    "TracedCorrelationTimeWarning",
    "apply_coupling",
    "closed_form_coupling",
    "closed_form_noise",
    "closed_form_transition",
    "discretize_series",
    "error_state_F",
    "noise_G",
    "noise_Qc",
    "resolve_method",
    "step_point",
    "step_transition",
    "van_loan",
]
