"""One sequence ready to filter, whatever its source (issue 16): :class:`Episode`.

An episode holds the filter's :class:`~jaxnav.types.FilterInputs` (initial state and
covariance, IMU, camera, schedule of triplets), its :class:`~jaxnav.types.FilterNoise`, the
truth at the keyframes (interpolated once, where the source has it) and where it came from.
Two builders make one:

* :func:`simulated_episode`: a preset of :mod:`jaxnav.sim`, one seed (the truth is exact);
* :func:`real_episode`: a real dataset read and prepared by :func:`jaxnav.pipeline.prepare`
  (real IMU and ground truth; synthetic features along the real trajectory, real tracks or
  real images), which returns an :class:`Episode` itself.

``jaxnav run`` filters the episode that :func:`jaxnav.pipeline.prepare` builds (its report,
trajectories and figures read nothing else), and ``jaxnav batch`` builds its manifest entries
through these two builders (simulated ``"preset"`` entries and real ``"dataset"`` entries alike).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jaxnav.types import FilterInputs, FilterNoise


@dataclass(frozen=True)
class Episode:
    """One sequence ready to filter.

    Attributes:
        name: a label (file names, reports).
        inputs: the unbatched :class:`~jaxnav.types.FilterInputs` (``K`` keyframes).
        noise: the filter's :class:`~jaxnav.types.FilterNoise`.
        kf_t: ``(K,)`` keyframe times, s (the source's clock).
        truth_p: ``(K, 3)`` true IMU positions at the keyframes in the navigation frame, m.
        truth_C: ``(K, 3, 3)`` true attitudes ``C_b^n`` at the keyframes.
        truth_valid: ``(K,)`` where the truth holds (real ground truth has gaps; there
            ``truth_p`` and ``truth_C`` hold the nearest sample's interpolation, not the truth).
        provenance: what built it and how: ``source`` (``"simulated"`` or ``"real"``),
            ``updates`` (the triplets scheduled: ``"sequential"``, ``"loop"`` or ``"both"``);
            simulated: ``preset``, ``seed``; real: ``dataset``, ``sequence``, ``features`` and
            the choices :func:`jaxnav.pipeline.prepare` made (keyframe spacing, pixel σ, slots,
            front end, scheduled and skipped triplets); ``jaxnav run`` writes them into its
            report.
        notes: what the reader and the preparation found or chose (dropped IMU rows, gaps,
            defaults used), one sentence each.
    """

    name: str
    inputs: FilterInputs
    noise: FilterNoise
    kf_t: np.ndarray
    truth_p: np.ndarray
    truth_C: np.ndarray
    truth_valid: np.ndarray
    provenance: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def updates(self) -> str:
        """The triplets scheduled (``provenance["updates"]``; ``"sequential"`` if not given)."""
        return str(self.provenance.get("updates", "sequential"))

    @property
    def imu_steps(self) -> int:
        """IMU steps of the sequence."""
        return int(self.inputs.dts.shape[0])


def simulated_episode(
    cfg: Any, seed: int, updates: str = "sequential", *, independent_noise: bool = False, name: str | None = None
) -> Episode:
    """Run ``seed`` of the simulation preset ``cfg`` (:class:`~jaxnav.sim.SimConfig`) with the
    triplets of ``updates`` (``"sequential"``, ``"loop"`` or ``"both"``); ``independent_noise``:
    every update gets its own image noise (:func:`jaxnav.filter.with_independent_noise`)."""
    from jaxnav.experiments import filter_noise, simulated_inputs
    from jaxnav.sim import cached_world

    world, _ = cached_world(cfg)
    inputs, truth = simulated_inputs(cfg, int(seed), updates, independent_noise=independent_noise)
    K = int(truth.p.shape[0])
    prov = {"source": "simulated", "preset": cfg.name, "seed": int(seed), "duration_s": cfg.duration,
            "updates": updates, "independent_noise": independent_noise}  # fmt: skip
    return Episode(name or f"{cfg.name}-{seed}", inputs, filter_noise(cfg), np.asarray(world.schedule.kf_t),
                   np.asarray(truth.p), np.asarray(truth.C), np.ones(K, dtype=bool), prov)  # fmt: skip


def real_episode(dataset: str, path: str, *, name: str | None = None, **prepare_kw: Any) -> Episode:
    """Load ``dataset`` (``euroc``, ``tumvi``, ``sfly`` or ``eqvio``) at ``path`` (a folder or
    file, or ``shared``/a shared sequence name) and prepare it with
    :func:`jaxnav.pipeline.prepare` (``prepare_kw``: ``features``, ``duration``, ``start``,
    ``updates``, ``imu_noise_scale``, ...), on ``jaxnav run``'s defaults: ``start`` 0.25 s
    before the motion onset (``None``; a number is seconds after the beginning), features
    synthetic (EqVIO: its tracks); ``provenance["path"]`` is ``path``.  Raises
    :class:`jaxnav.run_data.PipelineError` naming the file or field for unusable input."""
    from dataclasses import replace

    from jaxnav.pipeline import prepare
    from jaxnav.run_data import load_dataset

    prepare_kw.setdefault("start", None)
    prepare_kw.setdefault("features", "tracks" if dataset == "eqvio" else "synthetic")

    seq, tracks = load_dataset(dataset, path)
    ep = prepare(dataset, seq, tracks=tracks, **prepare_kw)
    return replace(ep, name=name or ep.name, provenance={**ep.provenance, "path": str(path)})


__all__ = ["Episode", "real_episode", "simulated_episode"]
