"""Simulation presets: the project's ``paper-loop`` defaults and Indelman's ``indelman`` values.

``paper-loop`` follows MATH.md §12.4 (choices of this project, since Fang's simulation
parameters were not recovered, open point O12).  ``indelman`` takes the sensor, camera and
initial-error values of Indelman et al. (TAES 2012; MATH.md §12.3) with a geometry scaled
to fit them: an aerial loop at 100 m/s and 2000 m altitude, keyframes every 0.5 s, so the
sequential baseline is 50 m (half the paper's ``T12 = 100 m``) and consecutive triplets
overlap by about 60 % of the 255 m along-track footprint.  Its trajectory is a
reconstruction, not the paper's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from jaxnav.types import ImuNoise, arw_to_density, deg_per_h_to_rad_per_s, mg_to_m_per_s2, vrw_to_density


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated world and the statistics of its runs.

    Geometry (navigation frame ENU, metres, seconds): the vehicle flies an ellipse with
    semi-axes ``loop_a`` × ``loop_b`` centred at the origin, at height ``altitude`` above the
    ground plane z = 0 (plus a sinusoidal ``altitude_wiggle``), once per ``loop_period``;
    heading follows the velocity; roll and pitch carry sinusoidal excitation of amplitude
    ``attitude_wiggle_deg``.  Landmarks lie uniformly in a band of half-width
    ``landmark_band`` around the ground track with density ``landmark_density`` (1/m²) and
    heights uniform in ``±relief``.

    Sensors: IMU at ``imu_rate_hz``; a downward pinhole camera (``focal_px``,
    ``image_width`` × ``image_height``, pixel noise ``pixel_sigma``) at ``camera_rate_hz``,
    with lever arm ``lever_arm`` (body frame, m); a keyframe every ``keyframe_every``
    camera frames; at most ``max_features`` observations per frame.

    Errors (1σ): turn-on biases ``accel_bias_mg`` / ``gyro_bias_deg_h``; white noise from
    ``vrw`` (m/s/√h) and ``arw`` (deg/√h); bias random walks (densities); initial position,
    velocity and attitude errors.

    Schedule (MATH.md §10, O9, O10): sequential triplets (k-2, k-1, k) wherever at least
    ``min_triplets`` landmarks are common; loop triplets during later passes, at most one
    every ``loop_interval`` seconds, from the consecutive first-pass keyframe pair with the
    most common landmarks.
    """

    name: str = "paper-loop"
    duration: float = 215.0
    imu_rate_hz: float = 200.0
    camera_rate_hz: float = 20.0
    keyframe_every: int = 10
    loop_a: float = 20.0
    loop_b: float = 12.0
    loop_period: float = 107.5
    altitude: float = 5.0
    altitude_wiggle: float = 0.3
    attitude_wiggle_deg: float = 2.0
    landmark_band: float = 8.0
    landmark_density: float = 2.0
    relief: float = 1.0
    focal_px: float = 400.0
    image_width: int = 640
    image_height: int = 480
    pixel_sigma: float = 1.0
    max_features: int = 128
    lever_arm: tuple[float, float, float] = (0.1, 0.0, -0.05)
    accel_bias_mg: float = 10.0
    gyro_bias_deg_h: float = 10.0
    vrw: float = 0.05
    arw: float = 0.1
    accel_bias_rw: float = 1e-4
    gyro_bias_rw: float = 1e-6
    init_pos_sigma: float = 0.1
    init_vel_sigma: float = 0.05
    init_roll_pitch_sigma_deg: float = 0.1
    init_yaw_sigma_deg: float = 0.5
    min_triplets: int = 10
    loop_interval: float = 5.0
    gravity: float = 9.80665
    world_seed: int = 0

    @property
    def imu_noise(self) -> ImuNoise:
        """Continuous-time noise densities of the simulated IMU (MATH.md §4.3 units)."""
        return ImuNoise(
            sigma_a=vrw_to_density(self.vrw),
            sigma_g=arw_to_density(self.arw),
            sigma_ba=self.accel_bias_rw,
            sigma_bg=self.gyro_bias_rw,
        )

    @property
    def accel_bias_sigma(self) -> float:
        """Turn-on accelerometer bias, m/s² (1σ per axis)."""
        return mg_to_m_per_s2(self.accel_bias_mg)

    @property
    def gyro_bias_sigma(self) -> float:
        """Turn-on gyro bias, rad/s (1σ per axis)."""
        return deg_per_h_to_rad_per_s(self.gyro_bias_deg_h)

    def initial_sigmas(self) -> tuple[float, ...]:
        """The 15 standard deviations of the initial error (MATH.md §2.2 order)."""
        rp = math.radians(self.init_roll_pitch_sigma_deg)
        yaw = math.radians(self.init_yaw_sigma_deg)
        return (
            (self.init_pos_sigma,) * 3
            + (self.init_vel_sigma,) * 3
            + (rp, rp, yaw)
            + (self.accel_bias_sigma,) * 3
            + (self.gyro_bias_sigma,) * 3
        )

    def replace(self, **changes: object) -> SimConfig:
        """A copy with some fields changed (unknown names raise ``TypeError``)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


PRESETS: dict[str, SimConfig] = {
    "paper-loop": SimConfig(),
    "indelman": SimConfig(
        name="indelman",
        duration=860.0,
        imu_rate_hz=100.0,
        camera_rate_hz=4.0,
        keyframe_every=2,
        loop_a=8000.0,
        loop_b=4500.0,
        loop_period=400.0,
        altitude=2000.0,
        altitude_wiggle=20.0,
        attitude_wiggle_deg=1.0,
        landmark_band=300.0,
        landmark_density=0.001,
        relief=20.0,
        focal_px=1570.0,
        image_width=300,
        image_height=200,
        pixel_sigma=1.0,
        max_features=96,
        lever_arm=(0.0, 0.0, 0.0),
        accel_bias_mg=10.0,
        gyro_bias_deg_h=10.0,
        vrw=0.05,
        arw=0.1,
        accel_bias_rw=1e-4,
        gyro_bias_rw=1e-6,
        init_pos_sigma=100.0,
        init_vel_sigma=0.3,
        init_roll_pitch_sigma_deg=0.1,
        init_yaw_sigma_deg=0.1,
        loop_interval=20.0,
    ),
    # paper-loop geometry with a low-cost MEMS IMU (3× the white noise and 10× the bias random
    # walks of the ADIS16448 datasheet values in EuRoC's sensor.yaml) and 0.5 px features: a
    # world in which the IMU noise is visible in the innovations, used for noise tuning
    # (jaxnav.tune; at paper-loop's tactical-grade IMU only the pixel noise is identifiable)
    "mems-loop": SimConfig(
        name="mems-loop",
        duration=60.0,
        imu_rate_hz=100.0,
        pixel_sigma=0.5,
        accel_bias_mg=3.0,
        init_vel_sigma=0.015,
        vrw=3 * 2.0e-3 * 60.0,
        arw=3 * math.degrees(1.6968e-4) * 60.0,
        accel_bias_rw=10 * 3.0e-3,
        gyro_bias_rw=10 * 1.9393e-5,
    ),
}


def get_preset(name: str) -> SimConfig:
    """Look up a preset by name; the error lists the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
