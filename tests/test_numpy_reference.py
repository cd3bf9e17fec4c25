"""The plain-NumPy reference filter (``tests/reference/numpy_filter.py``) agrees with ``run_filter``.

The reference is what ``benchmarks/bench_filter.py`` times JAX against; this keeps it honest:
same default configuration (trifocal rows=3, clone mode, sequential updates, χ² gate, two
Gauss-Newton iterations, scale normalization, closed-form Φ/Q_d), analytic Jacobians in NumPy.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxnav.episodes.simulated import filter_inputs, filter_noise
from jaxnav.filter import run_filter
from jaxnav.sim import build_world, get_preset, simulate_run, world_arrays
from jaxnav.types import FilterConfig
from tests.reference import numpy_filter

#: The README's claim: the NumPy reference matches ``run_filter`` to 1e-9 m.  Both are float64
#: with the same formulas and different summation orders, so they differ by rounding
#: (3e-13 m measured on these 3 s); a wrong Jacobian, gate or clone term moves the position
#: by millimetres or more.
_P_ATOL = 1e-9


def test_numpy_reference_matches_run_filter():
    cfg = get_preset("paper-loop").replace(duration=3.0, max_features=16)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=cfg)
    inputs = filter_inputs(w, arrays, run, "sequential")
    noise = filter_noise(cfg)
    out = run_filter(inputs, FilterConfig(), noise)
    ref = numpy_filter.run_filter_numpy(inputs, noise, FilterConfig())
    assert int(np.sum(np.asarray(out.dof)[:, 0] > 0)) >= 3  # several trifocal updates ran
    np.testing.assert_array_equal(np.asarray(out.used)[:, 0], ref["used"])
    np.testing.assert_allclose(np.asarray(out.nav.p), ref["p"], rtol=0, atol=_P_ATOL)
    Pn = np.diagonal(ref["P"], axis1=1, axis2=2)
    np.testing.assert_allclose(np.asarray(out.P_diag), Pn, rtol=1e-9, atol=0)
    np.testing.assert_allclose(np.asarray(out.nis)[:, 0], ref["nis"], rtol=1e-9, atol=1e-9)


def test_numpy_reference_matches_the_consensus_regate():
    """Same 3 s run with two features per triplet moved by a few pixels in the third image
    (small enough for some to pass the prior gate): the data-snooping rounds drop features
    (fewer used than with ``consensus=0``) and JAX and NumPy drop the same ones."""
    import jax.numpy as jnp

    cfg = get_preset("paper-loop").replace(duration=3.0, max_features=16)
    w = build_world(cfg)
    arrays = world_arrays(w)
    run = jax.jit(simulate_run, static_argnames="cfg")(arrays, jax.random.key(0), cfg=cfg)
    inputs = filter_inputs(w, arrays, run, "sequential")
    sch = inputs.schedule
    uv = np.asarray(sch.seq_uv).copy()
    uv[:, :2, 2, 0] += 4.0 * cfg.pixel_sigma
    uv[:, :2, 2, 1] -= 3.0 * cfg.pixel_sigma
    inputs = inputs._replace(schedule=sch._replace(seq_uv=jnp.asarray(uv)))
    noise = filter_noise(cfg)
    plain = run_filter(inputs, FilterConfig(consensus=0), noise)
    out = run_filter(inputs, FilterConfig(), noise)
    ref = numpy_filter.run_filter_numpy(inputs, noise, FilterConfig())
    assert np.sum(np.asarray(out.used)[:, 0]) < np.sum(np.asarray(plain.used)[:, 0])
    np.testing.assert_array_equal(np.asarray(out.used)[:, 0], ref["used"])
    np.testing.assert_allclose(np.asarray(out.nav.p), ref["p"], rtol=0, atol=_P_ATOL)
    np.testing.assert_allclose(np.asarray(out.nis)[:, 0], ref["nis"], rtol=1e-9, atol=1e-9)
