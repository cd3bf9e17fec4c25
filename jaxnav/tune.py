"""Gradient-based tuning of the noise parameters through the whole filter (issue 6).

The filter (:func:`jaxnav.filter.run_filter`) is one differentiable JAX program, so a loss
over an entire filtered sequence can be differentiated with respect to the noise model and
minimized with optax.  The parameters are unconstrained logarithms of standard deviations
(:class:`NoiseParams`); three losses are provided:

* ``"nll"`` (:func:`nll_loss`): the negative log-likelihood of the innovations of every
  update, ``½ Σ (νᵀ S⁻¹ ν + log det S + n log 2π)`` per scalar row.  It needs no ground truth
  (the prediction-error decomposition of the likelihood of the measurements; for the
  implicit constraints the "measurement" is the pseudo-measurement ``z = −h`` of MATH.md
  §9.1, with ``S = H P Hᵀ + D R_y Dᵀ``).  It is only meaningful without χ² gating: a gate
  would let the loss fall by rejecting features, so :func:`tune` turns the gate off.
* ``"position"`` (:func:`position_loss`): mean squared position error at the keyframes, m².
* ``"nees"`` (:func:`nees_loss`): ``(ln(ANEES / 15))²`` with the 15-state NEES averaged over
  keyframes and sequences; zero for a consistent filter (it does not identify the noise by
  itself: many settings are consistent).

Memory under ``jax.grad`` is bounded by ``FilterConfig.checkpoint`` (on by default): the
camera-interval body is rematerialized in the backward pass.  Several sequences of equal
shapes are filtered one after another with ``lax.map`` (no ``vmap``: batched LAPACK kernels
were seen to deadlock on small CPU machines).

:func:`tune` runs Adam with global-norm clipping and a cosine learning-rate schedule inside
``optax.apply_if_finite``: a step whose gradient is not finite leaves the parameters and the
optimizer state unchanged and is reported in :class:`TuneResult`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jaxnav.choices import LOSSES
from jaxnav.error_state import nav_error
from jaxnav.filter import run_filter, validate
from jaxnav.noise_file import IMU_DENSITIES, IMU_TIMES
from jaxnav.program_cache import on_host, persistent_jit
from jaxnav.types import FilterConfig, FilterInputs, FilterNoise, FilterOutput, ImuNoise, NavState


class NoiseParams(NamedTuple):
    """Unconstrained noise parameters: natural logarithms of standard deviations and times.

    Lossless against :class:`~jaxnav.types.FilterNoise`: ``NoiseParams.from_noise(n).to_noise()``
    gives ``n`` back (every field, the ``P0`` scale and correlation times included), so a
    tuned model is evaluated on held-out data through the same :func:`jaxnav.filter.run_filter`
    path it was tuned on.

    Attributes (each a scalar; ``exp`` gives the physical value):
        log_accel_noise: accelerometer white-noise density ``σ_a``, m/s²/√Hz.
        log_gyro_noise: gyro white-noise density ``σ_g``, rad/s/√Hz.
        log_accel_bias_rw: accelerometer bias random-walk density ``σ_ba``, m/s³/√Hz.
        log_gyro_bias_rw: gyro bias random-walk density ``σ_bg``, rad/s²/√Hz.
        log_pixel_sigma: image noise ``σ_px``, px (1σ per coordinate).
        log_P0_scale: scale ``s`` of the initial standard deviations (``P0 → s² P0``),
            dimensionless; ``0`` keeps the given ``P0``.
        log_tau_a, log_tau_g: bias correlation times, s; ``None`` (the default) for a random
            walk (``tau = inf``), which is then no traced leaf, so that the filter keeps the
            closed-form discretization under ``jax.grad`` (:func:`jaxnav.filter.validate`).

    Which of them :func:`tune` moves is a mask of the same structure
    (:func:`trainable_mask`, :data:`DEFAULT_TRAINABLE`), as dynamax's ``ParameterProperties``.
    """

    log_accel_noise: Array
    log_gyro_noise: Array
    log_accel_bias_rw: Array
    log_gyro_bias_rw: Array
    log_pixel_sigma: Array
    log_P0_scale: Array
    log_tau_a: Array | None = None
    log_tau_g: Array | None = None

    @classmethod
    def from_noise(cls, noise: FilterNoise) -> NoiseParams:
        """From the filter's :class:`~jaxnav.types.FilterNoise` (physical units)."""
        f = lambda x: jnp.log(jnp.asarray(x, dtype=jnp.result_type(float)))  # noqa: E731
        imu = noise.imu
        return cls(f(imu.sigma_a), f(imu.sigma_g), f(imu.sigma_ba), f(imu.sigma_bg), f(noise.pixel_sigma),
                   f(noise.P0_scale), _log_tau(imu.tau_a), _log_tau(imu.tau_g))  # fmt: skip

    def to_noise(self) -> FilterNoise:
        """The :class:`~jaxnav.types.FilterNoise` these parameters stand for (differentiable)."""
        e = jnp.exp
        tau = lambda x: math.inf if x is None else e(x)  # noqa: E731
        imu = ImuNoise(e(self.log_accel_noise), e(self.log_gyro_noise), e(self.log_accel_bias_rw),
                       e(self.log_gyro_bias_rw), tau(self.log_tau_a), tau(self.log_tau_g))  # fmt: skip
        return FilterNoise(imu, e(self.log_pixel_sigma), e(self.log_P0_scale))

    def physical(self) -> dict[str, float]:
        """Physical values, keyed by :data:`PHYSICAL_KEYS` (units in the names)."""
        return {PHYSICAL_KEYS[k]: math.inf if v is None else float(np.exp(np.asarray(v)))
                for k, v in self._asdict().items()}  # fmt: skip

    @classmethod
    def from_physical(cls, values: dict[str, float]) -> NoiseParams:
        """Inverse of :meth:`physical`; a missing key raises ``KeyError`` naming it (the
        correlation times may be absent: random walks)."""
        out = {}
        for k, name in PHYSICAL_KEYS.items():
            if name not in values:
                if k in ("log_tau_a", "log_tau_g"):
                    continue
                raise KeyError(f"noise value {name!r} missing (expected keys: {sorted(PHYSICAL_KEYS.values())})")
            v = float(values[name])
            out[k] = _log_tau(v) if k.startswith("log_tau") else jnp.log(jnp.asarray(v, dtype=jnp.result_type(float)))
        return cls(**out)  # type: ignore[arg-type]

    def scaled(self, factor: float, *, names: tuple[str, ...] | None = None) -> NoiseParams:
        """Every (or the named) standard deviation multiplied by ``factor`` (``P0`` scale and
        correlation times kept)."""
        names = SIGMAS if names is None else names
        return self._replace(**{k: getattr(self, k) + math.log(factor) for k in names})


def _log_tau(tau: object) -> Array | None:
    """``log τ``, or ``None`` for a concrete ``τ = inf`` (random walk)."""
    if not isinstance(tau, jax.core.Tracer) and np.all(np.isinf(np.asarray(tau))):
        return None
    return jnp.log(jnp.asarray(tau, dtype=jnp.result_type(float)))


#: the five noise standard deviations (what ``scaled`` and the default tuning move)
SIGMAS = ("log_accel_noise", "log_gyro_noise", "log_accel_bias_rw", "log_gyro_bias_rw", "log_pixel_sigma")

#: the physical name (unit in the name) of each parameter: the fields of the noise file
#: (:mod:`jaxnav.noise_file`)
PHYSICAL_KEYS: dict[str, str] = {
    "log_accel_noise": IMU_DENSITIES[0],
    "log_gyro_noise": IMU_DENSITIES[1],
    "log_accel_bias_rw": IMU_DENSITIES[2],
    "log_gyro_bias_rw": IMU_DENSITIES[3],
    "log_pixel_sigma": "pixel_sigma_px",
    "log_P0_scale": "initial_sigma_scale",
    "log_tau_a": IMU_TIMES[0],
    "log_tau_g": IMU_TIMES[1],
}


#: what :func:`trainable_mask` holds fixed by default: the ``P0`` scale and the correlation times
DEFAULT_FIXED = ("log_P0_scale", "log_tau_a", "log_tau_g")


def trainable_mask(*, fixed: tuple[str, ...] = DEFAULT_FIXED) -> NoiseParams:
    """A :class:`NoiseParams` of Python bools: ``False`` for the parameters named in ``fixed``
    (field names or :data:`PHYSICAL_KEYS` values), ``True`` for the rest.  The default moves
    the five standard deviations (:data:`SIGMAS`)."""
    by_physical = {v: k for k, v in PHYSICAL_KEYS.items()}
    names = {by_physical.get(f, f) for f in fixed}
    unknown = sorted(names - set(NoiseParams._fields))
    if unknown:
        raise ValueError(f"fixed: unknown parameter {unknown[0]!r}; choose from {NoiseParams._fields}")
    return NoiseParams(*(k not in names for k in NoiseParams._fields))  # type: ignore[arg-type]


#: the default of :attr:`TuneConfig.trainable`: the five standard deviations
DEFAULT_TRAINABLE = trainable_mask()


def filter_with(params: NoiseParams, inputs: FilterInputs, cfg: FilterConfig) -> FilterOutput:
    """:func:`~jaxnav.filter.run_filter` of one sequence with the noise ``params``;
    differentiable in ``params``."""
    return run_filter(inputs, cfg, params.to_noise())


def loss_terms(name: str, out: FilterOutput, truth: NavState | None = None) -> tuple[Array, Array]:
    """``(numerator, denominator)`` of loss ``name`` for one filtered sequence; a batch's loss
    is ``Σ num / Σ den`` (then ``(ln(·/15))²`` for ``"nees"``, :func:`finish_loss`).

    * ``"nll"``: ``Σ ½ (NIS + log det S + dof log 2π)`` over the updates (the NIS and
      ``log det S`` at the prior linearization, MATH.md §9.1) and the number of scalar rows.
    * ``"position"``: ``Σ_k |p̂_k − p_k|²`` (m²) over keyframes after their updates, and ``K``.
    * ``"nees"``: ``Σ_k δx_kᵀ P_k⁻¹ δx_k`` from the second keyframe on, and ``K − 1``.
    """
    if name == "nll":
        return 0.5 * jnp.sum(out.nis + out.logdet + out.dof * jnp.log(2.0 * jnp.pi)), jnp.sum(out.dof)
    if truth is None:
        raise ValueError(f"loss {name!r} needs the ground truth at the keyframes")
    if name == "position":
        d = out.nav.p - truth.p
        return jnp.sum(d * d), jnp.asarray(d.shape[0], d.dtype)
    if name == "nees":
        err = nav_error(truth, out.nav)[1:]
        # one 15 × 15 Cholesky solve per keyframe, in sequence (no batched LAPACK kernel)
        y = jax.lax.map(lambda a: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a[0]), a[1]),
                        (out.P[1:], err))  # fmt: skip
        return jnp.sum(err * y), jnp.asarray(err.shape[0], err.dtype)
    raise ValueError(f"loss must be one of {LOSSES}, got {name!r}")


def finish_loss(name: str, ratio: Array) -> Array:
    """The loss value from ``Σ num / Σ den`` of :func:`loss_terms`."""
    return jnp.log(ratio / 15.0) ** 2 if name == "nees" else ratio


def batch_loss(
    name: str, params: NoiseParams, inputs: FilterInputs, cfg: FilterConfig, truth: NavState | None = None
) -> Array:
    """Loss ``name`` over a batch of sequences (leading axis ``B`` on every leaf of
    ``inputs`` and ``truth``, :func:`stack_inputs`), filtered one after another with
    ``lax.map``: memory and compile size do not grow with ``B``."""

    def one(xs: tuple) -> tuple[Array, Array]:
        inp, tr = xs
        return loss_terms(name, filter_with(params, inp, cfg), tr)

    num, den = jax.lax.map(one, (inputs, truth))
    return finish_loss(name, jnp.sum(num) / jnp.sum(den))


def nll_loss(params: NoiseParams, inputs: FilterInputs, cfg: FilterConfig) -> Array:
    """Innovation negative log-likelihood per scalar row (nats) over a batch of sequences;
    needs no ground truth (see :func:`loss_terms`)."""
    return batch_loss("nll", params, inputs, cfg)


def position_loss(params: NoiseParams, inputs: FilterInputs, cfg: FilterConfig, truth: NavState) -> Array:
    """Mean squared keyframe position error, m², over a batch; ``truth`` ``(B, K, ...)``."""
    return batch_loss("position", params, inputs, cfg, truth)


def nees_loss(params: NoiseParams, inputs: FilterInputs, cfg: FilterConfig, truth: NavState) -> Array:
    """``(ln(ANEES / 15))²``: the 15-state NEES averaged over keyframes (from the second on)
    and sequences, against its expectation 15 for a consistent filter (MATH.md §13 item 15)."""
    return batch_loss("nees", params, inputs, cfg, truth)


def stack_inputs(items: list) -> Any:
    """Stack a list of equal-shape pytrees (e.g. :class:`FilterInputs`) along a new axis 0
    (in NumPy on the host for concrete leaves, :func:`jaxnav.program_cache.on_host`; weakly typed
    leaves with ``jnp.stack``, which keeps them weak: the programs they go to stay the same)."""
    if not items:
        raise ValueError("need at least one sequence")

    def stack(*xs: Any) -> Any:
        if any(getattr(x, "weak_type", False) for x in xs):
            return jnp.stack(xs)
        return on_host(lambda xp, *ys: xp.stack(ys), *xs)

    return jax.tree.map(stack, *items)


@dataclass(frozen=True)
class TuneConfig:
    """Optimizer settings of :func:`tune`.

    Attributes:
        loss: ``"nll"``, ``"position"`` or ``"nees"``.
        steps: optimizer steps.
        learning_rate: Adam's peak step size in log-σ (0.1 changes a σ by about 10 % a step).
        final_lr_fraction: the cosine schedule decays to this fraction of the peak.
        clip_norm: global-norm clipping of the gradient.
        batch_size: sequences per step (``None``: all of them every step); drawn with ``seed``.
        seed: seed of the minibatch draws (the run is reproducible from it).
        trainable: which parameters move, a :class:`NoiseParams` of bools
            (:func:`trainable_mask`; default :data:`DEFAULT_TRAINABLE`, the five standard
            deviations); the others are held at their initial values.
        max_consecutive_errors: stop after this many non-finite steps in a row (each one is
            skipped: parameters and optimizer state unchanged).
    """

    loss: str = "nll"
    steps: int = 100
    learning_rate: float = 0.1
    final_lr_fraction: float = 0.1
    clip_norm: float = 1.0
    batch_size: int | None = None
    seed: int = 0
    trainable: NoiseParams = DEFAULT_TRAINABLE
    max_consecutive_errors: int = 10

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not isinstance(self.trainable, NoiseParams) or not all(isinstance(b, bool) for b in self.trainable):
            raise ValueError(f"trainable must be a NoiseParams of bools (trainable_mask()), got {self.trainable!r}")


class TuneResult(NamedTuple):
    """Outcome of :func:`tune`: final parameters and one entry per step.

    ``loss``/``grad_norm`` ``(steps,)`` at the parameters before each step; ``finite``
    ``(steps,)`` whether that step's loss and gradient were finite (a non-finite step changes
    nothing); ``params`` the parameters before each step (a :class:`NoiseParams` of
    ``(steps,)`` arrays); ``skipped`` the indices of the non-finite steps.
    """

    final: NoiseParams
    loss: np.ndarray
    grad_norm: np.ndarray
    finite: np.ndarray
    params: NoiseParams
    skipped: list[int]


def optimizer(tc: TuneConfig) -> optax.GradientTransformation:
    """Adam with global-norm clipping and a cosine schedule; a non-finite gradient leaves the
    parameters and Adam's moments unchanged (``optax.apply_if_finite``; :func:`tune` stops
    after ``tc.max_consecutive_errors`` of them in a row, before optax would pass one on)."""
    schedule = optax.cosine_decay_schedule(tc.learning_rate, tc.steps, alpha=tc.final_lr_fraction)
    inner = optax.chain(optax.clip_by_global_norm(tc.clip_norm), optax.adam(schedule))
    return optax.apply_if_finite(inner, max_consecutive_errors=2**30)


def _opt_key(tc: TuneConfig) -> TuneConfig:
    """The fields of ``tc`` that the compiled step depends on (the others do not recompile)."""
    return TuneConfig(loss=tc.loss, steps=tc.steps, learning_rate=tc.learning_rate,
                      final_lr_fraction=tc.final_lr_fraction, clip_norm=tc.clip_norm)  # fmt: skip


def _step_program(params: NoiseParams, state: optax.OptState, free: NoiseParams, inp: FilterInputs,
                  truth: NavState | None, cfg: FilterConfig, tc: TuneConfig) -> tuple:  # fmt: skip
    """One optimizer step (traced and compiled once per filter config, optimizer settings and
    shapes: :data:`_step`)."""
    value, g = jax.value_and_grad(batch_loss, argnums=1)(tc.loss, params, inp, cfg, truth)
    g = jax.tree.map(lambda gi, m: jnp.where(m, gi, 0.0), g, free)
    ok = jnp.isfinite(value) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(g)]))
    gnorm = optax.tree.norm(jax.tree.map(lambda gi: jnp.where(ok, gi, 0.0), g))
    g = jax.tree.map(lambda gi: jnp.where(ok, gi, jnp.nan), g)  # a non-finite loss skips the step too
    updates, state = optimizer(tc).update(g, state, params)
    return optax.apply_updates(params, updates), state, value, gnorm, ok


#: the compiled optimizer step, its traced program kept on disk (:mod:`jaxnav.program_cache`)
_step = persistent_jit(_step_program, static_argnames=("cfg", "tc"), name="jaxnav.tune.step")


def tune(
    params0: NoiseParams,
    inputs: FilterInputs,
    cfg: FilterConfig,
    tc: TuneConfig,
    *,
    truth: NavState | None = None,
    progress: Callable[[int, float, NoiseParams], None] | None = None,
) -> TuneResult:
    """Minimize ``tc.loss`` over the noise parameters with optax.

    Args:
        params0: starting point.
        inputs: a batch of sequences (leading axis ``B`` on every leaf, :func:`stack_inputs`).
        cfg: the filter configuration; for ``"nll"`` its χ² gate is switched off (see the
            module docstring).
        tc: :class:`TuneConfig`.
        truth: keyframe truth ``(B, K, ...)``, required by ``"position"`` and ``"nees"``.
        progress: called after every step with ``(step, loss, params after the step)``.

    Returns:
        :class:`TuneResult`.
    """
    if tc.loss != "nll" and truth is None:
        raise ValueError(f"loss {tc.loss!r} needs the ground truth (truth=...)")
    if tc.loss == "nll":
        cfg = dataclasses.replace(cfg, gate_probability=None)
        truth = None
    for k, on in tc.trainable._asdict().items():
        if on and getattr(params0, k) is None:
            raise ValueError(f"trainable {k}: a random walk (tau = inf) has no correlation time to tune; "
                             "start from a finite one")  # fmt: skip
    cfg = validate(inputs, cfg, params0.to_noise(), batched=True)
    B = int(inputs.dts.shape[0])
    bs = B if tc.batch_size is None else min(int(tc.batch_size), B)
    free = NoiseParams(*(None if x is None else jnp.asarray(on) for x, on in zip(params0, tc.trainable, strict=True)))  # type: ignore[arg-type]
    key = _opt_key(tc)
    rng = np.random.default_rng(tc.seed)
    # strong float dtype on every leaf: a weakly typed leaf would compile another program
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(float)), params0)
    state = optimizer(key).init(params)
    losses, norms, oks, hist = [], [], [], []
    bad = 0
    for i in range(tc.steps):
        inp, tr = inputs, truth
        if bs < B:
            idx = np.sort(rng.choice(B, size=bs, replace=False))
            inp = jax.tree.map(lambda x, idx=idx: x[idx], inputs)
            tr = None if truth is None else jax.tree.map(lambda x, idx=idx: x[idx], truth)
        hist.append(params)
        params, state, value, gnorm, ok = _step(params, state, free, inp, tr, cfg=cfg, tc=key)
        losses.append(float(value))
        norms.append(float(gnorm))
        oks.append(bool(ok))
        bad = 0 if oks[-1] else bad + 1
        if progress is not None:
            progress(i, losses[-1], params)
        if bad >= tc.max_consecutive_errors:
            break
    stacked = NoiseParams._make(
        None if getattr(params0, k) is None else np.asarray([float(getattr(h, k)) for h in hist])
        for k in NoiseParams._fields
    )
    finite = np.asarray(oks)
    return TuneResult(params, np.asarray(losses), np.asarray(norms), finite, stacked,
                      [int(i) for i in np.flatnonzero(~finite)])  # fmt: skip
