"""Image front end: KLT tracks from the middle view (:mod:`jaxnav.vision.klt`) or SIFT (or the
ICIMGP reconstruction) + ratio test + chaining, RANSAC, spatial bucketing of the triplets kept
(:func:`spread_order`), a disk cache, and renders of a textured ground plane for tests with
known truth.

NumPy + OpenCV only (no JAX tracing here: the filter receives the triplets as arrays).
Coordinates and frames: :mod:`jaxnav.vision.features` (pixels, undistorted pixels,
normalized coordinates), :mod:`jaxnav.vision.render` (ENU ground plane, ``R_cn = C_c^n``).
ICIMGP is a reconstruction from ``shared/design/ICIMGP.md``; see :mod:`jaxnav.vision.icimgp`.
"""

from jaxnav.vision.cache import DiskCache, cache_key, default_cache_dir
from jaxnav.vision.features import (
    Features,
    FrontEndConfig,
    FrontEndError,
    NoMatchesError,
    PairMatch,
    detect_and_describe,
    fit_pure_rotation,
    match_descriptors,
    match_features,
    undistort_pixels,
)
from jaxnav.vision.frontend import Frame, FrontEnd
from jaxnav.vision.icimgp import ICIMGPParams, describe_icimgp, describe_keypoints
from jaxnav.vision.klt import KLTParams, detect_corners, track_fb
from jaxnav.vision.render import (
    downward_R_cn,
    grace_hopper_texture,
    ground_point_of_pixel,
    project_points,
    render_view,
    texture_point_pixel,
)
from jaxnav.vision.triplets import Triplets, chain_triplets, pad_triplets, spread_order

__all__ = [
    "DiskCache",
    "Features",
    "Frame",
    "FrontEnd",
    "FrontEndConfig",
    "FrontEndError",
    "ICIMGPParams",
    "KLTParams",
    "NoMatchesError",
    "PairMatch",
    "Triplets",
    "cache_key",
    "chain_triplets",
    "default_cache_dir",
    "describe_icimgp",
    "describe_keypoints",
    "detect_and_describe",
    "detect_corners",
    "downward_R_cn",
    "fit_pure_rotation",
    "grace_hopper_texture",
    "ground_point_of_pixel",
    "match_descriptors",
    "match_features",
    "pad_triplets",
    "project_points",
    "render_view",
    "spread_order",
    "texture_point_pixel",
    "track_fb",
    "undistort_pixels",
]
