"""The paper's simulation scenario: a closed loop flown twice over a random landmark field.

:func:`build_world` makes the deterministic part (truth, landmarks, observations, keyframe
schedule), :func:`simulate_run` one random Monte Carlo run of it (vmappable over keys).
"""

from jaxnav.sim.presets import PRESETS, SimConfig, get_preset
from jaxnav.sim.runs import (
    SimRun,
    WorldArrays,
    cached_world,
    simulate_run,
    simulate_runs,
    true_state,
    true_trajectory,
    world_arrays,
)
from jaxnav.sim.world import (
    Schedule,
    World,
    build_world,
    trajectory_kinematics,
    truth_by_discrete_mechanization,
)

__all__ = [
    "PRESETS",
    "Schedule",
    "SimConfig",
    "SimRun",
    "World",
    "WorldArrays",
    "build_world",
    "cached_world",
    "get_preset",
    "simulate_run",
    "simulate_runs",
    "trajectory_kinematics",
    "true_state",
    "true_trajectory",
    "truth_by_discrete_mechanization",
    "world_arrays",
]
