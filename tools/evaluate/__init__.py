"""Trajectory evaluation (ATE, RPE, drift) that agrees with evo, and its reports."""
