"""Networks of the frontend: shared blocks and the tracker network."""
