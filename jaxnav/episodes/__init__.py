"""The episodes wing: every source made into an :class:`~jaxnav.episodes.episode.Episode`,
the one thing the filter, the smoother and the results read.

* :mod:`jaxnav.episodes.episode`: the :class:`Episode` type (imports no builder);
* :mod:`jaxnav.episodes.simulated`: a seed of a simulation preset (:mod:`jaxnav.sim`);
* :mod:`jaxnav.episodes.real`: a real dataset (:func:`~jaxnav.episodes.real.prepare`), from
  :mod:`jaxnav.episodes.load` (reader dispatch, IMU cleaning and per-interval split),
  :mod:`jaxnav.episodes.keyframes` (keyframe choice and per-source defaults) and
  :mod:`jaxnav.episodes.features` (image, render and track front ends, loop finding).

Running methods on an episode is the results side's (:mod:`jaxnav.evaluate`,
:mod:`jaxnav.results`, :mod:`jaxnav.monte_carlo`).
"""
