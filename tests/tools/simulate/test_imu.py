import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evvo.sequence.m3ed import Sequence
from evvo.tools.simulate.imu import GRAVITY_WORLD, IMU_RATE_HZ, imu_samples
from evvo.tools.simulate.motion import SinusoidMotion


def _swing_and_turn(t_us: np.ndarray, amp_m=0.2, freq_hz=1.5, rate_radps=0.8) -> np.ndarray:
    """T_world_cam: x = amp sin(2 pi f t), a steady turn about the camera's y axis."""
    t = np.asarray(t_us, np.float64) / 1e6
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(rate_radps * t, [0.0, 1.0, 0.0])).as_matrix()
    T[:, 0, 3] = amp_m * np.sin(2 * np.pi * freq_hz * t)
    return T


def test_known_motion_gives_its_rate_and_specific_force():
    t_us, accel, omega = imu_samples(_swing_and_turn, np.eye(4), 1_000_000)
    assert len(t_us) == 401 and np.all(np.diff(t_us) == 2500)  # 400 Hz over [0, 1 s]
    np.testing.assert_allclose(omega, np.tile([0.0, 0.8, 0.0], (len(t_us), 1)), atol=1e-6)
    t = t_us / 1e6
    a_world = np.zeros((len(t), 3))
    a_world[:, 0] = -0.2 * (2 * np.pi * 1.5) ** 2 * np.sin(2 * np.pi * 1.5 * t)
    R = _swing_and_turn(t_us)[:, :3, :3]
    expected = np.einsum("nji,nj->ni", R, a_world - GRAVITY_WORLD)
    np.testing.assert_allclose(accel, expected, atol=1e-3)


def test_integrated_rate_follows_a_random_motion_in_a_rotated_imu_frame():
    from evvo.tools.simulate.config import build_config

    motion = SinusoidMotion.random(np.random.default_rng(4), build_config("demo").motion)
    T_pl_imu = np.eye(4)
    T_pl_imu[:3, :3] = Rotation.from_euler("xyz", [90, 0, -90], degrees=True).as_matrix()
    T_pl_imu[:3, 3] = [0.01, -0.07, 0.0]
    _, accel, omega = imu_samples(motion.poses, T_pl_imu, 2_000_000)
    R = np.eye(3)
    dt_s = 1.0 / IMU_RATE_HZ
    for w0, w1 in itertools.pairwise(omega):  # midpoint rule
        R = R @ Rotation.from_rotvec(0.5 * (w0 + w1) * dt_s).as_matrix()
    T_world_imu = motion.poses(np.array([0.0, 2e6])) @ T_pl_imu
    truth = T_world_imu[0, :3, :3].T @ T_world_imu[1, :3, :3]
    err_deg = np.rad2deg(np.linalg.norm(Rotation.from_matrix(R.T @ truth).as_rotvec()))
    assert err_deg < 0.05
    # the specific force is about gravity's size for this gentle motion, never zero
    assert np.all(np.abs(np.linalg.norm(accel, axis=1) - 9.81) < 5.0)


def test_a_simulated_sequence_carries_the_imu_of_its_frame_camera(tiny_clean):
    cfg, result, _ = tiny_clean
    with Sequence.open(result.data_path) as seq:
        imu = seq.imu()
        assert imu is not None
        np.testing.assert_allclose(seq.transform("ovc/imu", "ovc/left"), np.eye(4), atol=1e-12)
    assert imu.t_us[0] == 0 and imu.t_us[-1] == round(cfg.duration_s * 1e6)
    assert np.median(np.diff(imu.t_us)) == pytest.approx(1e6 / IMU_RATE_HZ)
    assert np.all(np.isfinite(imu.accel_mps2)) and np.all(np.isfinite(imu.omega_radps))
