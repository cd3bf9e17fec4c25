"""The closed-form residuals and Jacobians the filter uses (:mod:`jaxnav.constraints.analytic`)
against automatic differentiation of the same residuals (MATH.md §11.5, §13 item 8)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.constraints.analytic import full_jacobians, pose_jacobians, residual_and_pose_jacobians
from jaxnav.constraints.autodiff import residual_and_jacobians
from jaxnav.episodes.simulated import filter_inputs, filter_noise, simulate_once
from jaxnav.filter import run_filter
from jaxnav.linearize import raw_residual_fn
from jaxnav.sim import cached_world, get_preset
from jaxnav.types import FilterConfig
from tests.geometry import config
from tests.test_constraints import _configs

METHODS = ["trifocal", "threeview", "epipolar"]


@partial(jax.jit, static_argnames=("method", "normalize"))
def _both(method: str, normalize: bool, p, C, y, Rcb, lev, mask=None):
    """Both forms in one compiled program per method and shape (eager autodiff would compile
    every primitive on its own)."""
    cfg = FilterConfig(method=method, normalize_scale=normalize)
    kw = dict(R_cb=Rcb, lever_arm=lev, mask=mask)
    r, Hp, D = residual_and_pose_jacobians(method, p, C, y, normalize=normalize, **kw)
    ana = (r, *full_jacobians(Hp), D)
    ad = residual_and_jacobians(raw_residual_fn(cfg), p, C, y, **kw)
    return ana, ad


@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "normalized"])
@pytest.mark.parametrize("case", list(_configs()))
@pytest.mark.parametrize("method", METHODS)
def test_closed_form_equals_autodiff(method, case, normalize):
    """``r``, ``H1..H3`` and ``D`` of every method, raw and divided by the baseline scale, on
    noisy and near-degenerate configurations (lever arm and camera rotation included): equal
    to ``jax.jacrev`` of the residual the filter differentiates otherwise, to 1e-9 of each
    block's largest entry (MATH.md §11.5; measured: a few 1e-16, the residual a few 1e-15)."""
    p, C, Rcb, lev, y = _configs()[case]
    ana, ad = _both(method, normalize, p, C, y, Rcb, lev)
    for name, a, b in zip(["r", "H1", "H2", "H3", "D"], ana, ad, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, name
        scale = max(np.abs(b).max(), 1e-300)
        assert np.abs(a - b).max() <= 1e-9 * scale, (name, np.abs(a - b).max() / scale)


def test_masked_features_are_zero_and_the_scale_floor_has_no_gradient():
    """Masked features are zero in every output; with all three camera centres at one point
    the baseline scale sits at its floor, where its gradient is zero in both forms."""
    p, C, Rcb, lev, _, y = config(2, n=4)
    y = y + 0.01
    mask = jnp.asarray([True, False, True, True])
    for method in METHODS:
        ana, ad = _both(method, True, p, C, y, Rcb, lev, mask)
        for a in ana:
            assert np.all(np.asarray(a)[1] == 0)
        # one pose for all three views: the same camera centre three times
        ana, ad = _both(method, True, np.broadcast_to(p[0], (3, 3)), np.broadcast_to(C[0], (3, 3, 3)), y, Rcb, lev)
        for a, b in zip(ana, ad, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-300)


def test_pose_jacobian_columns():
    """``Hp`` holds exactly the ``δp`` and ``φ`` columns of ``H_k``; the rest are zero."""
    Hp = jnp.asarray(np.random.default_rng(0).normal(size=(5, 4, 3, 6)))
    H1, H2, H3 = full_jacobians(Hp)
    assert H1.shape == (5, 4, 15)
    for H in (H1, H2, H3):
        assert np.all(np.asarray(H)[..., 3:6] == 0) and np.all(np.asarray(H)[..., 9:15] == 0)
    np.testing.assert_array_equal(np.asarray(pose_jacobians(H1, H2, H3)), np.asarray(Hp))


@pytest.mark.parametrize("method", METHODS)
def test_filter_with_closed_form_jacobians_equals_autodiff(method):
    """The whole filter (12 s of ``paper-loop``, 24 Gauss-Newton updates with Sampson points,
    leave-one-out linearization points and consensus) gives the same states, covariances and
    accepted features with either Jacobian: they differ by rounding, 1e-15 of an entry, and
    the updates amplify that by the condition of the solve (measured: 2e-11 m, 1.4e-10 of a
    variance); the bounds leave a factor of 500."""
    cfg = get_preset("paper-loop").replace(duration=12.0)
    world, arrays = cached_world(cfg)
    inputs = filter_inputs(world, arrays, simulate_once(arrays, 0, cfg), "sequential")
    noise = filter_noise(cfg)
    a = run_filter(inputs, FilterConfig(method=method), noise)
    b = run_filter(inputs, FilterConfig(method=method, jacobians="autodiff"), noise)
    assert np.abs(np.asarray(a.nav.p) - np.asarray(b.nav.p)).max() <= 1e-8
    assert np.abs(np.asarray(a.P_diag) / np.asarray(b.P_diag) - 1.0).max() <= 1e-7
    np.testing.assert_array_equal(np.asarray(a.feature_used), np.asarray(b.feature_used))
    assert np.asarray(a.used).sum() > 0


def test_autodiff_choice_is_validated():
    with pytest.raises(ValueError, match="jacobians"):
        FilterConfig(jacobians="numeric")
