"""Strapdown INS in a flat, non-rotating local-level frame and its 15-state error model.

* Mechanization: MATH.md §3.3 (zero-order-hold IMU samples, attitude by ``Exp``, velocity
  with the mean of the DCMs at both ends of the step, trapezoidal position).
* Error state (MATH.md §2.2), order and signs: ``δx = (δp, δv, φ, δb_a, δb_g)``, true =
  estimate + error, ``C = Exp(φ) Ĉ``; δp, δv, φ in n, bias errors in b.
* Continuous error dynamics ``F``, ``G``, ``Q_c``: MATH.md §4.1.
* Discretization (MATH.md §4.2): :mod:`jaxnav.discretize`: Van Loan, a
  series for any bias correlation time, and the closed form for random walks whose coupling
  block the scans multiply by.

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

from jaxnav.discretize import (
    DiscretizationMethod,
    apply_coupling,
    closed_form_coupling,
    closed_form_noise,
    resolve_method,
    step_point,
    step_transition,
)
from jaxnav.gravity import G0
from jaxnav.rotations import so3_exp
from jaxnav.types import ImuNoise, InsOutput, NavState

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
    C, f = step_point(carry.nav, nav_next, accel)
    u = C @ f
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
