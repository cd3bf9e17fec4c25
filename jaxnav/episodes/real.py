"""The :class:`~jaxnav.episodes.episode.Episode` of a real sequence (real IMU, real ground truth):
``jaxnav run``'s data preparation.

Data sources and features (``--features``):

* ``synthetic`` (default for euroc, tumvi, sfly): :mod:`jaxnav.sim.along`, synthetic
  observations of a landmark field along the ground truth at the camera times (1LoopDown: a
  50 Hz downward camera, as in the paper, since its images are not available; EuRoC/TUM-VI:
  cam0 with the dataset's intrinsics and ``T_BS`` looking at the walls of a box room).
* ``tracks`` (default for eqvio): EqVIO's real feature tracks on the EuRoC V1_01 images
  (:class:`jaxnav.datasets.FeatureTracks`), triplets from :meth:`FeatureTracks.common`.
* ``images``: an EuRoC ASL folder's ``cam0`` images through :class:`jaxnav.vision.FrontEnd`
  (``frontend="klt"`` by default: Lucas-Kanade tracks from the middle view; or SIFT/ICIMGP
  descriptors with ratio test and chaining; RANSAC; spatial bucketing of the slots;
  disk-cached).
* ``rendered`` (sfly): views of a textured ground plane rendered with
  :func:`jaxnav.vision.render_view` along the Vicon trajectory, through the same front end.

The filter (:func:`jaxnav.filter.run_filter`) takes keyframes every ``keyframe_every``
listed camera frames (default: the count closest to :data:`KEYFRAME_SPACING_S` at the
median interval of the listed frame times, so a folder with every second frame or with
dropped frames gets the same spacing); the real IMU between keyframes is split exactly at
the keyframe times and padded with ``dt = 0`` steps to a common length (:func:`imu_intervals`).  Every method runs
on the same inputs (:func:`jaxnav.evaluate.run_pipeline`), and
:func:`jaxnav.results.write_outputs` writes ``report.json``, one TUM trajectory per method and
the figures (matched features, update time and position error per update, as the paper's
Figures 5-7).

Choices (documented here because the datasets do not fix them):

* **Initial state**: ground truth at the first keyframe (position, attitude, velocity; biases
  from the ground truth where the dataset has them, EuRoC's ``state_groundtruth_estimate0``,
  else zero).  **Initial covariance** :func:`real_initial_sigmas`: σ = 0.02 m, 0.05 m/s,
  0.5° roll/pitch, 1° yaw; biases 0.05 m/s² and 0.002 rad/s when the ground truth gives them,
  else 0.2 m/s² and 0.02 rad/s (1LoopDown's accelerometer reads 2 % high, about 0.2 m/s², and
  its gyro bias is about 0.014 rad/s, ``jaxnav.datasets.sfly``).
* **IMU noise**: the dataset's own figures (EuRoC ``imu0/sensor.yaml``, TUM-VI Kalibr YAML)
  when the sequence has them (EqVIO: EuRoC's ADIS16448 figures, the same IMU), else
  :func:`_default_imu_noise`, set for 1LoopDown's Pelican IMU, which has no data sheet
  here: accelerometer 0.25 m/s²/√Hz (the specific force measured against the Vicon
  trajectory's second derivative, ``C f + g − p̈``, scatters by 0.6 m/s² RMS over 0.2 s
  averages, i.e. about 0.27 m/s²/√Hz: vibration, the unknown lever arm and the Vicon's own
  errors; with 0.05 the χ² gate rejected every feature after a 2 s hover and the filter was
  lost), gyro 0.005 rad/s/√Hz, bias walks 0.02 m/s³/√Hz and 1e-4 rad/s²/√Hz; all times
  ``imu_noise_scale``.
* **Image noise and slots**: ``pixel_sigma`` is both the synthetic noise and the filter's
  model (:func:`jaxnav.episodes.keyframes.default_pixel_sigma`: 1 px synthetic and rendered, 1.5 px
  real tracks and descriptor images, 0.3 px KLT images); ``max_features`` 150 for images, 48
  otherwise (:func:`jaxnav.episodes.keyframes.default_max_features`).  Keyframe choice and these
  defaults live in :mod:`jaxnav.episodes.keyframes`.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxnav.choices import DATASETS, FEATURES
from jaxnav.episodes.episode import Episode
from jaxnav.episodes.features import centre_loop_finder, image_triplets, rendered_triplets
from jaxnav.episodes.keyframes import (
    blackout_mask,
    camera_times,
    default_keyframe_every,
    default_max_features,
    default_pixel_sigma,
    motion_onset,
    select_keyframes,
)
from jaxnav.episodes.load import (
    PipelineError,
    clean_imu,
    imu_intervals,
    no_calibration_message,
)
from jaxnav.types import filter_camera_from

if TYPE_CHECKING:
    from jaxnav.noise_file import NoiseModel


def _default_imu_noise():  # noqa: ANN202
    from jaxnav.types import ImuNoise

    return ImuNoise(sigma_a=0.25, sigma_g=0.005, sigma_ba=0.02, sigma_bg=1e-4)


# ---- initial state, covariance, noise, camera --------------------------------------------


def real_initial_sigmas(*, truth_biases: bool) -> tuple[float, ...]:
    """The 15 initial standard deviations (MATH.md §2.2 order) of a start from ground truth
    (see the module docstring); ``P0`` is :func:`jaxnav.types.initial_covariance` of them."""
    rp, yaw = math.radians(0.5), math.radians(1.0)
    sb = (0.05, 0.002) if truth_biases else (0.2, 0.02)
    return (0.02,) * 3 + (0.05,) * 3 + (rp, rp, yaw) + (sb[0],) * 3 + (sb[1],) * 3


def initial_state(truth, t0: float):  # noqa: ANN001, ANN201
    """:class:`~jaxnav.types.NavState` from the ground truth at ``t0`` (biases zero where absent)."""
    from jaxnav.truth import interpolate_truth

    return nav_state_at(interpolate_truth(truth, np.array([t0])), 0)


def nav_state_at(at, k: int):  # noqa: ANN001, ANN201
    """:class:`~jaxnav.types.NavState` of row ``k`` of interpolated ground truth
    (:class:`jaxnav.truth.TruthAt`; biases zero where the dataset has none)."""
    import jax

    from jaxnav.types import NavState

    if not at.valid[k]:
        raise PipelineError(f"no ground truth at keyframe {k}, t = {float(at.t[k]):.6f} s, to start the filter from")
    z = np.zeros(3)
    ba = at.ba[k] if at.ba is not None else z
    bg = at.bg[k] if at.bg is not None else z
    # one device_put, not jnp.asarray per array (each loads a one-op program: jaxnav.program_cache.on_host)
    return NavState(*jax.device_put(tuple(np.asarray(x) for x in (at.p[k], at.v[k], at.C[k], ba, bg))))


def imu_rate_hz(seq) -> float:  # noqa: ANN001
    """The sequence's IMU rate, Hz (from the median sample interval)."""
    return float(1.0 / np.median(np.diff(np.asarray(seq.t))))


def sequence_noise(seq, *, scale: float = 1.0):  # noqa: ANN001, ANN201
    """The sequence's IMU noise figures (or :func:`_default_imu_noise`), densities times ``scale``."""
    from jaxnav.types import ImuNoise

    n = seq.imu_noise if seq.imu_noise is not None else _default_imu_noise()
    return ImuNoise(float(n.sigma_a) * scale, float(n.sigma_g) * scale, float(n.sigma_ba) * scale,
                    float(n.sigma_bg) * scale, n.tau_a, n.tau_g)  # fmt: skip


def filter_inputs_from_sequence(seq, kf_times: np.ndarray, schedule, camera, P0: np.ndarray | None = None, *,  # noqa: ANN001
                                nav0=None, pad_to: int | None = None):  # noqa: ANN001, ANN201  # fmt: skip
    """:class:`~jaxnav.types.FilterInputs` of a real sequence.

    Args:
        seq: the :class:`~jaxnav.types.Sequence` (IMU; ground truth for the initial state).
        kf_times: ``(K,)`` keyframe times, s, inside the IMU record.
        schedule: the :class:`~jaxnav.types.FilterSchedule` (``K`` keyframes).
        camera: the filter's :class:`~jaxnav.types.Camera`.
        P0: ``(15, 15)``; default from :func:`real_initial_sigmas` (bias σ by whether the ground
            truth has biases).
        nav0: initial estimate; default :func:`initial_state` at ``kf_times[0]``.
        pad_to: IMU steps per interval ``L`` (default: the longest interval).

    Returns:
        ``(inputs, intervals, notes)``: the inputs, the :class:`ImuIntervals` and what
        :func:`clean_imu` dropped or found.
    """
    import jax

    from jaxnav.filter import FilterInputs

    t, gyro, accel, notes = clean_imu(seq.t, seq.gyro, seq.accel)
    iv = imu_intervals(t, gyro, accel, kf_times, pad_to=pad_to)
    if nav0 is None:
        if seq.truth is None:
            raise PipelineError(f"{seq.name}: no ground truth to start the filter from")
        nav0 = initial_state(seq.truth, float(kf_times[0]))
    if P0 is None:
        from jaxnav.types import initial_covariance

        P0 = initial_covariance(real_initial_sigmas(truth_biases=seq.truth is not None and seq.truth.ba is not None))
    n = iv.dts.size
    host = (np.asarray(P0), iv.dts.reshape(n), iv.gyro.reshape(n, 3), iv.accel.reshape(n, 3),
            np.array([0.0, 0.0, -float(seq.gravity)]))  # fmt: skip
    P0d, dts, gyro_d, accel_d, g_n = jax.device_put(host)  # one device_put: jaxnav.program_cache.on_host
    inputs = FilterInputs(nav0, P0d, dts, gyro_d, accel_d, g_n, camera, schedule)
    return inputs, iv, notes


# ---- keyframes and features ----------------------------------------------------------------


def prepare(
    dataset: str, seq, *, features: str = "synthetic", tracks=None, start: float | None = 0.0,  # noqa: ANN001
    duration: float | None = None, keyframe_every: int | None = None, max_features: int | None = None,
    pixel_sigma: float | None = None, seed: int = 0, updates: str = "sequential", imu_noise_scale: float = 1.0,
    blackout: list[tuple[float, float]] | None = None, pad_to: int | None = None, min_triplets: int = 8,
    num_keyframes: int | None = None, min_baseline: float = 0.02, frontend: str | None = None,
    loop_min_age: float = 10.0, cache_dir: str | Path | None = None, progress=None,  # noqa: ANN001
    noise_model: NoiseModel | None = None,
) -> Episode:  # fmt: skip
    """The :class:`~jaxnav.episodes.episode.Episode` of one real sequence: keyframes, features,
    schedule, filter inputs and noise, the ground truth at the keyframes (interpolated once,
    :func:`jaxnav.truth.interpolate_truth`; the initial state is its first row) and what
    was chosen (``provenance``, ``notes``); see the module docstring.

    ``start``: seconds after the later of the IMU and truth beginnings; ``None``: 0.25 s
    before :func:`motion_onset`.

    ``blackout``: windows ``(t0, t1)`` in s after the first keyframe where no features are
    available (fault injection: those updates are skipped).

    ``frontend``: ``"klt"``, ``"sift"`` or ``"icimgp"`` (:data:`jaxnav.choices.FRONTENDS`)
    for ``features="images"``/``"rendered"``; ``None``: KLT for images, SIFT for renders.
    ``updates``: ``"both"`` also schedules loop triplets: for synthetic features by
    landmark id, for images by revisit of the true camera centre (:func:`centre_loop_finder`),
    at least ``loop_min_age`` s apart.

    ``noise_model``: a noise file's model (:mod:`jaxnav.noise_file`) instead of the dataset's
    sensor figures: its IMU densities (times ``imu_noise_scale``), its pixel σ for this run's
    feature source (unless ``pixel_sigma``) and its initial-σ scale; refused when it was tuned
    for another IMU rate.  ``provenance["noise"]`` records the noise used and its source.
    """
    from jaxnav.filter import FilterNoise
    from jaxnav.truth import interpolate_truth

    if dataset not in DATASETS:
        raise PipelineError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    if features not in FEATURES:
        raise PipelineError(f"unknown features {features!r}; choose one of {', '.join(FEATURES)}")
    if seq.truth is None:
        raise PipelineError(f"{seq.name}: no ground truth (needed for the initial state and the errors)")
    say = progress or (lambda msg: None)
    notes = list(seq.notes)
    if features == "tracks":
        if tracks is None:
            raise PipelineError("--features tracks needs feature tracks (dataset eqvio)")
        cam_t = np.asarray(tracks.t)
    else:
        cam_t = camera_times(seq, dataset)
    every = keyframe_every or default_keyframe_every(cam_t)
    if start is None:
        t_begin = max(float(seq.t[0]), float(seq.truth.t[0]))
        start = max(0.0, motion_onset(seq.truth) - 0.25 - t_begin)
        notes.append(
            f"start: {start:.2f} s after the beginning (0.25 s before the motion onset, truth speed > 0.15 m/s)"
        )
    kf_t = select_keyframes(cam_t, seq, every=every, start=start, duration=duration, num=num_keyframes)
    K = len(kf_t)
    bl = blackout_mask(kf_t, blackout)
    at = interpolate_truth(seq.truth, kf_t)
    if features in ("images", "rendered"):
        frontend = frontend or ("klt" if features == "images" else "sift")
    max_features = max_features or default_max_features(features)
    if noise_model is not None:
        from jaxnav.noise_file import feature_source

        noise_model.check_rate(imu_rate_hz(seq), f"{seq.name}'s IMU")
        tuned_on = noise_model.provenance.get("dataset")
        if isinstance(tuned_on, str) and tuned_on != dataset:  # another vehicle's IMU: say so, run anyway
            msg = (
                f"the noise file {noise_model.source or ''} was tuned on {tuned_on} data, and {seq.name} is "
                f"{dataset} data from another IMU: its densities may not fit (an over-confident filter diverges)"
            )
            notes.append(msg)
            warnings.warn(msg, stacklevel=2)
        sigma = pixel_sigma if pixel_sigma is not None else noise_model.pixel_sigma(feature_source(features, frontend))
    else:
        sigma = pixel_sigma if pixel_sigma is not None else default_pixel_sigma(features, frontend)
    extra: dict = {
        "keyframe_every": every,
        "keyframe_spacing_s": float(np.median(np.diff(kf_t))) if K > 1 else None,
        "camera_frames_in_window": int(((cam_t >= kf_t[0]) & (cam_t <= kf_t[-1])).sum()),
    }
    say(
        f"{K} keyframes over {kf_t[-1] - kf_t[0]:.1f} s (every {every} camera frames, "
        f"{extra['keyframe_spacing_s'] or 0.0:.3f} s apart), features: {features}"
    )

    if features == "synthetic":
        from jaxnav.sim.along import downward_R_cb, synthetic_along

        if dataset == "sfly":
            from jaxnav.camera import PinholeCamera

            cam = PinholeCamera(fx=450.0, fy=450.0, cx=375.5, cy=239.5, width=752, height=480)
            R_cb = downward_R_cb(seq.accel)
            lever = np.zeros(3)
            layout = "ground"
            notes.append("sfly: synthetic 50 Hz downward camera (752x480, f = 450 px, optical axis = body down from "
                         "the mean specific force, no lever arm) over a floor field at z = 0")  # fmt: skip
        else:
            if seq.camera is None or seq.R_cb is None or seq.lever_arm is None:
                raise PipelineError(no_calibration_message(seq))
            from dataclasses import replace

            cam = replace(seq.camera, distortion=(0.0, 0.0, 0.0, 0.0))
            R_cb, lever, layout = seq.R_cb, seq.lever_arm, "room"
            notes.append(f"{dataset}: synthetic cam0 observations (real intrinsics, undistorted pixels, T_BS) of "
                         "points on the walls, floor and ceiling of a box room around the flight volume")  # fmt: skip
        along = synthetic_along(seq.truth, kf_t, cam, R_cb, lever, layout=layout, max_features=max_features,
                                pixel_sigma=sigma, seed=seed, min_triplets=min_triplets, updates=updates,
                                blackout=bl, min_baseline=min_baseline, loop_min_age=loop_min_age)  # fmt: skip
        schedule, info = along.schedule, along.info
        extra["landmarks"] = int(len(along.landmarks))
    else:
        from jaxnav.sim.along import build_schedule, to_filter_schedule

        if features == "tracks":
            cam, R_cb, lever = tracks.camera, tracks.R_cb, tracks.lever_arm
            if cam is None or R_cb is None or lever is None:
                raise PipelineError(f"{tracks.source}: no camera intrinsics/extrinsics in the tracks file")
            pos = np.array([tracks.nearest_frame(float(x)) for x in kf_t])
            K_ = cam.K

            def triplet(i1: int, i2: int, k: int) -> np.ndarray:
                ids, xy = tracks.common(int(pos[i1]), int(pos[i2]), int(pos[k]))
                return xy @ K_[:2, :2].T + K_[:2, 2]

        elif features == "images":
            assert frontend is not None
            triplet, cam, R_cb, lever = image_triplets(seq, kf_t, max_features, cache_dir, say, frontend)
        else:  # rendered
            assert frontend is not None
            triplet, cam, R_cb, lever = rendered_triplets(seq, dataset, kf_t, max_features, cache_dir, say,
                                                           frontend)  # fmt: skip
        centres = at.p + np.einsum("kij,j->ki", at.C, np.asarray(lever))
        loop = None
        if updates != "sequential":
            if features == "tracks":
                raise PipelineError("--updates both needs synthetic, images or rendered features")
            loop = centre_loop_finder(centres, at.C @ np.asarray(R_cb), kf_t, min_age=loop_min_age)
        arrays, info = build_schedule(K, max_features, triplet, min_triplets=min_triplets, centres=centres,
                                      min_baseline=min_baseline, blackout=bl, loop=loop)  # fmt: skip
        schedule = to_filter_schedule(arrays)
    camera = filter_camera_from(cam, R_cb, lever)
    inputs, iv, imu_notes = filter_inputs_from_sequence(seq, kf_t, schedule, camera, pad_to=pad_to,
                                                        nav0=nav_state_at(at, 0))  # fmt: skip
    notes += imu_notes
    import jax.numpy as jnp

    if noise_model is not None:
        n = noise_model.imu_noise()
        imu = n._replace(sigma_a=n.sigma_a * imu_noise_scale, sigma_g=n.sigma_g * imu_noise_scale,
                         sigma_ba=n.sigma_ba * imu_noise_scale, sigma_bg=n.sigma_bg * imu_noise_scale)  # fmt: skip
        noise = FilterNoise(imu, jnp.asarray(float(sigma)), float(noise_model.initial_sigma_scale))
        noise_source = f"file {noise_model.source}" if noise_model.source else "noise model"
    else:
        noise = FilterNoise(sequence_noise(seq, scale=imu_noise_scale), jnp.asarray(float(sigma)))
        noise_source = "dataset sensor figures" if seq.imu_noise is not None else "jaxnav.episodes.real defaults"
    if seq.imu_noise is None and noise_model is None:
        notes.append("IMU noise: no sensor figures in the dataset; jaxnav.episodes.real defaults used")
    extra["noise"] = {
        "source": noise_source, "imu_noise_scale": float(imu_noise_scale),
        "pixel_sigma_source": "--pixel-sigma" if pixel_sigma is not None else noise_source,
        **({"provenance": noise_model.provenance} if noise_model is not None and noise_model.provenance else {}),
    }  # fmt: skip
    extra.update({
        "pixel_sigma_px": float(sigma), "max_features": int(max_features), "updates": updates,
        "frontend": frontend if features in ("images", "rendered") else None,
        "imu_steps_per_interval_max": int(iv.dts.shape[1]), "imu_steps_per_interval_min": int(iv.counts.min()),
        "scheduled_sequential": int(np.asarray(schedule.do_seq).sum()),
        "scheduled_loop": int(np.asarray(schedule.do_loop).sum()), "skipped_triplets": dict(info.skipped),
        "zero_feature_keyframes": int(bl.sum()) if bl is not None else 0,
    })  # fmt: skip
    prov = {"source": "real", "dataset": dataset, "sequence": seq.name, "features": features, **extra}
    return Episode(seq.name, inputs, noise, np.asarray(kf_t), np.asarray(at.p), np.asarray(at.C),
                   np.asarray(at.valid, dtype=bool), prov, tuple(notes))  # fmt: skip


# ---- running ---------------------------------------------------------------------------------


def real_episode(dataset: str, path: str, *, name: str | None = None, **prepare_kw: Any) -> Episode:
    """Load ``dataset`` (``euroc``, ``tumvi``, ``sfly`` or ``eqvio``) at ``path`` (a folder or
    file, or ``shared``/a shared sequence name) and prepare it with
    :func:`jaxnav.episodes.real.prepare` (``prepare_kw``: ``features``, ``duration``, ``start``,
    ``updates``, ``imu_noise_scale``, ...), on ``jaxnav run``'s defaults: ``start`` 0.25 s
    before the motion onset (``None``; a number is seconds after the beginning), features
    synthetic (EqVIO: its tracks); ``provenance["path"]`` is ``path``.  Raises
    :class:`jaxnav.episodes.load.PipelineError` naming the file or field for unusable input."""
    from dataclasses import replace

    from jaxnav.episodes.load import load_dataset

    prepare_kw.setdefault("start", None)
    prepare_kw.setdefault("features", "tracks" if dataset == "eqvio" else "synthetic")

    seq, tracks = load_dataset(dataset, path)
    ep = prepare(dataset, seq, tracks=tracks, **prepare_kw)
    return replace(ep, name=name or ep.name, provenance={**ep.provenance, "path": str(path)})


__all__ = [
    "filter_inputs_from_sequence",
    "imu_rate_hz",
    "initial_state",
    "nav_state_at",
    "prepare",
    "real_episode",
    "real_initial_sigmas",
    "sequence_noise",
]
