"""jaxnav: landmark-free vision-aided inertial navigation in JAX.

Public API (frames, units and conventions: README "Conventions" and MATH.md §1-4).
Precision is the caller's choice: turn on JAX's 64-bit mode (``jax.config.update`` with the
x64 flag, as the README quickstart does) before using the filter; importing jaxnav never
changes it.
"""

import importlib
from typing import TYPE_CHECKING, Any

#: where each public name is defined; the name is imported on first use (PEP 562), so that
#: ``import jaxnav`` (and ``jaxnav --help``) starts no JAX
_PUBLIC = {
    "jaxnav.camera": ("PinholeCamera", "camera_pose", "project"),
    "jaxnav.constraints": ("epipolar_residual", "measurement_jacobians", "threeview_residual", "trifocal_residual",
                           "trifocal_tensor", "trilinearities"),
    "jaxnav.discretize": ("error_state_F", "noise_G", "van_loan"),
    "jaxnav.error_state": ("inject", "nav_error"),
    "jaxnav.gravity": ("G0", "gravity_vector", "normal_gravity"),
    "jaxnav.ins": ("integrate_ins", "mechanize_step", "propagate_covariance", "run_ins"),
    "jaxnav.types": ("ERROR_STATE_NAMES", "GroundTruth", "ImuNoise", "InsOutput", "NavState", "Sequence"),
}  # fmt: skip
_MODULE_OF = {name: module for module, names in _PUBLIC.items() for name in names}

if TYPE_CHECKING:
    from jaxnav.camera import PinholeCamera, camera_pose, project
    from jaxnav.constraints import (
        epipolar_residual,
        measurement_jacobians,
        threeview_residual,
        trifocal_residual,
        trifocal_tensor,
        trilinearities,
    )
    from jaxnav.discretize import error_state_F, noise_G, van_loan
    from jaxnav.error_state import inject, nav_error
    from jaxnav.gravity import G0, gravity_vector, normal_gravity
    from jaxnav.ins import integrate_ins, mechanize_step, propagate_covariance, run_ins
    from jaxnav.types import ERROR_STATE_NAMES, GroundTruth, ImuNoise, InsOutput, NavState, Sequence


def __getattr__(name: str) -> Any:
    """The public name ``name`` from its defining module (imported on first use)."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxnav' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_MODULE_OF])


__version__ = "0.1.0"

__all__ = [
    "ERROR_STATE_NAMES",
    "G0",
    "GroundTruth",
    "ImuNoise",
    "InsOutput",
    "NavState",
    "PinholeCamera",
    "Sequence",
    "camera_pose",
    "epipolar_residual",
    "error_state_F",
    "gravity_vector",
    "inject",
    "integrate_ins",
    "measurement_jacobians",
    "mechanize_step",
    "nav_error",
    "noise_G",
    "normal_gravity",
    "project",
    "propagate_covariance",
    "run_ins",
    "threeview_residual",
    "trifocal_residual",
    "trifocal_tensor",
    "trilinearities",
    "van_loan",
]
