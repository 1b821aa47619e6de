"""The data layer: frame schema, on-disk store, correspondences, degradations, pairs."""
