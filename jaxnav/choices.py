"""The names a user chooses from: constraint methods, losses, datasets, feature sources, front
ends and simulation presets.

They are plain tuples in a module that imports nothing, so that the CLI's parsers (and
``jaxnav --help``) list them without starting JAX.  Each tuple is defined here only; the
modules that act on the names import them from here.
"""

#: Methods of the filter (MATH.md §5-8): INS only and the three constraints.
METHODS = ("ins", "epipolar", "threeview", "trifocal")

#: Losses of ``jaxnav tune`` (MATH.md §12): innovation likelihood, position error, NEES.
LOSSES = ("nll", "position", "nees")

#: Dataset readers of ``jaxnav run`` / ``tune`` (:mod:`jaxnav.datasets`).
DATASETS = ("euroc", "tumvi", "sfly", "eqvio")

#: Feature sources of ``jaxnav run --features``: simulated pixels along the real trajectory,
#: recorded feature tracks, a front end on real images, a front end on rendered images.
FEATURES = ("synthetic", "tracks", "images", "rendered")

#: Front ends of ``jaxnav run --frontend``: KLT tracks (the default for real images) or the
#: paper's descriptors (SIFT keypoints with SIFT or ICIMGP descriptors).
FRONTENDS = ("klt", "sift", "icimgp")

#: Simulation presets (:data:`jaxnav.sim.presets.PRESETS` holds their configurations, in this order).
PRESET_NAMES = ("paper-loop", "indelman", "mems-loop")

__all__ = ["DATASETS", "FEATURES", "FRONTENDS", "LOSSES", "METHODS", "PRESET_NAMES"]
