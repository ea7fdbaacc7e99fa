"""Networks of the frontend: shared blocks, the tracker network (and later the disparity network)."""
