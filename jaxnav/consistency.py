"""Steps 5b-5c of the triplet update (:mod:`jaxnav.update`): the update's consistency tests
(MATH.md §9.10) and their responses.

* :func:`joint_test`: the joint NIS of the accepted features against ``χ²(dof)``; a failure
  inflates the image noise (covariance matching) or skips the update;
* :func:`state_test`: the state-space statistic of the correction against ``P⁻ − P⁺``
  (always reported); a failure, where asked, inflates the active prior;
* :func:`any_run`: a branch predicate that stays a branch under ``vmap``.

They read only the solve's outcome (:class:`SolveResult`: correction, posterior, information
sums, NIS, accepted features), never the features themselves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
from jax import Array

from jaxnav.iekf import Information, Spans, information_posterior, state_statistic, state_test_threshold
from jaxnav.linearize import residual_rows
from jaxnav.stats import chi2_quantile_grid, chi2_quantile_table
from jaxnav.types import FilterConfig

#: response codes of the joint NIS test, as reported in ``FilterOutput.response``
RESPONSE_NONE = 0
RESPONSE_INFLATED = 1
RESPONSE_SKIPPED = 2
RESPONSES = {RESPONSE_NONE: "accepted", RESPONSE_INFLATED: "inflated", RESPONSE_SKIPPED: "skipped"}


def joint_gate_table(cfg: FilterConfig, rows: int, M: int) -> Array | None:
    """χ² quantiles of the joint NIS test for ``0 … M`` accepted features (``None``: no test)."""
    if cfg.joint_gate_probability is None:
        return None
    return jnp.asarray(chi2_quantile_table(cfg.joint_gate_probability, rows, M))


class JointTest(NamedTuple):
    """Step 5b's outcome: the correction and posterior to inject (inflated when the test
    failed and ``on_inconsistent="inflate"``), the response code, the inflation factor, and
    whether to apply the update at all (``False`` for a skipped one); the information sums of
    the linear problem solved (scaled by the inflation), and from step 5c
    (:func:`state_test`) the state-space statistic, its informed dof and the prior's
    inflation factor (1 when none)."""

    dx: Array
    P: Array
    response: Array
    inflation: Array
    apply: Array
    info: Information
    state_stat: Array
    state_dof: Array
    P_inflation: Array


class SolveResult(Protocol):
    """What the tests read of the iterated solve's final state (:func:`jaxnav.gauss_newton.solve`):
    the correction ``dx (n,)``, the posterior ``P (n, n)``, the information sums of the last
    linear problem, the NIS at the prior's linearization and that of the last linear problem
    (at the final Gauss-Newton linearization), and the accepted features ``(M,)``."""

    @property
    def dx(self) -> Array: ...
    @property
    def P(self) -> Array: ...
    @property
    def info(self) -> Information: ...
    @property
    def nis(self) -> Array: ...
    @property
    def nis_test(self) -> Array: ...
    @property
    def used(self) -> Array: ...


def any_run(cfg: FilterConfig, pred: Array) -> Array:
    """``pred`` (a scalar bool), or with ``cfg.batch_axis`` whether it holds for any run of
    the vmapped batch: then unbatched, so that a ``lax.cond`` on it stays a branch under
    ``vmap`` (:class:`~jaxnav.types.FilterConfig`, ``batch_axis``)."""
    if cfg.batch_axis is None:
        return pred
    return jax.lax.pmax(pred.astype(jnp.int32), cfg.batch_axis) > 0


def solve_again_where(
    cfg: FilterConfig, fails: Array, solve_again: Callable[[], tuple[Array, Array]], kept: tuple[Array, Array]
) -> tuple[Array, Array]:
    """A test's response: ``solve_again()`` (the inflated problem's ``(dx, P)``) where the test
    ``fails``, else ``kept``, under ``lax.cond``; in a vmapped batch (``cfg.batch_axis``) the
    branch runs when any run fails, and the others keep their solution."""
    if cfg.batch_axis is None:
        return jax.lax.cond(fails, solve_again, lambda: kept)

    def where() -> tuple[Array, Array]:
        dx_i, P_i = solve_again()
        return jnp.where(fails, dx_i, kept[0]), jnp.where(fails, P_i, kept[1])

    return jax.lax.cond(any_run(cfg, fails), where, lambda: kept)


def joint_test(
    cfg: FilterConfig, P: Array, L: SolveResult, mask: Array, spans: Spans = None, sqrtP: Array | None = None
) -> JointTest:
    """Step 5b: the joint NIS test of the accepted features against ``χ²(dof)`` at
    ``cfg.joint_gate_probability``, with a defined response (``cfg.on_inconsistent``):
    ``"inflate"`` solves the last linear problem again with the image noise scaled by
    ``λ = NIS/dof`` (covariance matching), ``"skip"`` leaves the state as it was.  ``P`` is
    the joint prior (square root ``sqrtP``, :func:`~jaxnav.iekf.prior_sqrt`, computed when
    ``None``), ``L`` the solve's final state, ``spans`` the columns of ``L.info``.
    The re-solve needs no features: scaling every used ``Rᵢ`` by ``λ`` divides ``A`` and ``b``
    by ``λ`` (:meth:`~jaxnav.iekf.Information.scaled`).

    The statistic (``cfg.joint_test_statistic``): ``"prior"`` (default), the NIS at the prior's
    linearization, ``L.nis`` (the predictive likelihood that tuning uses, ``UpdateInfo.nis``);
    or ``"final"``, the NIS of the last linear problem, ``L.nis_test``: the pseudo-measurement
    ``z = −r(x̂ᵢ) + Hᵢ (x̂ᵢ ⊖ x̂⁻)`` of the final Gauss-Newton linearization against
    ``Hᵢ P Hᵢᵀ + R``, the update's minimized MAP cost.  Both are ``χ²(dof)`` to first order;
    with one iteration they are the same.  ``"final"`` was the default while loop updates were
    first order (the prior's NIS carried their curvature and failed consistent loop updates);
    with the second-order term in loop updates the two fail the same loop updates in
    simulation, and ``"final"`` missed the 5 updates of the real 1LoopDown flight whose
    inflation halves its error (docs/consistency.md, §9.10)."""
    rows = residual_rows(cfg)
    dx, P_post = L.dx, L.P
    response = jnp.asarray(RESPONSE_NONE, dtype=jnp.int32)
    one = jnp.ones((), dtype=P.dtype)
    inflation = one
    apply = jnp.asarray(True)
    table = joint_gate_table(cfg, rows, mask.shape[0])
    zero = jnp.zeros((), dtype=P.dtype)
    if table is None:
        return JointTest(dx, P_post, response, inflation, apply, L.info, zero, zero, one)
    n_used = jnp.sum(L.used)
    stat = L.nis if cfg.joint_test_statistic == "prior" else L.nis_test
    fails = (n_used > 0) & (stat > table[n_used])
    if cfg.on_inconsistent == "inflate":
        # covariance matching: the image noise that explains the observed NIS, λ = NIS/dof,
        # applied to the last linear problem
        lam = jnp.where(fails, stat / jnp.maximum(rows * n_used, 1), 1.0)

        def inflate() -> tuple[Array, Array]:  # the last linear problem with λ R: A / λ, b / λ
            return information_posterior(P, L.info.scaled(lam), sqrtP, spans)[:2]

        dx, P_post = solve_again_where(cfg, fails, inflate, (dx, P_post))
        response = jnp.where(fails, RESPONSE_INFLATED, RESPONSE_NONE).astype(jnp.int32)
        inflation = lam
        info = L.info.scaled(lam)
    else:  # skip
        response = jnp.where(fails, RESPONSE_SKIPPED, RESPONSE_NONE).astype(jnp.int32)
        apply = ~fails
        info = L.info
    return JointTest(dx, P_post, response, inflation, apply, info, zero, zero, one)


def state_test(cfg: FilterConfig, P: Array, t: JointTest, spans: Spans, sqrtP: Array, x_dim: int) -> JointTest:
    """Step 5c: the state-space test of the update (MATH.md §9.10,
    :func:`~jaxnav.iekf.state_statistic`) at ``cfg.state_gate_probability``, on the linear
    problem that step 5b left (``t.info``).  When it fails, the prior of the active state
    (the first ``x_dim`` joint coordinates: live and clones; old stored poses and anchors are
    not inflated) is taken as too small by ``λ = statistic / threshold``, the least inflation
    that would make the correction plausible at the test's level (the statistic of the strongly
    informed directions scales as ``1/λ``; ``statistic / dof`` over-inflates a single
    excursion on the 2-5 informed dof of an update by 5-10×, measured): the joint prior
    becomes ``D P D`` with ``D = diag(√λ I_x, I)`` (semi-definite whenever ``P`` is) and the
    update is solved again from it (its square root ``D L``).  The statistic is always
    computed and reported (``P_inflation = λ``, 1 when the test passed or is off).  The test
    acts only on an update that the joint NIS test accepted (step 5b): when that test failed,
    the measurement model is in doubt and a large correction is no evidence about the prior."""
    stat, s1, s2 = state_statistic(sqrtP, t.info, spans)
    t = t._replace(state_stat=stat, state_dof=s1)
    if cfg.state_gate_probability is None:
        return t
    table = jnp.asarray(chi2_quantile_grid(cfg.state_gate_probability, P.shape[0]))
    threshold = state_test_threshold(s1, s2, table)
    # only an update whose measurement model the joint test accepted says something about the
    # prior: after a failed joint test a large correction is the measurement's doing, and an
    # inflated prior on top of an inflated R would only undo that response (measured: epipolar
    # loop updates with R ×21-27 and then P ×9-626 diverged)
    fails = (stat > threshold) & t.apply & (t.response == RESPONSE_NONE)
    lam = jnp.where(fails, stat / jnp.where(fails, threshold, 1.0), 1.0)
    d = jnp.concatenate([jnp.full((x_dim,), 1.0, P.dtype), jnp.zeros(P.shape[0] - x_dim, P.dtype)])

    def inflate() -> tuple[Array, Array]:
        D = 1.0 + (jnp.sqrt(lam) - 1.0) * d  # (n,) the diagonal of D
        return information_posterior(D[:, None] * P * D[None, :], t.info, D[:, None] * sqrtP, spans)[:2]

    dx, P_post = solve_again_where(cfg, fails, inflate, (t.dx, t.P))
    return t._replace(dx=dx, P=P_post, P_inflation=lam)


__all__ = ["RESPONSES", "RESPONSE_INFLATED", "RESPONSE_NONE", "RESPONSE_SKIPPED", "JointTest", "SolveResult",
           "any_run", "joint_gate_table", "joint_test", "solve_again_where", "state_test"]  # fmt: skip
