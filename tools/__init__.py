"""Tools: evaluation, simulation, training and benchmarks (evvo.tools)."""
