"""Smooth 6-DoF trajectories of the rig: sums of sinusoids, identity at t = 0.

``T_world_cam(t)`` is the pose of the event camera; world = the event camera at t = 0, as in M3ED.
The ``speed`` factor scales time, so the same path is travelled ``speed`` times faster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from evvo.tools.simulate.config import MotionSpec

_HARMONICS = 3


@dataclass
class SinusoidMotion:
    """Translation and rotation vector as sums of ``_HARMONICS`` sinusoids per axis."""

    amp_t: np.ndarray  # (3, K) m
    amp_r: np.ndarray  # (3, K) rad
    freq_hz: np.ndarray  # (3, K)
    phase: np.ndarray  # (2, 3, K)
    forward_mps: float
    speed: float

    @classmethod
    def random(cls, rng: np.random.Generator, spec: MotionSpec) -> SinusoidMotion:
        k = np.arange(1, _HARMONICS + 1)
        weights = 1.0 / k  # energy falls with frequency: smooth paths
        freq = spec.base_frequency_hz * k[None, :] * rng.uniform(0.8, 1.25, (3, _HARMONICS))
        amp_t = spec.translation_m * weights * rng.uniform(0.3, 1.0, (3, _HARMONICS))
        amp_r = np.deg2rad(spec.rotation_deg) * weights * rng.uniform(0.3, 1.0, (3, _HARMONICS))
        phase = rng.uniform(0, 2 * np.pi, (2, 3, _HARMONICS))
        forward = rng.uniform(0.0, 0.4) * spec.translation_m
        return cls(amp_t, amp_r, freq, phase, forward, spec.speed)

    def _curves(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.asarray(t_s, dtype=np.float64)[:, None, None] * self.speed
        arg = 2 * np.pi * self.freq_hz[None] * tau
        trans = (self.amp_t * (np.sin(arg + self.phase[0]) - np.sin(self.phase[0]))).sum(-1)
        rotvec = (self.amp_r * (np.sin(arg + self.phase[1]) - np.sin(self.phase[1]))).sum(-1)
        trans[:, 2] += self.forward_mps * tau[:, 0, 0]
        return trans, rotvec

    def poses(self, t_us: np.ndarray) -> np.ndarray:
        """(N, 4, 4) ``T_world_cam`` at times (N,) us; the identity at t = 0."""
        trans, rotvec = self._curves(np.atleast_1d(t_us) / 1e6)
        T = np.tile(np.eye(4), (len(trans), 1, 1))
        T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        T[:, :3, 3] = trans
        return T

    def pose(self, t_us: float) -> np.ndarray:
        return self.poses(np.array([t_us], dtype=np.float64))[0]

    def speeds(self, t_us: float, dt_us: float = 500.0) -> tuple[float, float]:
        """(|v| m/s, |omega| rad/s) by central differences at ``t_us``."""
        T = self.poses(np.array([t_us - dt_us, t_us + dt_us], dtype=np.float64))
        dt_s = 2 * dt_us / 1e6
        v = np.linalg.norm(T[1, :3, 3] - T[0, :3, 3]) / dt_s
        dR = T[0, :3, :3].T @ T[1, :3, :3]
        w = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()) / dt_s
        return float(v), float(w)
