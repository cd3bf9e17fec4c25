"""Steps 4-5a of a triplet update (:mod:`jaxnav.update`, MATH.md §9.1, §9.8): the iterated
Gauss-Newton solve in information form with the per-feature χ² gate and the consensus
rounds, as one ``fori_loop`` around one traced linearization.

:func:`solve` takes the joint prior and a function that linearizes every feature at given
joint corrections, and returns its final :class:`SolveState`: the correction, the posterior,
the information sums of the last linear problem (all the joint test's re-solve needs,
:func:`jaxnav.consistency.joint_test`), the NIS and ``log det S`` at the prior (the
predictive likelihood) and the NIS of the last linear problem (the joint test's statistic).
Pure functions of arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxnav.consistency import any_run
from jaxnav.iekf import (
    Information,
    Spans,
    feature_nis,
    information_posterior,
    information_sums,
    leave_one_out,
    prior_sqrt,
    select,
    whiten,
)
from jaxnav.linearize import residual_rows
from jaxnav.smallmat import mv
from jaxnav.stats import chi2_quantile
from jaxnav.types import FilterConfig


class SolveState(NamedTuple):
    """The state of an update's iteration loop (:func:`solve`, steps 4-5a of :mod:`jaxnav.update`): the
    features in the solve, each feature's linearization point ``dd (M, n)``, the current
    correction and posterior, the information sums of the last linear problem
    (:class:`~jaxnav.iekf.Information`, ``k × k`` in the columns of :func:`jaxnav.update.joint_spans`:
    all the joint test's re-solve needs, and far smaller to carry than the features' ``H``,
    ``R`` and residuals), the NIS and ``log det S`` at the prior linearization (the filter's
    predictive likelihood, :func:`jaxnav.tune.loss_terms`, and the joint NIS test's default
    statistic), the NIS of the last linear problem (the joint test's statistic with
    ``joint_test_statistic="final"``, :func:`jaxnav.consistency.joint_test`), the iteration
    within the current solve, the consensus drops so far, whether the update is finished,
    and whether the per-feature gate is still to be applied at the first iterate
    (``cfg.regate_below``)."""

    used: Array
    dd: Array
    dx: Array
    P: Array
    info: Information
    nis: Array
    logdet: Array
    nis_test: Array
    it: Array
    dropped: Array
    done: Array
    regate: Array


def solve(
    cfg: FilterConfig,
    P: Array,
    linearize: Callable[[Array], tuple[Array, Array, Array]],
    mask: Array,
    loo_points: bool,
    spans: Spans = None,
    sqrtP: Array | None = None,
    start: Array | None = None,
) -> SolveState:
    """Steps 4-5a: the iterated solve and the consensus rounds, one ``fori_loop`` around one
    traced linearization (issue 15: program size).

    ``P (n, n)`` is the joint prior; ``linearize(dd)`` gives ``(r (M, rows), H (M, rows, k),
    R (M, rows, rows))`` of every feature at its row of the joint corrections ``dd (M, n)``,
    ``H`` in the ``k`` state columns ``spans`` (all ``n`` for ``None``; :func:`jaxnav.update.joint_spans`);
    ``sqrtP``: :func:`~jaxnav.iekf.prior_sqrt` of ``P`` (computed when ``None``); ``start (n,)``:
    the joint correction of the first linearization point (``None``: the prior, 0; the iterated
    smoother's later passes start at the previous pass's smoothed poses, where the gate is
    also applied, and so does a restart after a consensus drop).
    A solve is ``cfg.iterations`` linearizations from the prior with a fixed feature set: the
    first at the prior (its per-feature NIS gates, its NIS and log det S are reported), every
    later one at the points that ``mean_jacobian`` chooses (MATH.md §9.8, docs/consistency.md):

    * ``"leave_one_out"`` (default, ``loo_points``): feature i at the iterate without its own
      influence, δ_j − P⁺ H̃_iᵀ (I − G_i)⁻¹ ẽ_i
      (:func:`~jaxnav.iekf.leave_one_out_corrections`), so that its Jacobian is independent
      of its own image noise (which would bias the mean: an errors-in-variables effect in the
      state) while it still follows the nonlinearity;
    * ``"iterate"``: every feature at the Gauss-Newton iterate δ_j (the iterated EKF).

    The covariance is that of the last linearization.  At the end of a solve the consensus
    re-gate (data snooping, Baarda) tests the used features by the leave-one-out NIS of their
    post-fit residuals in that last linear problem (exact for it, so χ²(rows) for a feature
    that agrees with the rest); the single worst above the gate is dropped (one at a time: one
    gross error inflates the others' post-fit residuals) and the solve restarts from the
    prior, at most ``cfg.consensus`` times.

    The per-feature gate's breakdown (``cfg.regate_below``, with ``cfg.iterations ≥ 2``): when
    the gate at the prior keeps fewer than that fraction of the features, the prior's
    linearization point, not the majority of the features, is taken as wrong (a gate that
    rejects most of the data contradicts the premise that outliers are a minority).  The first
    step then uses every feature, and the gate is applied again at its iterate (the same NIS,
    ``z_j`` against ``H P Hᵀ + R`` of the re-linearized problem); that step's NIS and
    ``log det S`` are the ones reported.  Off by default: on 200 loop-mode runs (first-order
    loop updates) it
    recovers the 3 lost ones but leads one other to a self-consistent wrong solution
    (``docs/consistency.md``, "The gate's breakdown").
    """
    rows = residual_rows(cfg)
    gate = None if cfg.gate_probability is None else chi2_quantile(cfg.gate_probability, rows)
    rounds = cfg.consensus if gate is not None else 0
    regate = gate is not None and cfg.regate_below is not None and cfg.iterations >= 2
    breakdown = float(cfg.regate_below or 0.0)
    M, n = mask.shape[0], P.shape[0]
    k = n if spans is None else sum(b - a for a, b in spans)
    P_kk = select(select(P, spans, 0), spans, 1)  # the prior in the columns H holds
    start_pts = jnp.zeros((M, n), P.dtype) if start is None else jnp.broadcast_to(start.astype(P.dtype), (M, n))
    zf = jnp.zeros((), P.dtype)
    init = SolveState(
        used=mask, dd=start_pts, dx=jnp.zeros(n, P.dtype), P=P, info=Information(jnp.zeros((k, k), P.dtype),
        jnp.zeros(k, P.dtype), zf, zf, zf), nis=zf, logdet=zf, nis_test=zf, it=jnp.asarray(0), dropped=jnp.asarray(0),
        done=jnp.asarray(False), regate=jnp.asarray(False),
    )  # fmt: skip

    if sqrtP is None:  # every step updates from the same prior: one square root
        sqrtP = prior_sqrt(P)

    def step(s: Array, L: SolveState) -> SolveState:
        def work() -> SolveState:
            # a restart after a consensus drop linearizes at the start again (the prior, dd = 0): the same
            # values as the first step's, recomputed rather than carried through every step
            r, H, R = linearize(L.dd)
            z = -r + jnp.einsum("frk,fk->fr", H, select(L.dd, spans))
            used, regate_next = L.used, jnp.asarray(False)
            if gate is not None and not regate:  # the per-feature χ² gate, at the very first linearization only
                used = jax.lax.cond(s == 0, lambda: mask & (feature_nis(P_kk, H, z, R, mask) <= gate), lambda: used)
            elif gate is not None:  # the same, and at the first iterate where it broke down at the prior

                def at_prior() -> tuple[Array, Array]:
                    kept = mask & (feature_nis(P_kk, H, z, R, mask) <= gate)
                    few = jnp.sum(kept) < breakdown * jnp.sum(mask)
                    return jnp.where(few, mask, kept), few

                def at_iterate() -> tuple[Array, Array]:
                    return jax.lax.cond(L.regate, lambda: mask & (feature_nis(P_kk, H, z, R, mask) <= gate),
                                        lambda: L.used), jnp.asarray(False)  # fmt: skip

                used, regate_next = jax.lax.cond(s == 0, at_prior, at_iterate)
            w = whiten(H, z, R, mask)  # one whitening for the solve and the leave-one-out terms
            info = information_sums(w, used)
            dx, P_post, nis_now, logdet_now = information_posterior(P, info, sqrtP, spans)
            dx_k = select(dx, spans)
            start = (L.it == 0) | L.regate  # the NIS of the prior's (or the re-gate's) linearization
            nis, logdet = jnp.where(start, nis_now, L.nis), jnp.where(start, logdet_now, L.logdet)
            snoop = bool(rounds) and gate is not None  # the consensus rounds need the leave-one-out NIS
            loo = corr = None
            if snoop or loo_points:  # both from one G_i = H̃_i P⁺ H̃_iᵀ of the whitened post-fit problem
                loo, corr = leave_one_out(P_post, w.H, w.z - mv(w.H, dx_k), used, nis=snoop, corrections=loo_points,
                                          spans=spans)  # fmt: skip
            if corr is not None:
                dd = dx[None, :] - corr
            else:
                dd = jnp.broadcast_to(dx, (M, n))
            it = L.it + 1
            end = it >= cfg.iterations
            drop = jnp.asarray(False)
            if loo is not None and gate is not None:
                loo = jnp.where(used, loo, -1.0)
                worst = jnp.argmax(loo)
                drop = end & (loo[worst] > gate) & (L.dropped < rounds)
                used = used.at[worst].set(used[worst] & ~drop)
            return SolveState(
                used=used, dd=jnp.where(drop, start_pts, dd), dx=dx, P=P_post, info=info, nis=nis, logdet=logdet,
                nis_test=nis_now, it=jnp.where(drop, 0, it), dropped=L.dropped + drop.astype(L.dropped.dtype),
                done=end & ~drop, regate=regate_next,
            )  # fmt: skip

        if cfg.batch_axis is None:
            return jax.lax.cond(L.done, lambda: L, work)

        def work_where() -> SolveState:  # every run of the batch takes the step; finished ones keep L
            new = work()
            return jax.tree.map(lambda old, nw: jnp.where(L.done, old, nw), L, new)

        return jax.lax.cond(any_run(cfg, ~L.done), work_where, lambda: L)

    return jax.lax.fori_loop(0, cfg.iterations * (rounds + 1), step, init)


__all__ = ["SolveState", "solve"]
