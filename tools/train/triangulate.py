"""DLT triangulation for pose-supervised fine-tuning (the paper's second training stage).

A predicted track observed in several frames with known (GT) camera poses gives one 3D point by
the direct linear transform (SVD of the stacked projection constraints); reprojecting it into
every pose gives the targets of the reprojection loss, so no GT tracks are needed.
"""

from __future__ import annotations

import numpy as np

from evvo.errors import TrackingError
from evvo.sequence.calib import invert_se3


def triangulate_dlt(xy: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """3D point (3,) in the world from normalised observations (K, 2) at poses (K, 4, 4)."""
    if len(xy) < 2:
        raise TrackingError("triangulation needs at least two observations")
    P = invert_se3(T_world_cam)[:, :3, :]  # (K, 3, 4) world -> camera
    rows = np.concatenate([xy[:, :1] * P[:, 2] - P[:, 0], xy[:, 1:2] * P[:, 2] - P[:, 1]])
    _, _, vt = np.linalg.svd(rows)
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        raise TrackingError("degenerate triangulation (point at infinity)")
    return X[:3] / X[3]


def reproject(p_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Normalised projections (K, 2) of a world point (3,) into the cameras at (K, 4, 4)."""
    T = invert_se3(T_world_cam)
    p_cam = T[:, :3, :3] @ p_world + T[:, :3, 3]
    return p_cam[:, :2] / p_cam[:, 2:3]
