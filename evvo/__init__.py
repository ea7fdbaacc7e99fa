"""evvo: stereo visual odometry with an event camera beside a frame camera."""

import os

# torch's CPU threads are OpenMP threads, which by default spin while they wait for work. The
# networks run one small batch per step, so they wait most of the time: with two evvo processes
# on a 2-core machine each ran 5.4x slower than alone (hybrid + learned at 18.9x real time
# instead of 3.5x); passive waiting keeps them at 5.1x, and a run alone was as fast as before
# on that machine (docs/benchmarks.md, "Two runs at once"). It takes effect only if torch has
# not loaded OpenMP yet (import evvo first); a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
