"""Shared types: navigation state, IMU noise, and the common ``Sequence`` of every data source.

Array-only pytrees (``NamedTuple``) are what the estimator traces; plain dataclasses holding
NumPy arrays (``Sequence``, ``GroundTruth``) are what readers and the simulator hand over
before anything is traced.  Frames and units are those of MATH.md §1-3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxnav.camera import PinholeCamera
from jaxnav.choices import METHODS

#: Index slices of the 15-element error state (MATH.md §2.2), in this order and sign
#: convention: true = estimate + error, attitude error φ with C = Exp(φ) Ĉ.
IDX_P = slice(0, 3)
IDX_V = slice(3, 6)
IDX_PHI = slice(6, 9)
IDX_BA = slice(9, 12)
IDX_BG = slice(12, 15)
ERROR_STATE_DIM = 15
ERROR_STATE_NAMES = (
    "dp_x", "dp_y", "dp_z", "dv_x", "dv_y", "dv_z", "phi_x", "phi_y", "phi_z",
    "dba_x", "dba_y", "dba_z", "dbg_x", "dbg_y", "dbg_z",
)  # fmt: skip


class NavState(NamedTuple):
    """Nominal navigation state (MATH.md §2.1); every leaf may carry leading batch/time axes.

    Attributes:
        p: IMU position in the navigation frame n, ``(..., 3)`` m.
        v: IMU velocity w.r.t. n, in n, ``(..., 3)`` m/s.
        C: body-to-navigation DCM ``C_b^n``, ``(..., 3, 3)``.
        ba: accelerometer bias in b, ``(..., 3)`` m/s².
        bg: gyro bias in b, ``(..., 3)`` rad/s.
    """

    p: Array
    v: Array
    C: Array
    ba: Array
    bg: Array


class ImuNoise(NamedTuple):
    """Continuous-time IMU noise model (MATH.md §3.1, §4.3); isotropic per axis.

    Attributes:
        sigma_a: accelerometer white-noise density, m/s²/√Hz (velocity random walk).
        sigma_g: gyro white-noise density, rad/s/√Hz (angle random walk).
        sigma_ba: accelerometer bias random-walk density, m/s³/√Hz.
        sigma_bg: gyro bias random-walk density, rad/s²/√Hz.
        tau_a: accelerometer bias correlation time, s (``inf``: random walk, the default).
        tau_g: gyro bias correlation time, s (``inf``: random walk).
    """

    sigma_a: Array | float
    sigma_g: Array | float
    sigma_ba: Array | float
    sigma_bg: Array | float
    tau_a: Array | float = math.inf
    tau_g: Array | float = math.inf

    @classmethod
    def from_datasheet(
        cls,
        *,
        arw_deg_per_sqrt_h: float,
        vrw_m_per_s_per_sqrt_h: float,
        gyro_bias_rw_rad_per_s2_per_sqrt_hz: float = 0.0,
        accel_bias_rw_m_per_s3_per_sqrt_hz: float = 0.0,
    ) -> ImuNoise:
        """Build from datasheet units: ARW in deg/√h and VRW in m/s/√h (MATH.md §4.3)."""
        return cls(
            sigma_a=vrw_to_density(vrw_m_per_s_per_sqrt_h),
            sigma_g=arw_to_density(arw_deg_per_sqrt_h),
            sigma_ba=accel_bias_rw_m_per_s3_per_sqrt_hz,
            sigma_bg=gyro_bias_rw_rad_per_s2_per_sqrt_hz,
        )


def arw_to_density(arw_deg_per_sqrt_h: float) -> float:
    """Angle random walk deg/√h -> gyro white-noise density rad/s/√Hz (× (π/180)/60)."""
    return arw_deg_per_sqrt_h * math.pi / 180.0 / 60.0


def vrw_to_density(vrw_m_per_s_per_sqrt_h: float) -> float:
    """Velocity random walk m/s/√h -> accelerometer white-noise density m/s²/√Hz (÷ 60)."""
    return vrw_m_per_s_per_sqrt_h / 60.0


def deg_per_h_to_rad_per_s(x: float) -> float:
    """Gyro bias deg/h -> rad/s (1 deg/h = 4.848e-6 rad/s)."""
    return x * math.pi / 180.0 / 3600.0


def mg_to_m_per_s2(x: float) -> float:
    """Accelerometer bias milli-g -> m/s² (1 mg = 9.80665e-3 m/s²)."""
    return x * 9.80665e-3


def initial_covariance(sigmas: tuple[float, ...] | list[float] | np.ndarray) -> np.ndarray:
    """``P0 = diag(σ²)`` ``(15, 15)`` of an initial error with independent components
    (MATH.md §12.4), from its 15 standard deviations in the error-state order of MATH.md §2.2
    (m, m/s, rad, m/s², rad/s).  The simulator's come from
    :meth:`jaxnav.sim.SimConfig.initial_sigmas`, a real run's from
    :func:`jaxnav.episodes.real.real_initial_sigmas`."""
    sig = np.asarray(sigmas, dtype=np.float64)
    if sig.shape != (15,):
        raise ValueError(f"initial_covariance: expected 15 standard deviations, got shape {sig.shape}")
    return np.diag(np.square(sig))


class InsOutput(NamedTuple):
    """Per-sample output of an INS-only run (``jaxnav.run_ins``).

    Attributes:
        nav: ``NavState`` with a leading time axis ``(N, ...)``; sample 0 is the initial state.
        P: error-state covariance ``(N, 15, 15)``, or its diagonal ``(N, 15)`` when the caller
            asked for ``cov_output="diag"``.
        finite: ``(N,)`` bool, every value of the state and covariance finite at that sample.
    """

    nav: NavState
    P: Array
    finite: Array


@dataclass
class GroundTruth:
    """Reference trajectory; times in float64 seconds on the dataset's own clock.

    ``q_wxyz`` rotates body to world (``C_b^n``), scalar first.  Velocity and biases are
    ``None`` where the source does not provide them.
    """

    t: np.ndarray
    p: np.ndarray
    q_wxyz: np.ndarray
    v: np.ndarray | None = None
    bg: np.ndarray | None = None
    ba: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def rotations(self) -> Array:
        """``(N, 3, 3)`` ``C_b^n`` from the quaternions."""
        from jaxnav.rotations import quat_wxyz_to_dcm

        return quat_wxyz_to_dcm(jnp.asarray(self.q_wxyz))


@dataclass
class Sequence:
    """One recorded or simulated sequence, whatever its source.

    Attributes:
        name: short name (``"V1_01"``, ``"1LoopDown"``, ``"paper-loop"``).
        t: IMU sample times ``(N,)`` float64 s (strictly increasing).
        gyro: angular rate ``(N, 3)`` rad/s in b.
        accel: specific force ``(N, 3)`` m/s² in b.
        gravity: gravity magnitude to use with this sequence, m/s².
        truth: ground truth, if any.
        cam_t: camera frame times ``(M,)`` s, if known.
        camera: intrinsics of the camera, if known.
        R_cb: camera-to-body rotation ``C_c^b`` ``(3, 3)``, if known.
        lever_arm: optical centre in b ``(3,)`` m, if known.
        imu_noise: the sensor's own noise figures (e.g. from ``sensor.yaml``), if known.
        image_files: ``(M,)`` image paths matching ``cam_t``, if known.
        notes: what the reader had to assume or skipped (reported to the user).
    """

    name: str
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gravity: float = 9.80665
    truth: GroundTruth | None = None
    cam_t: np.ndarray | None = None
    camera: PinholeCamera | None = None
    R_cb: np.ndarray | None = None
    lever_arm: np.ndarray | None = None
    imu_noise: ImuNoise | None = None
    image_files: list[str] | None = None
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """IMU time span in seconds."""
        return float(self.t[-1] - self.t[0])


# ---- the estimator's types (jaxnav.filter, jaxnav.update) -------------------------------------------


def _choice(name: str, value: object, options: tuple) -> None:
    if value not in options:
        raise ValueError(f"{name} must be one of {options}, got {value!r}")


@dataclass(frozen=True)
class FilterConfig:
    """Static configuration of :func:`jaxnav.filter.run_filter` (hashable; it selects the
    compiled program).

    Attributes:
        method: ``"ins"``, ``"epipolar"`` (rows r_13), ``"threeview"`` or ``"trifocal"``.
        rows: trifocal rows per feature, 3 (default, MATH.md §6.6) or 4.
        mode: cross-covariance bookkeeping, ``"clone"`` (default) or ``"paper"`` (MATH.md §9.3).
        updates: ``"sequential"``, ``"loop"`` (sequential in the first pass, loop triplets
            after) or ``"both"``.
        gate_probability: χ² gate per feature (``None``: no gating), MATH.md §9.4.
        regate_below: the gate's breakdown point: when the gate at the prior keeps fewer than
            this fraction of an update's features (and ``iterations ≥ 2``), the first
            Gauss-Newton step uses all of them and the gate is applied at its iterate instead
            (:func:`jaxnav.gauss_newton.solve`).  ``None`` (default): the gate at the prior only.
            Measured at 0.5 on 200 runs of loop mode: lost runs 3 → 1, final error mean
            0.544 → 0.238 m, but keyframes in the 99 % NEES band after the first loop update
            85 → 56 % (one run finds a self-consistent wrong solution): hence opt-in.
        iterations: Gauss-Newton iterations of each update (1: the plain implicit EKF).
        normalize_scale: divide each residual by the size of its camera-centre baselines,
            which makes it exactly invariant to the overall scale
            (:func:`jaxnav.constraints.common.scale_normalized`).
        second_order_noise: add the second-order image-noise term to ``D R Dᵀ``
            (:func:`jaxnav.linearize.second_order_noise`); ``None``: only for ``rows=4``, whose
            fourth row has nearly no first-order noise.
        discretization: ``Φ``/``Q_d`` per IMU step (:func:`jaxnav.discretize.step_transition`):
            ``"auto"`` (default: chosen from the noise by :func:`jaxnav.filter.validate`, the
            closed form for random-walk biases, else the series), ``"closed_form"`` (exact for
            random-walk biases; refused with a finite correlation time), ``"series"`` or
            ``"van_loan"`` (Gauss-Markov biases).  Static, because the noise pytree is traced.
        checkpoint: wrap the camera-interval body in ``jax.checkpoint`` (memory of
            ``jax.grad`` ∝ keyframes, not IMU steps); no effect on a forward-only run.
        consensus: rounds of the consensus re-gate after each gated update (0: off): each
            round drops the used feature with the largest leave-one-out NIS if it exceeds
            the χ² gate and solves the update again from the prior (data snooping).
        image_points: the image points' linearization point (MATH.md §9.7): ``"sampson"``
            (default: ``H``, ``D`` and ``R`` at the Sampson-corrected points, the
            Gauss-Helmert linearization) or ``"measured"`` (at the measured pixels, §9.1).
        coordinates: error coordinates of the update (MATH.md §9.6): ``"invariant"``
            (default: right-invariant, ``δp′ = δp + [p̂]×φ``, ``δv′ = δv + [v̂]×φ`` inside
            the update) or ``"standard"`` (those of §2.2).
        jacobians_at: ``"estimate"`` (default) or ``"truth"``: ``H`` and ``D`` at the true
            states and noise-free pixels of ``FilterInputs.reference`` (the "ideal EKF"
            reference of a simulation; needs ``coordinates="standard"``).
        joint_gate_probability: joint NIS test of each update against ``χ²(dof)`` at this
            probability (``None``: off); what fails gets ``on_inconsistent``.
        joint_test_statistic: the NIS that test reads (MATH.md §9.10): ``"prior"`` (the NIS at
            the prior's linearization, the filter's predictive likelihood) or ``"final"`` (the
            NIS of the last Gauss-Newton linearization, the update's minimized cost).
        on_inconsistent: ``"inflate"`` (default: the image noise of that update is scaled
            by ``NIS/dof``) or ``"skip"`` (the update is not applied).  Reported per update
            in ``FilterOutput.response``.
        mean_jacobian: where each feature is re-linearized in the Gauss-Newton iterations
            (MATH.md §9.8): ``"leave_one_out"`` (default: at the iterate without that feature's
            own influence, so that its Jacobian is independent of its own image noise) or
            ``"iterate"`` (every feature at the iterate, the classic iterated EKF).
        jacobians: how each feature's ``H`` and ``D`` are computed: ``"analytic"`` (default:
            the closed forms of MATH.md §11, §7.2 and §8 chained through the scale
            normalization, :mod:`jaxnav.constraints.analytic`) or ``"autodiff"``
            (``jax.jacrev`` / ``jax.jacfwd`` of the residual,
            :mod:`jaxnav.constraints.autodiff`).  The two agree to rounding; the analytic
            form is several times cheaper per feature.  The second-order noise terms
            always differentiate the residual by autodiff (Hessians).
        state_second_order: add the Gaussian second-order filter's state term
            ``½ tr(A P A P)`` about the prior to each feature's noise, in every Gauss-Newton
            step (:func:`jaxnav.linearize.state_second_order_noise`; the iterated Gaussian
            second-order filter).  ``"loop"`` (default): in loop updates only; ``True``: in
            every update; ``False``: never.  A sequential update's prior is centimetres wide
            and the term changes little there (MATH.md §9.8); a loop update's prior in the
            second pass reaches metres against baselines of a few metres, where the
            first-order update drove 3 of 200 ``paper-loop`` runs away (docs/consistency.md,
            "Loop updates at a wide prior").
        ring_slots: keyframe records kept for loop triplets (``updates`` ``"loop"`` or
            ``"both"``; sequential triplets keep 3).  ``None`` (default):
            :func:`jaxnav.filter.validate` derives it from the schedule, the longest loop lag
            ``k − i1`` plus one rounded up to a multiple of 8 (fewer programs), at most ``K``;
            ``K`` when the schedule is traced.  A smaller ring is a smaller scan carry, which
            ``jax.grad`` saves once per checkpointed camera interval.
        loop_prior: the joint prior of a loop update in clone mode (MATH.md §9.9):
            ``"schmidt"`` (default: the first-pass poses a loop triplet uses are kept as
            Schmidt "consider" anchors with their exact cross-covariances to the live state
            and clones, updated by every update; the anchors themselves are never corrected),
            ``"full"`` (the same anchors, also corrected by every update: the exact reference,
            ``O(n_a²)`` per update) or ``"independent"`` (the stored first-pass records with
            ``P31 = P32 = 0``, MATH.md §9.3: over-confident, kept for comparison).
        anchor_slots: anchor records kept (``loop_prior`` ``"schmidt"``/``"full"``); ``None``
            (default): :func:`jaxnav.filter.validate` derives it from the schedule (the most
            anchors alive at once, rounded up to a multiple of 8; ``K`` for a traced schedule).
        state_gate_probability: the response of the state-space test of each update
            (MATH.md §9.10): the correction ``δ`` against ``P⁻ − P⁺`` in ``P⁻``'s square-root
            frame.  The statistic is always computed and reported (``FilterOutput.state_stat``,
            ``state_dof``); at this probability an update that fails it has its prior inflated
            by ``λ = statistic / threshold`` and is solved again (``FilterOutput.P_inflation``).
            ``None`` (default): report only.  Measured: in simulation the response fired at
            2 of 1880 updates (8 runs of loop mode) and changed little (NEES 16.6 both); on the real MH_05 images, whose
            datasheet IMU noise makes the prior over-confident (statistic 8.8 per informed
            dof), it fired at 38 of 68 updates and the inflations compounded (trifocal ATE
            0.127 → 2.08 m, three-view non-finite): what the statistic asks for there is a
            better noise model (``jaxnav tune``), not a bigger prior at each update.
        gn_chart: the chart of the Gauss-Newton pseudo-measurement ``z_j = −h(x̂ ⊕ δ_j) + H δ_j``:
            ``"local"`` (default: the local chart at the iterate, ``H_φ − H_p [p_j]×``) or
            ``"global"`` (``H`` the Jacobian in the prior's chart at ``δ_j``,
            ``(H_φ − H_p [Exp(φ_j) p̂]×) J_l(φ_j)`` per pose; measured worse in 200 runs of
            sequential ``paper-loop``: yaw NEES 1.76 → 2.76).
        smoother_tape: also return what the smoother needs (:class:`SmootherTape` in
            ``FilterOutput.tape``: the augmented prior and posterior covariances, ``Φ`` and the
            clone estimates of every keyframe, about 12 kB per keyframe); clone mode only.
        batch_axis: ``None`` (default) for a run on its own; under ``jax.vmap(...,
            axis_name=name)`` over runs, that ``name``.  The update's data-dependent steps
            (the consensus restarts, the joint test's inflation) then run while any run of
            the batch needs them, finished runs keeping their state, instead of becoming
            selects that run them for every run every time (2.5× the work of the
            default update).  :func:`jaxnav.batch.run_many` sets it for ``strategy="vmap"``.
    """

    method: str = "trifocal"
    rows: int = 3
    mode: str = "clone"
    updates: str = "sequential"
    gate_probability: float | None = 0.999
    regate_below: float | None = None
    iterations: int = 2
    normalize_scale: bool = True
    second_order_noise: bool | None = None
    discretization: str = "auto"
    checkpoint: bool = True
    consensus: int = 2
    image_points: str = "sampson"
    coordinates: str = "invariant"
    jacobians_at: str = "estimate"
    joint_gate_probability: float | None = 0.9999
    joint_test_statistic: str = "prior"
    on_inconsistent: str = "inflate"
    mean_jacobian: str = "leave_one_out"
    state_second_order: bool | str = "loop"
    jacobians: str = "analytic"
    ring_slots: int | None = None
    loop_prior: str = "schmidt"
    anchor_slots: int | None = None
    state_gate_probability: float | None = None
    gn_chart: str = "local"
    smoother_tape: bool = False
    batch_axis: str | None = None

    @property
    def anchored(self) -> bool:
        """Whether the run keeps first-pass anchors (MATH.md §9.9): clone mode, loop updates,
        ``loop_prior`` ``"schmidt"`` or ``"full"``, a method with updates."""
        return (self.mode == "clone" and self.updates != "sequential" and self.loop_prior != "independent"
                and self.method != "ins")  # fmt: skip

    @property
    def uses_second_order_noise(self) -> bool:
        """Whether the update adds the second-order noise term (``None``: only trifocal rows=4)."""
        if self.second_order_noise is not None:
            return self.second_order_noise
        return self.method == "trifocal" and self.rows == 4

    def __post_init__(self) -> None:
        _choice("method", self.method, METHODS)
        _choice("rows", self.rows, (3, 4))
        _choice("mode", self.mode, ("clone", "paper"))
        _choice("updates", self.updates, ("sequential", "loop", "both"))
        _choice("discretization", self.discretization, ("auto", "closed_form", "series", "van_loan"))
        _choice("image_points", self.image_points, ("sampson", "measured"))
        _choice("coordinates", self.coordinates, ("invariant", "standard"))
        _choice("jacobians_at", self.jacobians_at, ("estimate", "truth"))
        _choice("on_inconsistent", self.on_inconsistent, ("inflate", "skip"))
        _choice("joint_test_statistic", self.joint_test_statistic, ("prior", "final"))
        _choice("mean_jacobian", self.mean_jacobian, ("leave_one_out", "iterate"))
        _choice("jacobians", self.jacobians, ("analytic", "autodiff"))
        _choice("loop_prior", self.loop_prior, ("schmidt", "full", "independent"))
        _choice("gn_chart", self.gn_chart, ("global", "local"))
        if self.state_second_order not in (True, False, "loop"):
            raise ValueError(f"state_second_order must be True, False or 'loop', got {self.state_second_order!r}")
        if self.smoother_tape and self.mode != "clone":
            raise ValueError("smoother_tape needs mode='clone' (the smoother runs over the cloned state, MATH.md §16)")
        if self.anchor_slots is not None and (not isinstance(self.anchor_slots, int) or self.anchor_slots < 0):
            raise ValueError(f"anchor_slots must be None or an int >= 0, got {self.anchor_slots!r}")
        if not isinstance(self.consensus, int) or isinstance(self.consensus, bool) or self.consensus < 0:
            raise ValueError(f"consensus must be an int >= 0 (rounds of the re-gate), got {self.consensus!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.ring_slots is not None and (not isinstance(self.ring_slots, int) or self.ring_slots < 3):
            raise ValueError(f"ring_slots must be None or an int >= 3, got {self.ring_slots!r}")
        if self.batch_axis is not None and (not isinstance(self.batch_axis, str) or not self.batch_axis):
            raise ValueError(f"batch_axis must be None or the name of a vmap axis (a str), got {self.batch_axis!r}")
        if self.regate_below is not None and not 0.0 < self.regate_below <= 1.0:
            raise ValueError(f"regate_below must be in (0, 1] or None, got {self.regate_below!r}")
        for name in ("gate_probability", "joint_gate_probability", "state_gate_probability"):
            p = getattr(self, name)
            if p is not None and not 0.0 < p < 1.0:
                raise ValueError(f"{name} must be in (0, 1) or None, got {p!r}")

    def replace(self, **changes: object) -> FilterConfig:
        """A copy with some fields changed (validated again)."""
        import dataclasses

        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


class Camera(NamedTuple):
    """Camera pytree for the filter: intrinsics ``fx, fy, cx, cy`` (px), ``R_cb`` = ``C_c^b``
    ``(3, 3)`` and the lever arm ``(3,)`` (optical centre in b, m)."""

    fx: Array
    fy: Array
    cx: Array
    cy: Array
    R_cb: Array
    lever_arm: Array


def filter_camera_from(camera, R_cb: np.ndarray, lever_arm: np.ndarray):  # noqa: ANN001, ANN201
    """The filter's :class:`Camera` (intrinsics, ``R_cb``, lever arm ``(3,)`` m in b) from a
    :class:`~jaxnav.camera.PinholeCamera`."""
    import jax

    f = lambda x: jax.device_put(float(x))  # noqa: E731  (weak-typed scalars, as jnp.asarray(float) gives)
    return Camera(f(camera.fx), f(camera.fy), f(camera.cx), f(camera.cy),
                  *jax.device_put((np.asarray(R_cb, float), np.asarray(lever_arm, float))))  # fmt: skip


class FilterNoise(NamedTuple):
    """The noise parameters of :func:`jaxnav.filter.run_filter`, a pytree (differentiable):
    the IMU's continuous-time densities and bias correlation times (:class:`ImuNoise`,
    MATH.md §4.3 units), the image noise ``pixel_sigma`` (px, 1σ per coordinate) and
    ``P0_scale``, a dimensionless factor on the initial standard deviations
    (``P0 → P0_scale² · P0``; default 1).  Everything :class:`jaxnav.tune.NoiseParams` tunes
    is here, so a tuned noise model round-trips without loss."""

    imu: ImuNoise
    pixel_sigma: Array
    P0_scale: Array | float = 1.0


class FilterSchedule(NamedTuple):
    """Static-shape inputs of :func:`jaxnav.filter.run_filter` (``K`` keyframes, ``M`` slots).

    ``do_seq``/``do_loop`` ``(K,)`` say which triplet updates run at each keyframe;
    ``*_idx (K, 2)`` are the keyframes ``(i1, i2)`` of the triplet ending at keyframe ``k``;
    ``*_uv (K, M, 3, 2)`` the pixels of each matched feature in the three images (order
    ``t1, t2, t3``), ``*_mask (K, M)`` the valid ones.  Holding the triplets' pixels (not
    slots into per-keyframe arrays) lets a front end hand over chained matches directly and
    lets a simulation give every update its own image noise.
    """

    do_seq: Array
    seq_idx: Array
    seq_uv: Array
    seq_mask: Array
    do_loop: Array
    loop_idx: Array
    loop_uv: Array
    loop_mask: Array


class FilterReference(NamedTuple):
    """What a simulation knows and the filter does not, for ``jacobians_at="truth"``: true
    IMU positions ``p (K, 3)`` and ``C_b^n`` ``C (K, 3, 3)`` at the keyframes and the
    noise-free pixels of every triplet, ``seq_uv``/``loop_uv`` ``(K, M, 3, 2)``."""

    p: Array
    C: Array
    seq_uv: Array
    loop_uv: Array


class LinearizationPoses(NamedTuple):
    """Where the triplet factors are linearized instead of the prior (MATH.md §16, the
    iterated smoother: :func:`jaxnav.smooth.smooth_iterated`): IMU positions ``p (K, 3)`` (m,
    frame n) and attitudes ``C_b^n`` ``C (K, 3, 3)`` of every keyframe, e.g. the smoothed
    trajectory of the previous pass.  An update at keyframe ``k`` with views ``(i1, i2, k)``
    takes its first Gauss-Newton step at these three poses."""

    p: Array
    C: Array


class FilterInputs(NamedTuple):
    """One sequence for :func:`jaxnav.filter.run_filter` (``K`` keyframes, ``L`` IMU steps
    between them).

    Attributes:
        nav0: initial estimate at keyframe 0.
        P0: ``(15, 15)`` initial error covariance (MATH.md §2.2 order).
        dts: ``((K−1) L,)`` IMU step lengths, s; a step with ``dt = 0`` changes nothing, so
            unequal gaps between keyframes are padded with zero steps.
        gyro, accel: ``((K−1) L, 3)`` the IMU samples integrated over those steps (rad/s, m/s²).
        g_n: ``(3,)`` gravity in n, m/s².
        camera: :class:`Camera`.
        schedule: :class:`FilterSchedule`.
        reference: :class:`FilterReference` (simulation only; needed by ``jacobians_at="truth"``).
        linearize_at: :class:`LinearizationPoses`: linearize every triplet update (sequential
            and loop) at these poses, not at the prior (the iterated smoother's later passes).
    """

    nav0: NavState
    P0: Array
    dts: Array
    gyro: Array
    accel: Array
    g_n: Array
    camera: Camera
    schedule: FilterSchedule
    reference: FilterReference | None = None
    linearize_at: LinearizationPoses | None = None


class SmootherTape(NamedTuple):
    """What :func:`jaxnav.smooth.smooth` needs of a filter run (``FilterConfig.smoother_tape``),
    per keyframe ``k`` (leading axis ``K``), over the augmented state
    ``[x_k (15), pose_{k−1} (6), pose_{k−2} (6)]`` (clones ``(δp, φ)``, MATH.md §9.3, §16):
    ``P_prior (K, 27, 27)`` after the propagation to ``k``, before its updates (keyframe 0: the
    initial covariance); ``P_post (K, 27, 27)`` after its updates, before the clone shift;
    ``Phi (K, 15, 15)`` the transition over the interval ending at ``k`` (``Phi[0] = I``);
    ``clone_p (K, 2, 3)``, ``clone_C (K, 2, 3, 3)`` the clones' estimates after the updates
    (zeros where a clone does not exist yet: keyframes 0 and 1).

    With loop updates on exact anchors (``FilterConfig.loop_prior="full"``, MATH.md §9.9) the
    augmented state also holds the ``A`` anchor poses ``a_s`` (``(δp, φ)`` each) and the tape
    their blocks of the joint covariance: ``P_prior_xa``/``P_post_xa (K, 27, 6A)`` and
    ``P_prior_aa``/``P_post_aa (K, 6A, 6A)`` (at the same moments as ``P_prior``/``P_post``),
    the anchors' estimates after the updates ``anc_p (K, A, 3)``, ``anc_C (K, A, 3, 3)``, and
    ``anchor_made (K,)`` the slot that clone B (keyframe ``k − 2``) becomes at the end of
    keyframe ``k`` (``−1``: none).  ``None`` without anchors."""

    P_prior: Array
    P_post: Array
    Phi: Array
    clone_p: Array
    clone_C: Array
    P_prior_xa: Array | None = None
    P_prior_aa: Array | None = None
    P_post_xa: Array | None = None
    P_post_aa: Array | None = None
    anc_p: Array | None = None
    anc_C: Array | None = None
    anchor_made: Array | None = None


class FilterOutput(NamedTuple):
    """Per-keyframe outputs of :func:`jaxnav.filter.run_filter` (leading axis ``K``).

    ``nav_prior``/``nav`` are the states at each keyframe before and after its updates;
    ``P_diag`` the posterior covariance diagonal ``(K, 15)``; ``P`` the full posterior
    ``(K, 15, 15)``; ``nis``, ``dof``, ``used`` ``(K, 2)`` for the (sequential, loop) updates
    (zero where none ran): NIS of the update at the prior, its scalar rows, the features that
    entered it; ``logdet`` ``(K, 2)`` the log-determinant of that update's innovation
    covariance (so ``−½ (nis + logdet + dof log 2π)`` is its log-likelihood);
    ``feature_used`` ``(K, 2, M)`` which features passed the gate; ``finite`` ``(K,)`` every
    state and covariance entry finite; ``response`` ``(K, 2)`` int the joint NIS test's
    response (:data:`jaxnav.consistency.RESPONSES`: 0 accepted, 1 inflated, 2 skipped) and
    ``inflation`` ``(K, 2)`` the image-noise factor applied (1 when none).  The state-space
    test (MATH.md §9.10): ``state_stat`` ``(K, 2)`` the statistic ``δ̃ᵀ(M̃ + εI)⁻¹δ̃``,
    ``state_dof`` ``(K, 2)`` its informed degrees of freedom (its mean under the model),
    ``P_inflation`` ``(K, 2)`` the prior-covariance factor applied when it failed (1 when none);
    ``neg_pivots`` ``(K, 2)`` int the joint prior's pivots negative beyond rounding (an
    indefinite prior: 0 for a sound one).  ``tape``: the smoother's inputs
    (:class:`SmootherTape`) with ``FilterConfig.smoother_tape``, else ``None``.
    """

    nav_prior: NavState
    nav: NavState
    P: Array
    P_diag: Array
    nis: Array
    dof: Array
    used: Array
    logdet: Array
    feature_used: Array
    finite: Array
    response: Array
    inflation: Array
    state_stat: Array
    state_dof: Array
    P_inflation: Array
    neg_pivots: Array
    tape: SmootherTape | None = None
