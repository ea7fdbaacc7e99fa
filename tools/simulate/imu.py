"""The rig's IMU (``/ovc/imu``, as M3ED's OVC unit records it) from the simulated motion.

Noise-free samples at 400 Hz: the angular velocity and the specific force (acceleration
minus gravity) of the IMU, both in the IMU's frame, by central differences of the analytic
motion. The world is the first event-camera frame, whose +y points down (the scene's ground
plane lies level below the rig), so gravity is ``GRAVITY_WORLD``; a rig at rest measures
``-GRAVITY_WORLD`` rotated into its frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

IMU_RATE_HZ = 400.0
GRAVITY_WORLD = np.array([0.0, 9.81, 0.0])  # m/s^2, +y down in the first camera frame
_STEP_US = 500.0  # central-difference half step


def imu_samples(
    poses_fn, T_pl_imu: np.ndarray, duration_us: int, rate_hz: float = IMU_RATE_HZ
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_us (K,) int64, accel (K, 3) m/s^2, omega (K, 3) rad/s) of an IMU whose points map
    into the left event camera by ``T_pl_imu`` (4, 4), on a ``rate_hz`` grid over
    ``[0, duration_us]``; ``poses_fn(t_us (N,)) -> (N, 4, 4) T_world_eventcam``."""
    t_us = np.arange(0, duration_us + 1, 1e6 / rate_hz).round().astype(np.int64)
    h = _STEP_US
    stamps = np.concatenate([t_us - h, t_us, t_us + h]).astype(np.float64)
    T = poses_fn(stamps) @ T_pl_imu  # T_world_imu
    before, now, after = np.split(T, 3)
    h_s = h / 1e6
    accel_world = (after[:, :3, 3] - 2 * now[:, :3, 3] + before[:, :3, 3]) / h_s**2
    R = now[:, :3, :3]
    accel = np.einsum("nji,nj->ni", R, accel_world - GRAVITY_WORLD)  # R^T (a - g)
    dR = np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3])  # R(t-h)^T R(t+h)
    omega = Rotation.from_matrix(dR).as_rotvec() / (2 * h_s)
    return t_us, accel, omega
