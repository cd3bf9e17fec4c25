"""Running the filter's methods on an :class:`~jaxnav.episodes.episode.Episode` (the results
side of ``jaxnav run``, ``batch`` and the Monte Carlos): a method name's
:class:`~jaxnav.types.FilterConfig` (:func:`filter_config`, the truth-Jacobian reference
``"<method>-ideal"``), one method on an episode with its smoother and update timing
(:func:`run_method`), every method (:func:`run_pipeline`).

**Update time** (:func:`time_updates`): wall-clock time of one compiled triplet update of the
filter (``jaxnav.filter.triplet_update``: residuals and autodiff Jacobians over the ``M``
feature slots, χ² gating, the iterated implicit-EKF update, Joseph form, injection), jitted on
its own and called once per scheduled keyframe after a warm-up call, with
``block_until_ready``; it excludes the IMU propagation and includes Python dispatch.  With
static shapes its cost depends on the slot count ``M``, not on how many slots are valid.
"""

from __future__ import annotations

import functools
import time

import jax
import numpy as np

from jaxnav.choices import METHODS
from jaxnav.episodes.episode import Episode
from jaxnav.episodes.load import PipelineError
from jaxnav.filter import run_filter, triplet_update
from jaxnav.results import MethodResult, summarize
from jaxnav.types import FilterConfig

#: suffix of a method name that asks for the truth-Jacobian reference ("ideal EKF") of that
#: method: ``"trifocal-ideal"`` is trifocal with ``H`` and ``D`` at the true states and pixels
IDEAL = "-ideal"


def filter_config(method: str, updates: str, **kw: object) -> FilterConfig:
    """:class:`FilterConfig` for a method and update mode (``ins`` ignores the mode).

    ``"<method>-ideal"`` (:data:`IDEAL`) gives the truth-Jacobian reference of ``<method>``
    (``jacobians_at="truth"``, standard coordinates), which needs ``FilterInputs.reference``.
    """
    if method.endswith(IDEAL):
        kw = {"coordinates": "standard", **kw, "jacobians_at": "truth"}
        method = method[: -len(IDEAL)]
    return FilterConfig(method=method, updates="sequential" if method == "ins" else updates, **kw)  # type: ignore[arg-type]


def check_methods(methods: tuple[str, ...]) -> None:
    """Raise ``ValueError`` for a method name that is neither one of :data:`METHODS`
    nor ``"<constraint>-ideal"``."""
    for m in methods:
        base = m[: -len(IDEAL)] if m.endswith(IDEAL) else m
        if base not in METHODS or (base == "ins" and m != base):
            raise ValueError(
                f"unknown method {m!r}; choose from {METHODS} or a constraint with the suffix {IDEAL!r} "
                "(its truth-Jacobian reference)"
            )


#: one triplet update on its own, jitted once per configuration and shapes (:func:`time_updates`)
_UPDATE = jax.jit(triplet_update, static_argnames=("config",))


def time_updates(ep: Episode, cfg, out, *, max_updates: int | None = None) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Wall time (ms) of each scheduled sequential update, alone (module docstring).

    The update (:func:`jaxnav.filter.triplet_update`, the filter's own) is evaluated at the
    filter's prior state at that keyframe (``nav_prior``) with the stored keyframe poses and a
    joint prior built from the keyframe covariances, so its inputs are realistic; its cost
    does not depend on the values.  Returns ``(ms (U,), keyframes (U,))``.
    """
    import jax.numpy as jnp

    if cfg.method == "ins":
        return np.zeros(0), np.zeros(0, np.int64)
    sched = ep.inputs.schedule
    ks = np.nonzero(np.asarray(sched.do_seq))[0]
    if max_updates is not None:
        ks = ks[:max_updates]
    if len(ks) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    from scipy.linalg import block_diag

    f = functools.partial(_UPDATE, cfg)
    # each update's arguments are gathered in NumPy and moved in one device_put (eager jnp ops
    # would each load a program: jaxnav.program_cache.on_host)
    P, p_kf, C_kf = np.asarray(out.P), np.asarray(out.nav.p), np.asarray(out.nav.C)
    nav_prior = jax.tree.map(np.asarray, out.nav_prior)
    uv, mask, idx = np.asarray(sched.seq_uv), np.asarray(sched.seq_mask), np.asarray(sched.seq_idx)
    sigma = jnp.asarray(ep.noise.pixel_sigma)
    pose = np.ix_([0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8])

    def args(k: int) -> tuple:
        i1, i2 = (int(x) for x in idx[k])
        joint = block_diag(P[k - 1], P[i2][pose], P[i1][pose])
        nav = jax.tree.map(lambda a: a[k], nav_prior)
        host = (nav, joint, p_kf[[i1, i2]], C_kf[[i1, i2]], uv[k], mask[k])
        return (ep.inputs.camera, sigma, *jax.device_put(host))

    jax.block_until_ready(f(*args(int(ks[0]))))  # compile and warm up
    jax.block_until_ready(f(*args(int(ks[0]))))
    ms = []
    for k in ks:
        a = args(int(k))
        jax.block_until_ready(a)
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.asarray(ms), ks


def run_method(
    ep: Episode,
    method: str,
    *,
    timing: bool = True,
    max_timed: int | None = None,
    config: dict | None = None,
    smooth: bool = False,
    smooth_passes: int | None = None,
    progress=None,  # noqa: ANN001
) -> MethodResult:
    """Run one method on prepared inputs (and time its updates, see :func:`time_updates`);
    ``config``: further :class:`~jaxnav.types.FilterConfig` fields (e.g. the linearization);
    ``smooth``: also smooth the keyframe states (:func:`jaxnav.smooth.smooth_iterated`,
    sequential updates only) in ``smooth_passes`` passes (``None``:
    :data:`jaxnav.smooth.SMOOTH_PASSES`); ``progress``: called with the smoother's lines."""
    cfg = filter_config(method, ep.updates, **{**(config or {}), **({"smoother_tape": True} if smooth else {})})
    if smooth:
        from jaxnav.smooth import check_smoothable

        check_smoothable(cfg, None)
    t0 = time.perf_counter()
    out = jax.block_until_ready(run_filter(ep.inputs, cfg, ep.noise))
    run_s = time.perf_counter() - t0
    smoothed = history = None
    if smooth:
        from jaxnav.smooth import SMOOTH_PASSES, smooth_iterated

        passes = SMOOTH_PASSES if smooth_passes is None else smooth_passes
        smoothed, _, history = smooth_iterated(ep.inputs, cfg, ep.noise, passes, out=out, progress=progress)
    p = np.asarray(out.nav.p)
    C = np.asarray(out.nav.C)
    err = np.linalg.norm(p - ep.truth_p, axis=1)
    err = np.where(ep.truth_valid, err, np.nan)
    dof = np.asarray(out.dof)
    ran = np.asarray((dof > 0).any(axis=1))
    sched = ep.inputs.schedule
    handed = np.asarray(sched.seq_mask).sum(1) * np.asarray(sched.do_seq) + np.asarray(sched.loop_mask).sum(
        1
    ) * np.asarray(sched.do_loop)
    feats = np.where(ran, handed, 0) if method != "ins" else np.zeros(len(p), np.int64)
    used = np.asarray(out.used).sum(axis=1)
    ms, ks = time_updates(ep, cfg, out, max_updates=max_timed) if timing else (np.zeros(0), np.zeros(0, np.int64))
    finite = bool(np.all(np.asarray(out.finite))) and bool(np.all(np.isfinite(p)))
    err_s = None
    if smoothed is not None:
        err_s = np.where(ep.truth_valid, np.linalg.norm(np.asarray(smoothed.nav.p) - ep.truth_p, axis=1), np.nan)
    return MethodResult(method, out, p, C, err, feats, used, ran, ms, ks, run_s, finite, smoothed, err_s, history)


def run_pipeline(ep: Episode, methods: tuple[str, ...] = METHODS, *, timing: bool = True,
                 progress=None, smooth: bool = False, smooth_passes: int | None = None,
                 ) -> dict[str, MethodResult]:  # noqa: ANN001  # fmt: skip
    """Every method on the same inputs (``smooth``: and the keyframe smoother after each, in
    ``smooth_passes`` passes, :func:`run_method`)."""
    say = progress or (lambda msg: None)
    res = {}
    for m in methods:
        if m not in METHODS:
            raise PipelineError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
        t0 = time.perf_counter()
        res[m] = run_method(ep, m, timing=timing, smooth=smooth, smooth_passes=smooth_passes, progress=progress)
        e = summarize(ep, res[m])
        ate_s = "n/a" if e["ate_rmse_m"] is None else f"{e['ate_rmse_m']:.3f} m"
        sm = e.get("smoothed", {}).get("ate_rmse_m")
        sm_s = "" if sm is None else f", smoothed {sm:.3f} m"
        say(f"{m}: ATE {ate_s}{sm_s}, {e['updates']} updates ({time.perf_counter() - t0:.1f} s)")
    return res


__all__ = ["IDEAL", "check_methods", "filter_config", "run_method", "run_pipeline", "time_updates"]
