"""Training of the frontend networks on simulated sequences (``evvo train``)."""
