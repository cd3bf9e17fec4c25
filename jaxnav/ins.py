"""Strapdown INS in a flat, non-rotating local-level frame and its 15-state error model.

* Mechanization: MATH.md §3.3 (zero-order-hold IMU samples, attitude by ``Exp``, velocity
  with the mean of the DCMs at both ends of the step, trapezoidal position).
* Error state (MATH.md §2.2), order and signs: ``δx = (δp, δv, φ, δb_a, δb_g)``, true =
  estimate + error, ``C = Exp(φ) Ĉ``; δp, δv, φ in n, bias errors in b.
* Continuous error dynamics ``F``, ``G``, ``Q_c``: MATH.md §4.1.
* Discretization: Van Loan (MATH.md §4.2) and an exact-for-random-walk series that is used
  inside the scan.

Everything is pure JAX and jit-able; use float64 (``jax.config.update("jax_enable_x64",
True)``) — a 215 s INS in float32 loses millimetres per step.  The library never flips
that switch itself; :func:`run_ins` warns when it sees float32 input.
"""

from __future__ import annotations

import math
import warnings
from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

# the error-state algebra lives in jaxnav.error_state; re-exported here, where it always was
from jaxnav.error_state import from_indelman_error, inject, nav_error, to_indelman_error  # noqa: F401
from jaxnav.rotations import skew, so3_exp
from jaxnav.types import IDX_BA, IDX_BG, IDX_P, IDX_PHI, IDX_V, ImuNoise, InsOutput, NavState

#: Standard gravity, m/s² (MATH.md O16: used in simulation).
G0 = 9.80665


def gravity_vector(g0: float = G0, frame: Literal["ENU", "NED"] = "ENU") -> np.ndarray:
    """Gravity ``g^n`` in a local-level frame: ``(0, 0, -g0)`` in ENU, ``(0, 0, +g0)`` in NED."""
    if frame == "ENU":
        return np.array([0.0, 0.0, -g0])
    if frame == "NED":
        return np.array([0.0, 0.0, g0])
    raise ValueError(f"frame must be 'ENU' or 'NED', got {frame!r}")


def normal_gravity(latitude_deg: float, height_m: float = 0.0) -> float:
    """WGS-84 normal gravity (Somigliana) with a free-air correction, m/s² (MATH.md §3.4).

    ``γ(L) = 9.7803253359 (1 + 0.00193185265241 sin²L) / sqrt(1 − 0.00669437999 sin²L)``,
    times ``1 − 2h/R`` with ``R = 6 371 000 m``.
    """
    s2 = math.sin(math.radians(latitude_deg)) ** 2
    gamma = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / math.sqrt(1.0 - 0.00669437999 * s2)
    return gamma * (1.0 - 2.0 * height_m / 6_371_000.0)


# ---------------------------------------------------------------------------------------
# Mechanization (MATH.md §3.3)
# ---------------------------------------------------------------------------------------


def mechanize_step(
    nav: NavState,
    gyro: ArrayLike,
    accel: ArrayLike,
    dt: ArrayLike,
    gravity_n: ArrayLike,
    tau_a: ArrayLike = math.inf,
    tau_g: ArrayLike = math.inf,
) -> NavState:
    """One strapdown step over ``[t_j, t_j + dt)`` (MATH.md §3.3).

    Args:
        nav: state at ``t_j``.
        gyro: measured angular rate ``ω̃_j`` in b, ``(3,)`` rad/s, held over the step.
        accel: measured specific force ``f̃_j`` in b, ``(3,)`` m/s², held over the step.
        dt: step length, s.
        gravity_n: ``g^n`` ``(3,)`` m/s².
        tau_a, tau_g: bias correlation times, s (``inf``: random walk, bias held constant;
            finite: the bias estimate decays by ``exp(-dt/τ)`` as a Gauss-Markov mean does).

    Returns:
        The state at ``t_j + dt``::

            C⁺ = C Exp(ω̂ dt),  v⁺ = v + (½ (C + C⁺) f̂ + g) dt,  p⁺ = p + ½ (v + v⁺) dt
    """
    w = jnp.asarray(gyro) - nav.bg
    f = jnp.asarray(accel) - nav.ba
    dt = jnp.asarray(dt)
    C_next = nav.C @ so3_exp(w * dt)
    v_next = nav.v + (0.5 * (nav.C + C_next) @ f + gravity_n) * dt
    p_next = nav.p + 0.5 * (nav.v + v_next) * dt
    ba = nav.ba * jnp.exp(-dt / jnp.asarray(tau_a, dtype=nav.ba.dtype))
    bg = nav.bg * jnp.exp(-dt / jnp.asarray(tau_g, dtype=nav.bg.dtype))
    return NavState(p_next, v_next, C_next, ba, bg)


@partial(jax.jit, static_argnames=())
def _integrate(nav0: NavState, dts: Array, gyro: Array, accel: Array, g_n: Array) -> NavState:
    def body(nav: NavState, xs: tuple[Array, Array, Array]) -> tuple[NavState, NavState]:
        w, f, dt = xs
        nxt = mechanize_step(nav, w, f, dt, g_n)
        return nxt, nxt

    _, traj = jax.lax.scan(body, nav0, (gyro, accel, dts))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), nav0, traj)


def integrate_ins(
    nav0: NavState,
    t: ArrayLike,
    gyro: ArrayLike,
    accel: ArrayLike,
    *,
    gravity: ArrayLike | tuple[float, float, float] = (0.0, 0.0, -G0),
) -> tuple[Array, Array, Array]:
    """Integrate the strapdown equations over a whole IMU record (MATH.md §3.3).

    Args:
        nav0: state at ``t[0]``; its biases compensate every sample (held constant).
        t: sample times ``(N,)`` s, strictly increasing; sample ``j`` holds over
            ``[t_j, t_{j+1})``.
        gyro: ``(N, 3)`` rad/s in b.
        accel: ``(N, 3)`` m/s² specific force in b.
        gravity: ``g^n`` ``(3,)`` m/s² (ENU default ``(0, 0, -9.80665)``).

    Returns:
        ``(p (N, 3) m, v (N, 3) m/s, C_b^n (N, 3, 3))`` at every sample time, in n.
    """
    t = jnp.asarray(t)
    gyro = jnp.asarray(gyro)
    accel = jnp.asarray(accel)
    _check_imu_shapes(t, gyro, accel)
    dts = jnp.diff(t)
    traj = _integrate(nav0, dts, gyro[:-1], accel[:-1], jnp.asarray(gravity, dtype=t.dtype))
    return traj.p, traj.v, traj.C


# ---------------------------------------------------------------------------------------
# Error model (MATH.md §4.1) and discretization (§4.2)
# ---------------------------------------------------------------------------------------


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


def step_transition(
    nav: NavState,
    nav_next: NavState,
    accel: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
    method: DiscretizationMethod = "closed_form",
) -> tuple[Array, Array]:
    """``(Φ_j, Q_d,j)`` of one IMU step, with ``F``, ``G`` frozen at the step's mean attitude.

    The attitude used in ``F`` and ``G`` is ``½ (Ĉ_j + Ĉ_{j+1})``, the same mean the
    mechanization applies to the specific force, so the linearization matches the discrete
    mechanization to second order in ``dt``.

    ``method``: ``"closed_form"`` (random-walk biases only; exact and fastest),
    ``"series"`` (any ``τ``; truncated Taylor series) or ``"van_loan"`` (any ``τ``; matrix
    exponential of the 30×30 Van Loan matrix).
    """
    C_mean = 0.5 * (nav.C + nav_next.C)
    f_hat = jnp.asarray(accel) - nav.ba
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


class InsCarry(NamedTuple):
    """Scan carry of the INS-only navigator: nominal state and its 15×15 covariance."""

    nav: NavState
    P: Array


def ins_step_with_transition(
    carry: InsCarry,
    gyro: ArrayLike,
    accel: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
    gravity_n: ArrayLike,
    method: DiscretizationMethod = "closed_form",
) -> tuple[InsCarry, Array]:
    """:func:`ins_step` that also returns the step's ``Φ_j`` (for cross-covariances, MATH.md §9.3)."""
    nav_next = mechanize_step(carry.nav, gyro, accel, dt, gravity_n, noise.tau_a, noise.tau_g)
    Phi, Qd = step_transition(carry.nav, nav_next, accel, dt, noise, method)
    P = Phi @ carry.P @ Phi.T + Qd
    return InsCarry(nav_next, 0.5 * (P + P.T)), Phi


def ins_step_accumulate(
    carry: InsCarry,
    Phi_acc: Array,
    gyro: ArrayLike,
    accel: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
    gravity_n: ArrayLike,
    method: DiscretizationMethod = "closed_form",
) -> tuple[InsCarry, Array]:
    """:func:`ins_step_with_transition` that also accumulates ``Φ_j Φ_acc`` (15×15), the
    transition since the last keyframe (MATH.md §9.3): the filter's inner loop.

    With ``method="closed_form"`` every product with ``Φ_j`` is formed from its coupling block
    (:func:`apply_coupling`): ``P⁺ = Φ (Φ P)ᵀ + Q_d``, under half of the dense multiply-adds,
    and ``P⁺`` is **not** symmetrized: the caller symmetrizes once after the interval (an
    antisymmetric rounding part ``E`` of ``P`` enters as ``−Φ E Φᵀ``, so it stays at rounding
    level; 0.15 µs of a step's 1 µs was the per-step transpose).  Other methods multiply the
    dense ``Φ_j``."""
    if method != "closed_form":
        nxt, Phi = ins_step_with_transition(carry, gyro, accel, dt, noise, gravity_n, method)
        return nxt, Phi @ Phi_acc
    nxt, N = _closed_form_step(carry, gyro, accel, dt, noise, gravity_n)
    return nxt, apply_coupling(N, Phi_acc)


def _closed_form_step(
    carry: InsCarry, gyro: ArrayLike, accel: ArrayLike, dt: ArrayLike, noise: ImuNoise, gravity_n: ArrayLike
) -> tuple[InsCarry, Array]:
    """One closed-form step by Φ's coupling block: the next carry (``P`` not symmetrized) and ``N``."""
    nav_next = mechanize_step(carry.nav, gyro, accel, dt, gravity_n, noise.tau_a, noise.tau_g)
    C = 0.5 * (carry.nav.C + nav_next.C)  # the step's mean attitude, as step_transition takes it
    u = C @ (jnp.asarray(accel) - carry.nav.ba)
    dt = jnp.asarray(dt, dtype=C.dtype)
    N = closed_form_coupling(C, u, dt)
    P = apply_coupling(N, apply_coupling(N, carry.P).T) + closed_form_noise(C, u, dt, noise)
    return InsCarry(nav_next, P), N


def ins_step(
    carry: InsCarry,
    gyro: ArrayLike,
    accel: ArrayLike,
    dt: ArrayLike,
    noise: ImuNoise,
    gravity_n: ArrayLike,
    method: DiscretizationMethod = "closed_form",
) -> InsCarry:
    """Mechanize one IMU step and propagate ``P⁺ = Φ P Φᵀ + Q_d`` (MATH.md §3.3, §4.2).

    The body of :func:`scan_ins` (the filter's inner loop is :func:`ins_step_accumulate`).
    ``P`` is symmetrized; ``"closed_form"`` forms the products from Φ's coupling block.
    """
    if method == "closed_form":
        nxt = _closed_form_step(carry, gyro, accel, dt, noise, gravity_n)[0]
        return nxt._replace(P=0.5 * (nxt.P + nxt.P.T))
    return ins_step_with_transition(carry, gyro, accel, dt, noise, gravity_n, method)[0]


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


def _check_imu_shapes(t: Array, gyro: Array, accel: Array) -> None:
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"t must be a 1-D array of at least 2 sample times, got shape {t.shape}")
    for name, a in (("gyro", gyro), ("accel", accel)):
        if a.shape != (t.shape[0], 3):
            raise ValueError(f"{name} must have shape (N, 3) = ({t.shape[0]}, 3), got {a.shape}")
    if isinstance(t, jax.core.Tracer):
        return
    d = np.diff(np.asarray(t))
    if not np.all(d > 0):
        j = int(np.argmax(~(d > 0)))
        raise ValueError(
            f"IMU times must be strictly increasing: t[{j + 1}] = {float(t[j + 1])!r} follows t[{j}] = {float(t[j])!r}"
        )
    for name, a in (("gyro", gyro), ("accel", accel)):
        if isinstance(a, jax.core.Tracer):
            continue
        bad = ~np.isfinite(np.asarray(a))
        if bad.any():
            j = int(np.argmax(bad.any(axis=1)))
            raise ValueError(f"{name} has a non-finite value at sample {j}")


def _warn_float32(*arrays: ArrayLike) -> None:
    if any(jnp.asarray(a).dtype == jnp.float32 for a in arrays):
        warnings.warn(
            "float32 input reached the INS: over minutes this loses accuracy; enable float64 "
            'with jax.config.update("jax_enable_x64", True) (MATH.md §9.4)',
            stacklevel=3,
        )


def finite_flags(nav: NavState, P: Array) -> Array:
    """``(N,)`` bool: every entry of the state and covariance at each sample is finite."""
    flags = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in (*nav, P)]
    return jnp.all(jnp.stack(flags), axis=0)


@partial(jax.jit, static_argnames=("method", "cov_output"))
def scan_ins(
    nav0: NavState,
    P0: Array,
    dts: Array,
    gyro: Array,
    accel: Array,
    noise: ImuNoise,
    g_n: Array,
    method: DiscretizationMethod,
    cov_output: str,
) -> InsOutput:
    """The traced core of :func:`run_ins`, for use inside ``jit``/``vmap`` (no input checks).

    ``dts (N-1,)``, ``gyro``/``accel`` ``(N-1, 3)`` (the samples that are integrated),
    ``g_n (3,)``; ``method`` and ``cov_output`` are static.
    """
    pick = (lambda P: P) if cov_output == "full" else jnp.diagonal

    def body(c: InsCarry, xs: tuple[Array, Array, Array]) -> tuple[InsCarry, tuple]:
        w, f, dt = xs
        nxt = ins_step(c, w, f, dt, noise, g_n, method)
        return nxt, (nxt.nav, pick(nxt.P))

    _, (navs, Ps) = jax.lax.scan(body, InsCarry(nav0, P0), (gyro, accel, dts))
    cat = lambda a, b: jnp.concatenate([a[None], b], axis=0)  # noqa: E731
    nav = jax.tree.map(cat, nav0, navs)
    P = cat(pick(P0), Ps)
    return InsOutput(nav, P, finite_flags(nav, P))


def run_ins(
    nav0: NavState,
    P0: ArrayLike,
    t: ArrayLike,
    gyro: ArrayLike,
    accel: ArrayLike,
    noise: ImuNoise,
    *,
    gravity: ArrayLike | tuple[float, float, float] = (0.0, 0.0, -G0),
    method: str = "auto",
    cov_output: Literal["full", "diag"] = "full",
) -> InsOutput:
    """INS-only navigation of a whole sequence under one ``lax.scan`` (one compile per shape).

    Args:
        nav0: initial estimate at ``t[0]`` (its biases compensate the IMU).
        P0: initial error-state covariance ``(15, 15)`` (MATH.md §2.2 order).
        t, gyro, accel: as in :func:`integrate_ins`.
        noise: continuous-time IMU noise (MATH.md §4.3 units).
        gravity: ``g^n`` ``(3,)``.
        method: ``"auto"`` (closed form for random-walk biases, else series),
            ``"closed_form"``, ``"series"`` or ``"van_loan"`` (see :func:`step_transition`).
        cov_output: ``"full"`` keeps ``(N, 15, 15)``; ``"diag"`` keeps ``(N, 15)`` (for
            Monte Carlo batches, where the full history would not fit in memory).

    Returns:
        :class:`~jaxnav.types.InsOutput` with the state and covariance at every sample.
    """
    t = jnp.asarray(t)
    gyro = jnp.asarray(gyro)
    accel = jnp.asarray(accel)
    _check_imu_shapes(t, gyro, accel)
    _warn_float32(t, gyro, accel, P0)
    P0 = jnp.asarray(P0)
    if P0.shape != (15, 15):
        raise ValueError(f"P0 must be (15, 15), got {P0.shape}")
    if cov_output not in ("full", "diag"):
        raise ValueError(f"cov_output must be 'full' or 'diag', got {cov_output!r}")
    return scan_ins(
        nav0, P0, jnp.diff(t), gyro[:-1], accel[:-1], noise,
        jnp.asarray(gravity, dtype=t.dtype), resolve_method(noise, method), cov_output,
    )  # fmt: skip


def propagate_covariance(
    P0: ArrayLike,
    t: ArrayLike,
    nav: NavState,
    accel: ArrayLike,
    noise: ImuNoise,
    *,
    method: str = "auto",
) -> Array:
    """Propagate the error covariance along a given nominal trajectory (MATH.md §4.2).

    Args:
        P0: ``(15, 15)`` at ``t[0]``.
        t: ``(N,)`` s.
        nav: nominal states at every sample (leading axis ``N``), e.g. from
            :func:`integrate_ins` plus the bias estimates.
        accel: measured specific force ``(N, 3)`` (the nominal ``b_a`` is subtracted).
        noise: IMU noise model.
        method: as in :func:`run_ins`.

    Returns:
        ``(N, 15, 15)`` covariances; ``P[j+1] = Φ_j P[j] Φ_jᵀ + Q_d,j``.
    """
    t = jnp.asarray(t)
    accel = jnp.asarray(accel)
    dts = jnp.diff(t)
    method = resolve_method(noise, method)
    first = jax.tree.map(lambda a: a[:-1], nav)
    second = jax.tree.map(lambda a: a[1:], nav)

    def body(P: Array, xs: tuple) -> tuple[Array, Array]:
        n0, n1, f, dt = xs
        Phi, Qd = step_transition(NavState(*n0), NavState(*n1), f, dt, noise, method)
        Pn = Phi @ P @ Phi.T + Qd
        Pn = 0.5 * (Pn + Pn.T)
        return Pn, Pn

    P0 = jnp.asarray(P0)
    _, Ps = jax.lax.scan(body, P0, (tuple(first), tuple(second), accel[:-1], dts))
    return jnp.concatenate([P0[None], Ps], axis=0)


def transition_matrix(t: ArrayLike, nav: NavState, accel: ArrayLike, noise: ImuNoise) -> Array:
    """``Φ(t_N-1, t_0) = Φ_{N-2} ⋯ Φ_0`` along a nominal trajectory (MATH.md §4.2)."""
    t = jnp.asarray(t)
    dts = jnp.diff(t)
    method = resolve_method(noise)
    first = jax.tree.map(lambda a: a[:-1], nav)
    second = jax.tree.map(lambda a: a[1:], nav)

    def body(Phi_acc: Array, xs: tuple) -> tuple[Array, None]:
        n0, n1, f, dt = xs
        Phi, _ = step_transition(NavState(*n0), NavState(*n1), f, dt, noise, method)
        return Phi @ Phi_acc, None

    out, _ = jax.lax.scan(body, jnp.eye(15, dtype=t.dtype), (tuple(first), tuple(second), jnp.asarray(accel)[:-1], dts))
    return out


# ---------------------------------------------------------------------------------------
