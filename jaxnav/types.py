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
