"""Benchmarks of evvo stages (evvo.tools.bench)."""
