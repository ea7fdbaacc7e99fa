"""Simulation of M3ED-layout sequences with ground truth (``evvo simulate``)."""
