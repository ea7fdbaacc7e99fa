"""Trajectories and the TUM file format (``timestamp tx ty tz qx qy qz qw``, seconds, metres).

A :class:`Trajectory` holds stamps in seconds and poses ``T_world_cam`` (N, 4, 4). Reading a TUM
file checks every line; a bad line gives one error naming the file and the line number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from evvo.errors import EvvoError


class TrajectoryError(EvvoError):
    """A trajectory file or pair of trajectories cannot be evaluated."""


@dataclass(frozen=True)
class Trajectory:
    """Poses over time.

    Attributes:
        t_s: (N,) float64 strictly increasing stamps, s.
        T_world_cam: (N, 4, 4) float64 camera-to-world poses.
        name: for messages and plots.
    """

    t_s: np.ndarray
    T_world_cam: np.ndarray
    name: str = ""

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions, m."""
        return self.T_world_cam[:, :3, 3]

    @property
    def path_length_m(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def subset(self, indices: np.ndarray) -> Trajectory:
        return Trajectory(self.t_s[indices], self.T_world_cam[indices], self.name)

    def within(self, t0_s: float, t1_s: float) -> Trajectory:
        """The poses stamped in [t0_s, t1_s] (1 ns of slack at both ends)."""
        inside = (self.t_s >= t0_s - 1e-9) & (self.t_s <= t1_s + 1e-9)
        return self.subset(np.flatnonzero(inside))

    def transformed(self, T_new_world: np.ndarray, scale: float = 1.0) -> Trajectory:
        """Poses ``T_new_world @ S(scale) @ T`` (positions scaled first, as evo does)."""
        T = self.T_world_cam.copy()
        T[:, :3, 3] *= scale
        return Trajectory(self.t_s, T_new_world @ T, self.name)


def poses_from_tum_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from (N, 7) ``tx ty tz qx qy qz qw`` rows."""
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, 3] = rows[:, :3]
    if len(rows):
        T[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()  # scipy: x, y, z, w
    return T


def read_tum(path: Path | str, name: str | None = None) -> Trajectory:
    """Read a TUM trajectory; lines starting with ``#`` and blank lines are skipped.

    Raises:
        TrajectoryError: missing file, a line without 8 numbers, a non-finite value, a zero
            quaternion, stamps that are not strictly increasing, or no poses at all.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise TrajectoryError(f"{path}: cannot read trajectory ({err})") from None
    stamps: list[float] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.replace(",", " ").split()
        if len(fields) != 8:
            raise TrajectoryError(
                f"{path}:{number}: expected 8 fields (timestamp tx ty tz qx qy qz qw), "
                f"got {len(fields)}"
            )
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise TrajectoryError(f"{path}:{number}: not a number in '{stripped}'") from None
        if not all(math.isfinite(v) for v in values):
            raise TrajectoryError(f"{path}:{number}: non-finite value (NaN or inf)")
        if sum(v * v for v in values[4:]) < 1e-12:
            raise TrajectoryError(f"{path}:{number}: zero quaternion")
        if stamps and values[0] <= stamps[-1]:
            what = "duplicate" if values[0] == stamps[-1] else "unsorted"
            raise TrajectoryError(
                f"{path}:{number}: {what} timestamp {values[0]!r} (previous {stamps[-1]!r} "
                f"at line {lines[-1]})"
            )
        stamps.append(values[0])
        rows.append(values[1:])
        lines.append(number)
    if not stamps:
        raise TrajectoryError(f"{path}: no poses")
    return Trajectory(np.array(stamps), poses_from_tum_rows(np.array(rows)), name or path.stem)


def write_tum(path: Path | str, trajectory: Trajectory, header: str | None = None) -> Path:
    """Write a TUM file: stamps with microsecond precision, positions and quaternions."""
    with TumWriter(path, header) as writer:
        writer.write(trajectory.t_s, trajectory.T_world_cam)
    return Path(path)


class TumWriter:
    """Appends poses to a TUM file as they come (flushed), so a long run keeps what it wrote."""

    def __init__(self, path: Path | str, header: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w")
        self._file.write(f"# {header or 'timestamp tx ty tz qx qy qz qw'}\n")
        self.count = 0

    def write(self, t_s: np.ndarray | float, T_world_cam: np.ndarray) -> None:
        """Poses (P, 4, 4) (or one (4, 4)) at stamps (P,) s."""
        T = np.asarray(T_world_cam, np.float64).reshape(-1, 4, 4)
        stamps = np.atleast_1d(np.asarray(t_s, np.float64))
        quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        for t, p, q in zip(stamps, T[:, :3, 3], quat, strict=True):
            self._file.write(
                f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )
        self.count += len(stamps)
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TumWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
