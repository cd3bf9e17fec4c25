"""Noise tuning through the whole filter (issue 6): gradients, recovery, NaN safety."""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.experiments import filter_noise, simulated_batch
from jaxnav.filter import FilterConfig, FilterInputs, FilterOutput
from jaxnav.program_cache import _code_digest, persistent_jit
from jaxnav.sim import get_preset
from jaxnav.tune import (
    LOSSES,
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
from jaxnav.types import NavState

from .conftest import require_data

MEMS = get_preset("mems-loop")
NO_GATE = FilterConfig(gate_probability=None)
RECOVERY = TuneConfig(steps=60, learning_rate=0.15)
#: this file's code: the key of the derivative programs below, kept on disk across test
#: processes (jaxnav.program_cache; its own key covers only jaxnav's code)
_HERE = _code_digest(Path(__file__).read_bytes(), __file__)[:16]


def _losses_of(out: FilterOutput, tr: NavState, names: tuple[str, ...]) -> jax.Array:
    """The losses ``names`` of one filtered sequence ``out``, stacked (one set of compiles)."""
    return jnp.stack([finish_loss(n, jnp.divide(*loss_terms(n, out, tr))) for n in names])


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


def _fresh_process(code: str, timeout: float = 900):  # noqa: ANN202
    """Run ``code`` in a new Python process at the repository root (``subprocess.run``
    result): compiling the big derivative programs late in one long pytest process
    segfaulted XLA:CPU in CI (``backend_compile``) although each passes alone, so the tests
    that compile ``jax.grad`` of the whole filter do it in a process of their own."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    # float64 and the shared compilation cache, as in conftest.py
    code = "from jaxnav.jax_setup import configure_jax\nconfigure_jax()\n" + code
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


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
    r = _fresh_process("from tests.test_tune import _recovery_checks\n_recovery_checks()")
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


def _gradient_check() -> None:
    """Forward and reverse mode (first order) of the three losses of one filtered sequence
    (stacked into one vector: one set of compiles) with respect to all six log parameters, at
    a point 2x off the truth, checked as ``jax.test_util.check_grads`` does it.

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
    kw = dict(inp=inp, tr=tr, cfg=NO_GATE, names=tuple(LOSSES))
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
        w = jnp.asarray(rng.standard_normal(3))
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
    r = _fresh_process("from tests.test_tune import _gated_gradient_check\n_gated_gradient_check()\nprint('GATED OK')")
    assert r.returncode == 0 and "GATED OK" in r.stdout, r.stderr[-3000:]


def test_loss_gradients_match_finite_differences():
    """Runs :func:`_gradient_check` in a fresh process: compiling the derivative programs late
    in one long pytest process segfaulted XLA:CPU in CI twice (``backend_compile``), while the
    same check passes alone."""

    code = ("import jax; jax.config.update('jax_enable_x64', True)\n"
            "from tests.test_tune import _gradient_check\n_gradient_check()\nprint('GRADIENTS OK')")  # fmt: skip
    r = _fresh_process(code)
    assert r.returncode == 0 and "GRADIENTS OK" in r.stdout, r.stderr[-3000:]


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


def test_position_tuning_on_real_euroc_imu_beats_the_datasheet_on_held_out_sequences(tmp_path):
    """Real IMU (issue 6): ``benchmarks/tune_euroc.py`` in a fresh process (see the gradient
    check), tuning the four IMU densities with the position loss on 20 s segments of V1_02
    and V1_03 (real IMU, synthetic features along the real truth; 4 segments, 10 Adam steps)
    from the ``sensor.yaml`` datasheet values, then filtering 5 held-out 20 s segments of
    V1_01, V2_02 and MH_01.  Asserted: the tuned values give a lower position RMSE than the
    datasheet in aggregate (geometric mean of the paired ratios < 1) and in most runs.
    Measured 2026-12-15 (the consistent update of issue 13): ratio 0.827, 5 of 5 runs better
    (datasheet 0.054 / 0.089 / 0.213 / 0.196 / 0.048 m, tuned 0.044 / 0.070 / 0.187 / 0.138 /
    0.047 m), 149 s.  The full benchmark (5 training segments of V1_02, V1_03, MH_03; 16
    held-out runs over 5 sequences; measured before issue 13): 0.872, 12 of 16, lower median
    on every held-out sequence."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    require_data("euroc_imu_groundtruth")
    root = Path(__file__).resolve().parents[1]
    args = ["--train", "V1_02,V1_03", "--held", "V1_01,V2_02,MH_01", "--seeds", "1", "--steps", "10",
            "--losses", "position", "--out", str(tmp_path)]  # fmt: skip
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "tune_euroc.py"), *args], cwd=root,
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"), capture_output=True, text=True,
                       timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    print(r.stdout[-1500:])
    rep = json.loads((tmp_path / "tune_euroc.json").read_text())
    assert len(rep["held_out_rmse_m"]) >= 4
    assert rep["geometric_mean_ratio_to_datasheet"]["position"] < 1.0
    assert rep["fraction_better_than_datasheet"]["position"] > 0.5
