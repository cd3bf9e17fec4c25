"""One sequence ready to filter, whatever its source (issue 16): :class:`Episode`.

An episode holds the filter's :class:`~jaxnav.types.FilterInputs` (initial state and
covariance, IMU, camera, schedule of triplets), its :class:`~jaxnav.types.FilterNoise`, the
truth at the keyframes (interpolated once, where the source has it) and where it came from.
Two builders make one, each in the wing of its source (this module imports neither):

* :func:`jaxnav.episodes.simulated.simulated_episode`: a preset of :mod:`jaxnav.sim`, one seed (the
  truth is exact);
* :func:`jaxnav.episodes.real.real_episode`: a real dataset read and prepared by
  :func:`jaxnav.episodes.real.prepare` (real IMU and ground truth; synthetic features along the
  real trajectory, real tracks or real images), which returns an :class:`Episode` itself.

``jaxnav run`` filters the episode that :func:`jaxnav.episodes.real.prepare` builds (its report,
trajectories and figures read nothing else), and ``jaxnav batch`` builds its manifest entries
through these two builders (simulated ``"preset"`` entries and real ``"dataset"`` entries alike).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
            the choices :func:`jaxnav.episodes.real.prepare` made (keyframe spacing, pixel σ, slots,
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


__all__ = ["Episode"]
