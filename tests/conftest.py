"""Fixtures that write small files in the exact M3ED layout (see shared docs m3ed-format.md)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evvo.sequence.calib import CameraCalibration
from evvo.sequence.writer import M3EDWriter, write_pose_gt

EVENT_W, EVENT_H = 64, 48
FRAME_W, FRAME_H = 72, 56
FRAME_PERIOD_US = 40_000


def event_calib(width: int = EVENT_W, height: int = EVENT_H) -> CameraCalibration:
    return CameraCalibration(
        name="prophesee/left",
        intrinsics=np.array([0.8 * width, 0.8 * width, width / 2 - 0.3, height / 2 + 0.2]),
        distortion=np.array([-0.12, 0.05, 0.001, -0.0005]),
        resolution=(width, height),
        T_pl_cam=np.eye(4),
    )


def frame_calib(
    width: int = FRAME_W, height: int = FRAME_H, offset_m: tuple = (0.002, -0.07, 0.001)
) -> CameraCalibration:
    """The frame camera about 7 cm above the event camera (y points down), slightly rotated."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.6, -0.4, 0.3], degrees=True).as_matrix()
    T[:3, 3] = offset_m
    return CameraCalibration(
        name="ovc/left",
        intrinsics=np.array([0.9 * width, 0.9 * width, width / 2 + 0.4, height / 2 - 0.1]),
        distortion=np.array([-0.08, 0.03, -0.0008, 0.0004]),
        resolution=(width, height),
        T_pl_cam=T,
    )


def random_events(rng: np.random.Generator, n: int, t_end_us: int, gap: tuple | None = None):
    """(x, y, t, p) with sorted t in [0, t_end_us); ``gap`` = (a, b) us left without events."""
    t = np.sort(rng.integers(0, t_end_us, n))
    if gap is not None:
        t = t[(t < gap[0]) | (t >= gap[1])]
    k = len(t)
    return (
        rng.integers(0, EVENT_W, k).astype(np.uint16),
        rng.integers(0, EVENT_H, k).astype(np.uint16),
        t.astype(np.int64),
        rng.integers(0, 2, k).astype(np.int8),
    )


def gt_motion(t_us: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_world_cam of a known motion: constant twist from the identity at t=0."""
    t_s = np.asarray(t_us, dtype=np.float64) / 1e6
    T = np.tile(np.eye(4), (len(t_s), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(t_s, [0.1, -0.2, 0.3])).as_matrix()
    T[:, :3, 3] = np.outer(t_s, [0.5, 0.1, -0.2])
    return T


@pytest.fixture
def make_sequence(tmp_path: Path) -> Callable[..., Path]:
    """Factory: writes ``<root>/<name>/<name>_{data,pose_gt,depth_gt}.h5``; returns the data path.

    Options: num_events, duration_us, gap (a, b) without events, pose_gt, depth_gt,
    ts_dtype (int64 or float64 GT stamps), imu_gaps, seed, name, root.
    """

    def factory(
        name: str = "seq",
        root: Path | None = None,
        num_events: int = 20_000,
        duration_us: int = 400_000,
        gap: tuple | None = None,
        pose_gt: bool = True,
        depth_gt: bool = False,
        ts_dtype: type = np.int64,
        imu_gaps: bool = True,
        seed: int = 0,
    ) -> Path:
        rng = np.random.default_rng(seed)
        folder = (root or tmp_path) / name
        data_path = folder / f"{name}_data.h5"
        frame_t = np.arange(0, duration_us, FRAME_PERIOD_US, dtype=np.int64) + 1234
        with M3EDWriter(data_path, attrs={"raw_bag_name": f"{name}.bag"}) as writer:
            appender = writer.add_event_camera(event_calib())
            x, y, t, p = random_events(rng, num_events, duration_us, gap)
            for part in np.array_split(np.arange(len(t)), 3):
                appender.append(x[part], y[part], t[part], p[part])
            frames = rng.integers(0, 256, (len(frame_t), FRAME_H, FRAME_W), dtype=np.uint8)
            writer.add_frame_camera(frame_calib(), frames)
            writer.set_frame_times(frame_t)
            imu_t = np.arange(0, duration_us, 2500, dtype=np.int64)
            accel = rng.normal(0, 1, (len(imu_t), 3))
            omega = rng.normal(0, 1, (len(imu_t), 3))
            if imu_gaps:
                imu_t[5:8] = np.iinfo(np.int64).min
                accel[5:8] = np.nan
                omega[5:8] = np.nan
            writer.add_imu(imu_t, accel, omega, np.eye(4))
        gt_t = np.arange(0, duration_us, 100_000, dtype=np.int64) + 500
        if pose_gt:
            _write_gt(folder / f"{name}_pose_gt.h5", gt_t, ts_dtype, None)
        if depth_gt:
            depth = np.full((len(gt_t), EVENT_H, EVENT_W), np.inf, np.float32)
            depth[:, 10:20, 10:30] = 3.5
            _write_gt(folder / f"{name}_depth_gt.h5", gt_t, ts_dtype, depth)
        return data_path

    return factory


def _write_gt(path: Path, gt_t: np.ndarray, ts_dtype: type, depth: np.ndarray | None) -> None:
    write_pose_gt(path, gt_t, gt_motion(gt_t - gt_t[0]), depth=depth)
    if ts_dtype is not np.int64:
        with h5py.File(path, "a") as f:
            del f["ts"]
            f.create_dataset("ts", data=gt_t.astype(ts_dtype))


@pytest.fixture
def edit_h5() -> Callable[[Path, Callable[[h5py.File], None]], None]:
    """Apply ``fn(file)`` to an HDF5 file opened for writing (to break fixtures on purpose)."""

    def edit(path: Path, fn: Callable[[h5py.File], None]) -> None:
        with h5py.File(path, "a") as f:
            fn(f)

    return edit


@pytest.fixture
def known_motion() -> Callable[[np.ndarray], np.ndarray]:
    """The motion written by ``make_sequence``'s GT, relative to the first GT stamp."""
    return gt_motion


@pytest.fixture
def rig() -> tuple[CameraCalibration, CameraCalibration]:
    """(event camera, frame camera) of the fixtures: frame camera 7 cm above, slightly rotated."""
    return event_calib(), frame_calib()
