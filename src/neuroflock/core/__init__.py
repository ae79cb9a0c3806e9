"""Bottom layer: typed configs, state, trajectories, file formats, errors, metrics, kNN."""
