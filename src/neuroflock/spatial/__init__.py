"""Measures of flocks in space: the kNN search (:mod:`~neuroflock.spatial.neighbors`) and
the flocking metrics of trajectories (:mod:`~neuroflock.spatial.metrics`)."""
