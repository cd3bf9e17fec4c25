"""Error-state algebra of the 15-state model (MATH.md §2.2-2.3, O6): the error between two
navigation states, its injection, and the conversion to Indelman's error vector.

Order and signs: ``δx = (δp, δv, φ, δb_a, δb_g)``, true = estimate ⊕ δx, ``C = Exp(φ) Ĉ``;
δp, δv, φ in the navigation frame, the bias errors in the body frame.  Re-exported by
:mod:`jaxnav.ins`.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxnav.rotations import so3_exp, so3_log
from jaxnav.types import IDX_BA, IDX_BG, IDX_P, IDX_PHI, IDX_V, NavState


def nav_error(true: NavState, est: NavState) -> Array:
    """15-element error ``δx`` with true = estimate ⊕ δx (MATH.md §2.2); batch axes allowed.

    ``φ = Log(C Ĉᵀ)`` so that ``C = Exp(φ) Ĉ``.
    """
    phi = so3_log(true.C @ jnp.swapaxes(est.C, -1, -2))
    return jnp.concatenate([true.p - est.p, true.v - est.v, phi, true.ba - est.ba, true.bg - est.bg], axis=-1)


def inject(nav: NavState, dx: ArrayLike) -> NavState:
    """Apply an error estimate (MATH.md §2.3): ``p += δp``, ..., ``Ĉ ← Exp(φ) Ĉ``."""
    dx = jnp.asarray(dx)
    return NavState(
        nav.p + dx[..., IDX_P],
        nav.v + dx[..., IDX_V],
        so3_exp(dx[..., IDX_PHI]) @ nav.C,
        nav.ba + dx[..., IDX_BA],
        nav.bg + dx[..., IDX_BG],
    )


def to_indelman_error(dx: ArrayLike) -> Array:
    """Convert δx (MATH.md §2.2) to Indelman's ``[ΔP, ΔV, ΔΨ, d, b]`` (computed − true).

    ``ΔP = −δp``, ``ΔV = −δv``, ``ΔΨ = −φ``, ``d = −δb_g``, ``b = −δb_a`` (bias blocks swap).
    """
    dx = jnp.asarray(dx)
    return -jnp.concatenate(
        [dx[..., IDX_P], dx[..., IDX_V], dx[..., IDX_PHI], dx[..., IDX_BG], dx[..., IDX_BA]],
        axis=-1,
    )


def from_indelman_error(x: ArrayLike) -> Array:
    """Inverse of :func:`to_indelman_error`."""
    x = jnp.asarray(x)
    return -jnp.concatenate([x[..., 0:9], x[..., 12:15], x[..., 9:12]], axis=-1)
