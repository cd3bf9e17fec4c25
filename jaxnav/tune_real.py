"""Noise tuning on real flights (``jaxnav tune euroc|tumvi|sfly|eqvio PATH ...``): training
segments of equal shapes from several sequences, the optimizer of :func:`jaxnav.tune.tune`,
and the before/after error of every training and held-out sequence.

Each sequence gives up to ``count`` consecutive segments of ``segment_s`` seconds
(:func:`real_segments`), each an :class:`~jaxnav.episodes.episode.Episode` prepared by
:func:`jaxnav.episodes.real.prepare` with a fixed keyframe count, so that every segment has the same
``K`` keyframes and ``M`` feature slots; the IMU intervals are padded to the longest one with
zero-length steps (which change nothing, MATH.md §3.3), so one compiled optimizer step serves
them all.  A segment where fewer than half of the triplets can be scheduled (the vehicle
stands still: no baseline) is left out and named.  The filter starts each segment from the
ground truth with :func:`jaxnav.episodes.real.real_initial_sigmas` (the truth is needed for that
start and for the ``position`` and ``nees`` losses; the ``nll`` loss uses only the
innovations).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from jaxnav.episodes.episode import Episode
    from jaxnav.noise_file import NoiseModel
    from jaxnav.tune import NoiseParams
    from jaxnav.types import FilterConfig, FilterInputs, NavState

#: which parameters a real-data tuning moves by default, by feature source: the four IMU
#: densities always; the pixel σ of a real front end (images, rendered, tracks), not of
#: synthetic features, whose pixel noise is drawn with a known σ.  The initial-σ scale and the
#: bias correlation times stay fixed: one start per segment and a few tens of seconds do not
#: identify them (the bias random walks over a few tens of seconds are weakly identified too;
#: ``--fixed`` can hold them).
IMU_FREE = ("log_accel_noise", "log_gyro_noise", "log_accel_bias_rw", "log_gyro_bias_rw")


def default_trainable(features: str) -> tuple[str, ...]:
    """The parameters :data:`IMU_FREE` plus the pixel σ for a real front end."""
    return IMU_FREE if features == "synthetic" else (*IMU_FREE, "log_pixel_sigma")


@dataclass
class Segment:
    """One prepared segment: ``label`` (``"<sequence>[<j>]"``) and its episode."""

    label: str
    episode: Episode


def real_segments(
    dataset: str, path: str, *, segment_s: float, count: int, start: float | None = None, seed: int = 0,
    progress: Callable[[str], None] | None = None, **prepare_kw: Any,
) -> list[Segment]:  # fmt: skip
    """Up to ``count`` consecutive segments of ``segment_s`` s of one sequence, the first at
    ``start`` s after the beginning (``None``: 0.25 s before the motion onset); each with the
    same keyframe count (``segment_s`` over the keyframe spacing).  ``prepare_kw`` go to
    :func:`jaxnav.episodes.real.prepare` (``features``, ``max_features``, ``noise_model``, ...)."""
    from jaxnav.episodes.keyframes import camera_times, default_keyframe_every, motion_onset
    from jaxnav.episodes.load import PipelineError, load_dataset
    from jaxnav.episodes.real import prepare

    say = progress or (lambda msg: None)
    seq, tracks = load_dataset(dataset, path)
    if seq.truth is None:
        raise PipelineError(f"{seq.name}: no ground truth (tuning starts every segment from it)")
    t_begin = max(float(seq.t[0]), float(seq.truth.t[0]))
    t_end = min(float(seq.t[-1]), float(seq.truth.t[-1]))
    first = max(0.0, motion_onset(seq.truth) - 0.25 - t_begin) if start is None else float(start)
    features = prepare_kw.get("features", "synthetic")
    cam_t = np.asarray(tracks.t) if features == "tracks" and tracks is not None else camera_times(seq, dataset)
    every = prepare_kw.pop("keyframe_every", None) or default_keyframe_every(cam_t)
    spacing = float(np.median(np.diff(cam_t))) * every
    K = max(3, int(round(segment_s / spacing)))
    out = []
    for j in range(count):
        s0 = first + j * segment_s
        if t_begin + s0 + segment_s > t_end:
            break
        try:
            ep = prepare(dataset, seq, tracks=tracks, start=s0, num_keyframes=K, keyframe_every=every, seed=seed,
                         **prepare_kw)  # fmt: skip
        except PipelineError as e:
            say(f"{seq.name}[{j}]: left out ({e})")
            break
        n = int(np.asarray(ep.inputs.schedule.do_seq).sum())
        if n < (K - 2) // 2:
            sk = ep.provenance["skipped_triplets"]
            say(f"{seq.name}[{j}]: left out, only {n} of {K - 2} triplets scheduled ({sk})")
            continue
        out.append(Segment(f"{seq.name}[{j}]", ep))
    if not out:
        raise PipelineError(f"{seq.name}: no usable {segment_s:g} s segment from {first:.1f} s on")
    say(f"{seq.name}: {len(out)} segment(s) of {K} keyframes ({segment_s:g} s)")
    return out


def pad_intervals(inputs: FilterInputs, L: int) -> FilterInputs:
    """``inputs`` with every keyframe interval padded to ``L`` IMU steps by zero-length steps
    (exact: a step with ``dt = 0`` changes nothing)."""
    import jax

    K = int(inputs.schedule.do_seq.shape[0])
    L0 = int(inputs.dts.shape[0]) // (K - 1)
    if L0 == L:
        return inputs
    if L0 > L:
        raise ValueError(f"cannot pad {L0} IMU steps per interval down to {L}")

    def pad(a: Any) -> Any:
        a = np.asarray(a)
        blocks = a.reshape(K - 1, L0, *a.shape[1:])
        zeros = np.zeros((K - 1, L - L0, *a.shape[1:]), a.dtype)
        return jax.device_put(np.concatenate([blocks, zeros], axis=1).reshape((K - 1) * L, *a.shape[1:]))

    return inputs._replace(dts=pad(inputs.dts), gyro=pad(inputs.gyro), accel=pad(inputs.accel))


def intervals(seg: Segment) -> int:
    """IMU steps per keyframe interval of a segment's filter inputs."""
    inp = seg.episode.inputs
    return int(inp.dts.shape[0]) // (int(inp.schedule.do_seq.shape[0]) - 1)


def pad_segments(segments: list[Segment], L: int) -> list[Segment]:
    """Segments with at most ``L`` IMU steps per interval padded to ``L`` (:func:`pad_intervals`),
    so that they share one compiled filter; longer ones as they are."""
    return [Segment(s.label, replace(s.episode, inputs=pad_intervals(s.episode.inputs, L))) if intervals(s) <= L else s
            for s in segments]  # fmt: skip


def stack_segments(segments: list[Segment]) -> tuple[FilterInputs, NavState]:
    """The training batch: every segment's filter inputs (IMU intervals padded to the longest)
    and keyframe truth positions, stacked on axis 0 (refused when the shapes differ otherwise)."""
    import jax.numpy as jnp

    from jaxnav.tune import stack_inputs
    from jaxnav.types import NavState

    shapes = {(s.episode.inputs.schedule.seq_uv.shape) for s in segments}
    if len(shapes) > 1:
        raise ValueError(f"segments with different keyframe or feature-slot counts: {sorted(shapes)}")
    L = max(intervals(s) for s in segments)
    inputs = stack_inputs([s.episode.inputs for s in pad_segments(segments, L)])
    K = int(segments[0].episode.inputs.schedule.do_seq.shape[0])
    z = jnp.zeros((K, 3))
    truth = stack_inputs([NavState(jnp.asarray(s.episode.truth_p), z, jnp.zeros((K, 3, 3)), z, z) for s in segments])
    return inputs, truth


def segment_errors(seg: Segment, noise: Any, cfg: FilterConfig) -> dict[str, float | None]:
    """ATE (no alignment; m) of one segment filtered with ``noise``, and its run-averaged NIS per dof."""
    import jax

    from jaxnav.filter import run_filter
    from jaxnav.metrics import ate

    ep = seg.episode
    out = jax.block_until_ready(run_filter(ep.inputs, cfg, noise))
    p = np.asarray(out.nav.p)
    v = ep.truth_valid & np.all(np.isfinite(p), axis=1)
    ran = np.asarray(out.dof) > 0
    nis = float(np.asarray(out.nis)[ran].sum() / max(np.asarray(out.dof)[ran].sum(), 1.0))
    if v.sum() < 3:
        return {"ate_rmse_m": None, "nis_per_dof": nis}
    return {"ate_rmse_m": ate(p[v], ep.truth_p[v], align="none").rmse, "nis_per_dof": nis}


def start_params(segments: list[Segment], init: NoiseModel | None = None) -> NoiseParams:
    """The starting point: ``init`` (a noise file), else the first segment's own noise (the
    dataset's sensor figures and the front end's pixel σ)."""
    from jaxnav.tune import NoiseParams

    ep = segments[0].episode
    noise = ep.noise if init is None else init.filter_noise(_source(ep), float(ep.noise.pixel_sigma))
    return NoiseParams.from_noise(noise)


def _source(ep: Episode) -> str:
    from jaxnav.noise_file import feature_source

    return feature_source(str(ep.provenance.get("features")), ep.provenance.get("frontend"))


def tuned_model(params: NoiseParams, segments: list[Segment], provenance: dict[str, Any]) -> NoiseModel:
    """The noise file's model of ``params``: IMU rate of the training data, pixel σ for its
    feature source."""
    from jaxnav.noise_file import from_physical

    phys = params.physical()
    rates = [float(1.0 / np.median(np.asarray(s.episode.inputs.dts)[np.asarray(s.episode.inputs.dts) > 0]))
             for s in segments]  # fmt: skip
    src = _source(segments[0].episode)
    return from_physical(phys, {src: phys["pixel_sigma_px"]}, rate_hz=float(np.median(rates)), provenance=provenance)


def geometric_mean_ratio(after: list[float | None], before: list[float | None]) -> float | None:
    """``exp(mean(log(after / before)))`` over the pairs where both are finite."""
    r = [math.log(a / b) for a, b in zip(after, before, strict=True) if a is not None and b is not None and b > 0]
    return float(math.exp(np.mean(r))) if r else None


__all__ = [
    "IMU_FREE", "Segment", "default_trainable", "geometric_mean_ratio", "intervals", "pad_intervals", "pad_segments",
    "real_segments", "segment_errors", "stack_segments", "start_params", "tuned_model",
]  # fmt: skip
