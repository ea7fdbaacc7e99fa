"""Alignment of an estimated trajectory to the reference: Umeyama (SE3 / Sim3) or first pose."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from evvo.sequence.calib import invert_se3
from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError


class AlignMode(str, enum.Enum):
    se3 = "se3"  # rotation + translation (evo -a)
    sim3 = "sim3"  # rotation + translation + scale (evo -as)
    none = "none"
    origin = "origin"  # first estimated pose onto the first reference pose (evo --align_origin)


@dataclass(frozen=True)
class Alignment:
    """``p_ref = scale * R @ p_est + t``."""

    R: np.ndarray
    t: np.ndarray
    scale: float

    @property
    def T(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> Alignment:
    """Least-squares similarity mapping points x (N, 3) onto y (N, 3) (Umeyama 1991)."""
    if len(x) < 3:
        raise TrajectoryError(f"alignment needs at least 3 matched poses, got {len(x)}")
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float((xc**2).sum()) / len(x)
    cov = yc.T @ xc / len(x)
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise TrajectoryError("degenerate trajectory (all positions on a line or a point)")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    R = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    return Alignment(R, mean_y - scale * R @ mean_x, scale)


def align(est: Trajectory, ref: Trajectory, mode: AlignMode) -> tuple[Trajectory, Alignment]:
    """The estimate aligned to the reference (both associated, same length)."""
    if mode == AlignMode.none:
        alignment = Alignment(np.eye(3), np.zeros(3), 1.0)
    elif mode == AlignMode.origin:
        T = ref.T_world_cam[0] @ invert_se3(est.T_world_cam[0])
        alignment = Alignment(T[:3, :3], T[:3, 3], 1.0)
    else:
        alignment = umeyama(est.positions, ref.positions, with_scale=mode == AlignMode.sim3)
    return est.transformed(alignment.T, alignment.scale), alignment
