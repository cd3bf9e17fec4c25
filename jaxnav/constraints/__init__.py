"""Measurement models: trifocal (MATH.md §5-6), three-view (§7) and epipolar (§8) residuals,
their Jacobians by automatic differentiation (``jax.jacfwd`` / ``jax.jacrev``) and, for the
tests, analytically (§11)."""

from jaxnav.constraints.autodiff import measurement_jacobians, residual_and_jacobians
from jaxnav.constraints.epipolar import epipolar_residual
from jaxnav.constraints.threeview import threeview_residual, threeview_residual_with_pairs
from jaxnav.constraints.trifocal import (
    navigation_cameras,
    point_point_point,
    relative_cameras,
    tensor_from_poses,
    transfer_point,
    trifocal_residual,
    trifocal_tensor,
    trifocal_tensor_canonical,
    trilinearities,
)

__all__ = [
    "epipolar_residual",
    "measurement_jacobians",
    "navigation_cameras",
    "point_point_point",
    "relative_cameras",
    "residual_and_jacobians",
    "tensor_from_poses",
    "threeview_residual",
    "threeview_residual_with_pairs",
    "transfer_point",
    "trifocal_residual",
    "trifocal_tensor",
    "trifocal_tensor_canonical",
    "trilinearities",
]
