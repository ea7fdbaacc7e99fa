"""Ground truth of an M3ED sequence: poses (``Cn_T_C0``) and depth of the left event camera.

World frame = the left event camera at the first GT stamp, so ``T_world_cam = inv(Cn_T_C0)``.
GT runs at 10 Hz (the lidar rate), not on the frame grid: :meth:`PoseGroundTruth.interpolate`
gives the pose at any time (linear position, slerp rotation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from evvo.errors import GroundTruthError, SequenceError
from evvo.sequence import h5
from evvo.sequence.calib import check_rigid, invert_se3
from evvo.sequence.frames import read_times_us


@dataclass(frozen=True)
class PoseGroundTruth:
    """GT poses of the left event camera.

    Attributes:
        t_us: (P,) int64 strictly increasing stamps, us.
        T_world_cam: (P, 4, 4) float64, camera-to-world (world = camera at the first stamp).
    """

    t_us: np.ndarray
    T_world_cam: np.ndarray

    def __len__(self) -> int:
        return len(self.t_us)

    @property
    def rate_hz(self) -> float:
        if len(self) < 2:
            return 0.0
        return (len(self) - 1) / ((self.t_us[-1] - self.t_us[0]) / 1e6)

    @cached_property
    def _slerp(self) -> Slerp:
        return Slerp(
            self.t_us.astype(np.float64), Rotation.from_matrix(self.T_world_cam[:, :3, :3])
        )

    def covers(self, t_us: np.ndarray | int) -> np.ndarray:
        """Boolean mask: which times lie inside the GT time range."""
        t = np.asarray(t_us)
        return (t >= self.t_us[0]) & (t <= self.t_us[-1])

    def interpolate(self, t_us: np.ndarray | int) -> np.ndarray:
        """Poses at ``t_us`` ((N,) int or float us): (N, 4, 4) ``T_world_cam``.

        Raises:
            GroundTruthError: a requested time lies outside the GT range.
        """
        t = np.atleast_1d(np.asarray(t_us, dtype=np.float64))
        if len(self) < 2:
            raise GroundTruthError("pose GT needs at least two poses to interpolate")
        outside = ~self.covers(t)
        if np.any(outside):
            bad = t[outside][0]
            raise GroundTruthError(
                f"time {bad:.0f} us outside the GT range [{self.t_us[0]}, {self.t_us[-1]}] us"
            )
        stamps = self.t_us.astype(np.float64)
        out = np.zeros((len(t), 4, 4))
        out[:, :3, :3] = self._slerp(t).as_matrix()
        for axis in range(3):
            out[:, axis, 3] = np.interp(t, stamps, self.T_world_cam[:, axis, 3])
        out[:, 3, 3] = 1.0
        return out


def read_pose_gt(path: Path) -> PoseGroundTruth:
    """Read ``Cn_T_C0`` and ``ts`` from a ``_pose_gt.h5`` or ``_depth_gt.h5`` file."""
    with h5.open_h5(path) as f:
        return _read_poses(f)


def _read_poses(f: h5py.File) -> PoseGroundTruth:
    poses_ds = h5.require_dataset(f, "Cn_T_C0", "f", (None, 4, 4))
    ts = read_times_us(h5.require_dataset(f, "ts", "iuf", (None,)))
    Cn_T_C0 = h5.read(poses_ds).astype(np.float64)
    if len(ts) != len(Cn_T_C0):
        raise SequenceError(
            f"{h5.describe(poses_ds)}: {len(Cn_T_C0)} poses for {len(ts)} stamps in ts"
        )
    if len(ts) == 0:
        raise SequenceError(f"{h5.describe(poses_ds)}: no poses")
    h5.check_non_decreasing(ts, h5.describe(f["ts"]), strict=True)
    check_rigid(Cn_T_C0, h5.describe(poses_ds), SequenceError)
    return PoseGroundTruth(t_us=ts, T_world_cam=invert_se3(Cn_T_C0))


class DepthGroundTruth:
    """Lazy depth maps ``depth/prophesee/left`` (P, H, W) float32 m, inf = no data, raw grid."""

    def __init__(self, path: Path, camera: str = "prophesee/left"):
        self.path = path
        self._file = h5.open_h5(path)
        try:
            self._depth = h5.require_dataset(self._file, f"depth/{camera}", "f", (None, None, None))
            self.t_us = read_times_us(h5.require_dataset(self._file, "ts", "iuf", (None,)))
            if len(self.t_us) != self._depth.shape[0]:
                raise SequenceError(
                    f"{h5.describe(self._depth)}: {self._depth.shape[0]} maps, "
                    f"{len(self.t_us)} stamps"
                )
        except SequenceError:
            self._file.close()
            raise
        self.height, self.width = int(self._depth.shape[1]), int(self._depth.shape[2])

    def __len__(self) -> int:
        return len(self.t_us)

    def __getitem__(self, index: int) -> np.ndarray:
        """(H, W) float32 depth along z, m; inf where there is no data."""
        if not 0 <= index < len(self):
            raise GroundTruthError(f"{h5.describe(self._depth)}: map {index} out of range")
        return h5.read(self._depth, np.s_[index]).astype(np.float32, copy=False)

    def index_nearest(self, t_us: int) -> int:
        return int(np.argmin(np.abs(self.t_us - int(t_us))))

    def close(self) -> None:
        self._file.close()
