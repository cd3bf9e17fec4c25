"""Noise tuning through the whole filter (issue 6): gradients, recovery, NaN safety."""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.episodes.simulated import filter_noise, simulated_batch
from jaxnav.program_cache import _code_digest, persistent_jit
from jaxnav.sim import get_preset
from jaxnav.smooth import rts_pass
from jaxnav.tune import (
    SIGMAS,
    NoiseParams,
    TuneConfig,
    filter_with,
    finish_loss,
    loss_terms,
    nll_loss,
    trainable_mask,
    tune,
)
from jaxnav.types import FilterConfig, FilterInputs, FilterOutput, NavState

from .conftest import compile_bound_env

MEMS = get_preset("mems-loop")
#: no χ² gate (smooth losses), with the smoother's tape so the gradient checks can go through the RTS pass too
NO_GATE = FilterConfig(gate_probability=None, smoother_tape=True)
#: a test-only loss: the mean squared error of the smoothed keyframe positions (m², MATH.md §16)
SMOOTHED = "smoothed_position"
RECOVERY = TuneConfig(steps=60, learning_rate=0.15)
#: this file's code: the key of the derivative programs below, kept on disk across test
#: processes (jaxnav.program_cache; its own key covers only jaxnav's code)
_HERE = _code_digest(Path(__file__).read_bytes(), __file__)[:16]


def _losses_of(out: FilterOutput, tr: NavState, names: tuple[str, ...]) -> jax.Array:
    """The losses ``names`` of one filtered sequence ``out``, stacked (one set of compiles);
    :data:`SMOOTHED` runs the RTS pass (:func:`jaxnav.smooth.rts_pass`) over the filter's tape."""

    def one(n: str) -> jax.Array:
        if n == SMOOTHED:
            assert out.tape is not None
            d = rts_pass(out.nav, out.nav_prior, out.tape).nav.p - tr.p
            return jnp.mean(jnp.sum(d * d, axis=-1))
        return finish_loss(n, jnp.divide(*loss_terms(n, out, tr)))

    return jnp.stack([one(n) for n in names])


def _losses(q: NoiseParams, inp: FilterInputs, tr: NavState, cfg: FilterConfig, names: tuple[str, ...]) -> jax.Array:
    return _losses_of(filter_with(q, inp, cfg), tr, names)


def _losses_and_output(q: NoiseParams, inp: FilterInputs, tr: NavState, cfg: FilterConfig,
                       names: tuple[str, ...]) -> tuple[jax.Array, FilterOutput]:  # fmt: skip
    out = filter_with(q, inp, cfg)  # filtered once for both
    return _losses_of(out, tr, names), out


def _jvp(q: NoiseParams, v: NoiseParams, inp: FilterInputs, tr: NavState, cfg: FilterConfig,
         names: tuple[str, ...]) -> jax.Array:  # fmt: skip
    return jax.jvp(lambda x: _losses(x, inp, tr, cfg, names), (q,), (v,))[1]


def _vjp(q: NoiseParams, w: jax.Array, inp: FilterInputs, tr: NavState, cfg: FilterConfig,
         names: tuple[str, ...]) -> NoiseParams:  # fmt: skip
    return jax.vjp(lambda x: _losses(x, inp, tr, cfg, names), q)[1](w)[0]


def _grad_sum(
    q: NoiseParams, inp: FilterInputs, tr: NavState, cfg: FilterConfig, names: tuple[str, ...]
) -> NoiseParams:
    return jax.grad(lambda x: jnp.sum(_losses(x, inp, tr, cfg, names)))(q)


_STATIC = ("cfg", "names")
losses_fn = persistent_jit(_losses, static_argnames=_STATIC, name=f"tests.test_tune.losses:{_HERE}")
fwd_fn = persistent_jit(_losses_and_output, static_argnames=_STATIC, name=f"tests.test_tune.fwd:{_HERE}")
jvp_fn = persistent_jit(_jvp, static_argnames=_STATIC, name=f"tests.test_tune.jvp:{_HERE}")
vjp_fn = persistent_jit(_vjp, static_argnames=_STATIC, name=f"tests.test_tune.vjp:{_HERE}")
grad_fn = persistent_jit(_grad_sum, static_argnames=_STATIC, name=f"tests.test_tune.grad:{_HERE}")


@pytest.fixture(scope="module")
def tiny():
    """3 s of mems-loop with 12 feature slots: one sequence, small shapes (fast compiles)."""
    cfg = MEMS.replace(duration=3.0, max_features=12)
    _, inputs, truth = simulated_batch(cfg, [3])
    return cfg, inputs, truth


def _fresh_process(code: str, timeout: float = 900, *, compile_bound: bool = True):  # noqa: ANN202
    """Run ``code`` in a new Python process at the repository root (``subprocess.run``
    result): compiling the big derivative programs late in one long pytest process
    segfaulted XLA:CPU in CI (``backend_compile``) although each passes alone, so the tests
    that compile ``jax.grad`` of the whole filter do it in a process of their own
    (``compile_bound``: at :func:`tests.conftest.compile_bound_env`'s optimization level, for
    the checks whose cost is the compile; the 60-step recovery runs long enough that the
    optimized code pays: 153 s against 225 s measured)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    # float64 and the shared compilation cache, as in conftest.py
    code = "from jaxnav.jax_setup import configure_jax\nconfigure_jax()\n" + code
    env = compile_bound_env() if compile_bound else dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def _recovery_checks() -> None:
    """Both checks on the recovery data (4 runs of 12 s of mems-loop, independent image noise
    per update), sharing one compiled optimizer step; prints ``<NAME> OK`` or the failure."""
    import traceback

    jax.config.update("jax_enable_x64", True)
    cfg = MEMS.replace(duration=12.0)
    _, inputs, _ = simulated_batch(cfg, range(4))
    true = NoiseParams.from_noise(filter_noise(cfg))
    for name, check in (("RECOVERY", _check_recovery), ("NONFINITE", _check_non_finite)):
        try:
            check(inputs, true)
            print(f"{name} OK", flush=True)
        except Exception:  # reported to the test in the parent process
            print(f"{name} FAILED\n{traceback.format_exc()}", flush=True)


@pytest.fixture(scope="module")
def recovery_run():
    """:func:`_recovery_checks` in a fresh process (see :func:`_fresh_process`)."""
    r = _fresh_process("from tests.test_tune import _recovery_checks\n_recovery_checks()", compile_bound=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_noise_params_round_trip():
    """Lossless (issue 16): every field of FilterNoise comes back, the P0 scale and finite
    correlation times included."""
    base = filter_noise(MEMS)
    noise = base._replace(imu=base.imu._replace(tau_a=300.0, tau_g=jnp.asarray(120.0)), P0_scale=1.7)
    back = NoiseParams.from_noise(noise).to_noise()
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(noise), strict=True):
        assert float(a) == pytest.approx(float(b), rel=1e-12)
    p = NoiseParams.from_noise(base)
    assert p.log_tau_a is None and np.isinf(p.to_noise().imu.tau_a) and float(p.to_noise().P0_scale) == 1.0
    phys = p.physical()
    assert phys["pixel_sigma_px"] == pytest.approx(0.5)
    assert phys["accel_noise_density_m_s2_per_sqrt_hz"] == pytest.approx(6.0e-3)
    q = NoiseParams.from_physical(phys)
    assert all(float(a) == pytest.approx(float(b), abs=1e-12) for a, b in zip(p, q, strict=True) if a is not None)
    assert q.log_tau_a is None and q.log_tau_g is None  # random walks: no traced leaf
    s = p.scaled(5.0)
    assert math.exp(float(s.log_gyro_noise - p.log_gyro_noise)) == pytest.approx(5.0)
    assert float(s.log_P0_scale) == float(p.log_P0_scale)
    assert s.log_tau_a is None
    del phys["accel_bias_correlation_time_s"]  # optional: a random walk
    assert NoiseParams.from_physical(phys).log_tau_a is None
    del phys["pixel_sigma_px"]
    with pytest.raises(KeyError, match="pixel_sigma_px"):
        NoiseParams.from_physical(phys)


def test_trainable_mask():
    m = trainable_mask()
    assert [k for k, on in m._asdict().items() if on] == list(SIGMAS)
    m = trainable_mask(fixed=("pixel_sigma_px", "log_tau_a"))  # physical or field names
    assert not m.log_pixel_sigma and not m.log_tau_a and m.log_tau_g and m.log_P0_scale
    with pytest.raises(ValueError, match="unknown parameter 'sigma'"):
        trainable_mask(fixed=("sigma",))
    with pytest.raises(ValueError, match="NoiseParams of bools"):
        TuneConfig(trainable=("log_pixel_sigma",))  # type: ignore[arg-type]


def test_nll_is_lowest_near_the_true_pixel_noise(tiny):
    """The innovation NLL (no truth needed) at the true pixel sigma beats 2x too small or too
    large: the image noise dominates the innovations, so the NLL's curvature in it is large."""
    _, inputs, _ = tiny
    p = NoiseParams.from_noise(filter_noise(MEMS))
    f = jax.jit(lambda q: nll_loss(q, inputs, NO_GATE))
    at = float(f(p))
    for k in (0.5, 2.0):
        assert float(f(p.scaled(k, names=("log_pixel_sigma",)))) > at


def _check_recovery(inputs, true) -> None:  # noqa: ANN001
    res = tune(true.scaled(5.0), inputs, FilterConfig(), RECOVERY)
    ratio = {k: float(np.exp(res.final[i] - true[i])) for i, k in enumerate(NoiseParams._fields) if true[i] is not None}
    print("tuned / true:", {k: round(float(v), 3) for k, v in ratio.items()})
    assert not res.skipped and len(res.loss) == RECOVERY.steps
    for k in ("log_pixel_sigma", "log_gyro_noise", "log_accel_bias_rw"):
        assert abs(math.log(ratio[k])) < math.log(1.25), (k, ratio[k])
    for k in ("log_accel_noise", "log_gyro_bias_rw"):
        assert abs(math.log(ratio[k])) < 3 * 0.31, (k, ratio[k])
    assert ratio["log_P0_scale"] == 1.0  # held fixed by default
    assert res.loss[-1] < res.loss[0]


def _check_non_finite(inputs, true) -> None:  # noqa: ANN001
    p = true.scaled(5.0)._replace(log_P0_scale=jnp.asarray(400.0))
    everything = trainable_mask(fixed=("log_tau_a", "log_tau_g"))  # the P0 scale moves too
    tc = TuneConfig(steps=RECOVERY.steps, learning_rate=RECOVERY.learning_rate, trainable=everything,
                    max_consecutive_errors=3)  # fmt: skip
    res = tune(p, inputs, FilterConfig(), tc)
    assert res.skipped == [0, 1, 2] and not res.finite.any() and len(res.loss) == 3
    assert all(float(a) == float(b) for a, b in zip(jax.tree.leaves(res.final), jax.tree.leaves(p), strict=True))


def test_nll_tuning_recovers_the_true_noise(recovery_run):
    """Recovery (issue 6): 4 runs of 12 s of mems-loop (truth: the filter's own models,
    independent image noise per update), every sigma started 5x too large, 60 Adam steps.

    Tolerances from the Cramér-Rao bound of these data, ``sd(ln σ) = diag(F⁻¹)^½`` with ``F``
    the Hessian of the total NLL at the truth (``benchmarks/bench_tune.py --crb``; measured
    per 20 s run: σ_a 0.47, σ_g 0.12, σ_ba 0.13, σ_bg 0.48, σ_px 0.007; the information grows
    with the data, so for 4 runs of 12 s each is ×√(20/12)/2: 0.30, 0.077, 0.084, 0.31,
    0.0045).  Pixel σ, σ_g and σ_ba must come within 25 % (>= 2.7 CRB σ); σ_a and σ_bg,
    which these data determine only to ±31 %, within 3 CRB σ (a factor 2.5), i.e. well inside
    the 5x start.  Measured: 1.055, 0.992, 1.051, 0.88, 0.993 (σ_a, σ_g, σ_ba, σ_bg, σ_px).
    """
    print(recovery_run)
    assert "RECOVERY OK" in recovery_run, recovery_run[-3000:]


def test_non_finite_gradient_is_skipped_and_reported(recovery_run):
    """A step whose loss is not finite changes nothing: a P0 scale of e^400 overflows the
    covariance to inf, so every step is non-finite; the parameters stay at the start, the
    steps are reported, and the loop stops after ``max_consecutive_errors`` (same shapes and
    optimizer settings as the recovery test, so the compiled step is reused)."""
    assert "NONFINITE OK" in recovery_run, recovery_run[-3000:]
