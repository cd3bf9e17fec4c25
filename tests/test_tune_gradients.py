"""Derivatives through the whole filter (issue 6): ``jax.jvp``/``jax.vjp``/``jax.grad`` of the
tuning losses against finite differences, with and without the χ² gate, and the checkpointed
camera-interval body against the plain one.  (Moved from ``test_tune.py`` so that the suite's
two heaviest gradient files run on both pytest-xdist workers at once.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.choices import LOSSES
from jaxnav.episodes.simulated import filter_noise, simulated_batch
from jaxnav.tune import NoiseParams
from jaxnav.types import FilterConfig

from .test_tune import MEMS, NO_GATE, SMOOTHED, _fresh_process, fwd_fn, grad_fn, jvp_fn, losses_fn, vjp_fn


def _gradient_check() -> None:
    """Forward and reverse mode (first order) of the three losses of one filtered sequence,
    and of the smoothed positions' mean squared error (filter, then the RTS pass over its
    tape: the gradient through the smoother end to end, issue 33), stacked into one vector
    (one set of compiles), with respect to all six log parameters, at a point 2x off the
    truth, checked as ``jax.test_util.check_grads`` does it.

    The JVP along random directions is compared with central finite differences (step 1e-4
    in log-sigma).  In float64 the central-difference truncation error is about
    eps^2 |f'''| / 6, 1e-8 relative here, so rtol = 1e-5 leaves room for that and still
    catches a wrong derivative (a missing chain-rule term is an O(1) relative error).
    Reverse mode is then checked the way check_grads' "rev" mode does it, ``<w, J v>`` (JVP)
    against ``<Jᵀ w, v>`` (VJP) for random ``v``, ``w``, but with the JVP and VJP inside
    ``jit``: check_grads transposes the jitted function eagerly, and compiling that separate
    backward program crashed XLA:CPU once in CI (segmentation fault in ``backend_compile``).
    No χ² gate: gating makes the losses piecewise in the set of features used.
    """
    _, inputs, truth = simulated_batch(MEMS.replace(duration=3.0, max_features=12), [3])
    inp, tr = jax.tree.map(lambda x: x[0], (inputs, truth))
    p = NoiseParams.from_noise(filter_noise(MEMS)).scaled(2.0)
    names = (*LOSSES, SMOOTHED)
    kw = dict(inp=inp, tr=tr, cfg=NO_GATE, names=names)
    losses = lambda q: losses_fn(q, **kw)  # noqa: E731
    jvp = lambda q, v: jvp_fn(q, v, **kw)  # noqa: E731
    vjp = lambda q, w: vjp_fn(q, w, **kw)  # noqa: E731

    assert np.all(np.isfinite(np.asarray(losses(p))))
    rng = np.random.default_rng(0)
    eps = 1e-4
    for _ in range(2):
        v = NoiseParams(*(jnp.asarray(x) for x in rng.standard_normal(6)))  # random walks: no tau leaves
        # forward mode against central differences along v, check_grads' "fwd" criterion
        # (one compiled JVP shared with the reverse-mode check below)
        shift = lambda k: jax.tree.map(lambda a, b: a + k * eps * b, p, v)  # noqa: B023, E731
        fd = (np.asarray(losses(shift(1.0))) - np.asarray(losses(shift(-1.0)))) / (2 * eps)
        np.testing.assert_allclose(np.asarray(jvp(p, v)), fd, rtol=1e-5, atol=1e-6)
        w = jnp.asarray(rng.standard_normal(len(names)))
        lhs = float(jnp.dot(w, jvp(p, v)))
        rhs = float(sum(a * b for a, b in zip(jax.tree.leaves(vjp(p, w)), jax.tree.leaves(v), strict=True)))
        # the two evaluate one derivative through different orders of operations on covariances
        # spanning 1e-10 to 1e2 (condition ~1e12): rounding reaches ~1e-9 relative (measured
        # 1.0e-9); 1e-6 is far below the O(1) error of a wrong derivative
        assert rhs == pytest.approx(lhs, rel=1e-6), (lhs, rhs)


def _gated_gradient_check() -> None:
    """The configuration tuned with a truth loss (``FilterConfig()``: χ² gate, two consensus
    rounds and the joint NIS test on; ``tune`` keeps them for ``"position"`` and ``"nees"``).

    Gating makes the losses piecewise in the set of features used, so the derivative is
    checked at a point where that set, and every update's response, is the same at
    ``p ± eps v`` (asserted), like :func:`_gradient_check`: the JVP against central
    differences (rtol 1e-5, the same truncation bound).

    Then ``jax.grad`` with the camera-interval body checkpointed equals ``jax.grad`` without:
    the checkpoint recomputes the same forward operations in the backward pass, so the two
    differ by rounding only (measured 3e-12 relative; rtol 1e-9, while a dropped or wrongly
    saved residual is an O(1) error).  This part uses the cheapest update (epipolar, one
    iteration, no consensus, gate on): a reverse-mode program of the default update compiles
    in 80-120 s, this one in 45-60 s, and the checkpoint wraps the same body either way.
    """
    _, inputs, truth = simulated_batch(MEMS.replace(duration=3.0, max_features=12), [3])
    inp, tr = jax.tree.map(lambda x: x[0], (inputs, truth))
    # every σ 30 % low: the gate rejects one of the 20 features of the two updates
    p = NoiseParams.from_noise(filter_noise(MEMS)).scaled(0.7)
    names = ("position", "nees")
    kw = dict(inp=inp, tr=tr, names=names)
    fwd = lambda q: fwd_fn(q, cfg=FilterConfig(), **kw)  # noqa: E731
    jvp = lambda q, v: jvp_fn(q, v, cfg=FilterConfig(), **kw)  # noqa: E731
    eps = 1e-4
    v = NoiseParams(*(jnp.asarray(x) for x in np.random.default_rng(1).standard_normal(6)))
    vals = {}
    for k in (0.0, -1.0, 1.0):
        val, out = fwd(jax.tree.map(lambda a, b, k=k: a + k * eps * b, p, v))
        vals[k] = np.asarray(val)
        if k == 0.0:
            used0, resp0 = np.asarray(out.feature_used), np.asarray(out.response)
            rejected = np.asarray(inp.schedule.seq_mask) & ~used0[:, 0]
            assert used0.sum() >= 10 and rejected.any()  # updates ran, and the gate did reject
        else:
            np.testing.assert_array_equal(np.asarray(out.feature_used), used0)
            np.testing.assert_array_equal(np.asarray(out.response), resp0)
    fd = (vals[1.0] - vals[-1.0]) / (2 * eps)
    np.testing.assert_allclose(np.asarray(jvp(p, v)), fd, rtol=1e-5, atol=1e-8)

    cheap = dict(method="epipolar", iterations=1, consensus=0, joint_gate_probability=None)
    g = {c: grad_fn(p, cfg=FilterConfig(checkpoint=c, **cheap), **kw) for c in (True, False)}
    for a, b in zip(jax.tree.leaves(g[True]), jax.tree.leaves(g[False]), strict=True):
        assert float(a) == pytest.approx(float(b), rel=1e-9, abs=1e-15), (float(a), float(b))
    assert max(abs(float(a)) for a in jax.tree.leaves(g[True])) > 1e-3  # not a vacuous zero


def test_gated_config_gradients_and_checkpoint():
    """:func:`_gated_gradient_check` in a fresh process (see :func:`_fresh_process`)."""
    r = _fresh_process(
        "from tests.test_tune_gradients import _gated_gradient_check\n_gated_gradient_check()\nprint('GATED OK')"
    )
    assert r.returncode == 0 and "GATED OK" in r.stdout, r.stderr[-3000:]


def test_loss_gradients_match_finite_differences():
    """Runs :func:`_gradient_check` in a fresh process: compiling the derivative programs late
    in one long pytest process segfaulted XLA:CPU in CI twice (``backend_compile``), while the
    same check passes alone."""

    code = ("import jax; jax.config.update('jax_enable_x64', True)\n"
            "from tests.test_tune_gradients import _gradient_check\n"
            "_gradient_check()\nprint('GRADIENTS OK')")  # fmt: skip
    r = _fresh_process(code)
    assert r.returncode == 0 and "GRADIENTS OK" in r.stdout, r.stderr[-3000:]
