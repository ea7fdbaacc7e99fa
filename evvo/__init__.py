"""evvo: stereo visual odometry with an event camera beside a frame camera."""

import os

# torch's CPU threads are OpenMP threads, which by default spin while they wait for work. The
# networks run one small batch per step, so they wait most of the time: with two evvo processes
# on a 2-core machine each ran 5.4x slower than alone (hybrid + learned at 18.9x real time
# instead of 3.5x); passive waiting keeps them at 5.1x, at no cost to a run alone
# (docs/benchmarks.md, "Pipeline: real-time factor and memory"). It must be set before torch
# loads OpenMP; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
