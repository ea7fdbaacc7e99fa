"""Association of two trajectories by nearest timestamp, exactly as evo does it.

evo (``evo.core.sync.associate_trajectories``) starts from the trajectory with fewer poses and,
for each of its stamps, takes the nearest stamp of the other within ``max_diff``; a pose of the
longer trajectory may be matched twice. Of the two neighbouring stamps, the later one is taken
only when it is strictly closer; on a tie the earlier one wins.
"""

from __future__ import annotations

import numpy as np

from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError


def matching_indices(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i1, i2) of the nearest ``stamps_2`` entry within ``max_diff_s`` for each of
    ``stamps_1`` (both sorted), vectorised."""
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.asarray(stamps_2, dtype=np.float64)
    if len(s1) == 0 or len(s2) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    in_range = (s1 >= s2[0] - max_diff_s) & (s1 <= s2[-1] + max_diff_s)
    upper = np.minimum(np.searchsorted(s2, s1, side="right"), len(s2) - 1)
    diff_ub = s2[upper] - s1
    diff_lb = np.where(upper > 0, s1 - s2[np.maximum(upper - 1, 0)], np.inf)
    take_upper = (diff_ub <= max_diff_s) & (diff_ub < diff_lb)
    take_lower = ~take_upper & (diff_lb <= max_diff_s) & (diff_lb <= diff_ub)
    keep = in_range & (take_upper | take_lower)
    i2 = np.where(take_upper, upper, upper - 1)
    return np.flatnonzero(keep), i2[keep].astype(np.int64)


def associate(
    ref: Trajectory, est: Trajectory, max_diff_s: float = 0.01
) -> tuple[Trajectory, Trajectory]:
    """Reduce both trajectories to their matched poses (same length, matching order).

    Raises:
        TrajectoryError: no stamp of one lies within ``max_diff_s`` of the other.
    """
    est_longer = len(est) > len(ref)
    short, long_ = (ref, est) if est_longer else (est, ref)
    i_short, i_long = matching_indices(short.t_s, long_.t_s, max_diff_s)
    if len(i_short) == 0:
        raise TrajectoryError(
            f"no matching timestamps between {ref.name or 'reference'} "
            f"[{ref.t_s[0]:.3f}, {ref.t_s[-1]:.3f}] s and {est.name or 'estimate'} "
            f"[{est.t_s[0]:.3f}, {est.t_s[-1]:.3f}] s with max diff {max_diff_s} s"
        )
    short, long_ = short.subset(i_short), long_.subset(i_long)
    return (short, long_) if est_longer else (long_, short)
