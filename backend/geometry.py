"""SE(3) helpers shared by PnP, the smoother and the pipeline.

Poses are (4, 4) float64 matrices ``T_a_b`` (points from frame b into frame a).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from evvo.sequence.calib import invert_se3


def to_pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def from_pose3(pose: gtsam.Pose3) -> np.ndarray:
    return np.asarray(pose.matrix(), dtype=np.float64)


def se3_log(T: np.ndarray) -> np.ndarray:
    """(6,) twist (rotation vector, translation) of a relative motion, a small-motion log."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    T[:3, 3] = xi[3:]
    return T


def extrapolate(
    T_world_a: np.ndarray, t_a_us: int, T_world_b: np.ndarray, t_b_us: int, t_us: int
) -> np.ndarray:
    """Constant-velocity prediction of the pose at ``t_us`` from poses at ``t_a`` < ``t_b``."""
    if t_b_us <= t_a_us:
        return T_world_b.copy()
    ratio = (t_us - t_b_us) / (t_b_us - t_a_us)
    delta = se3_log(invert_se3(T_world_a) @ T_world_b)  # motion a -> b in frame a
    return T_world_b @ se3_exp(delta * ratio)


def blend(T_world_a: np.ndarray, T_world_b: np.ndarray, fraction: float) -> np.ndarray:
    """The pose ``fraction`` of the way from ``T_world_a`` (0) to ``T_world_b`` (1)."""
    return T_world_a @ se3_exp(fraction * se3_log(invert_se3(T_world_a) @ T_world_b))


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """(N, 3) points from frame b into frame a."""
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def project_pinhole(K: np.ndarray, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera points: (N, 2) pixels and (N,) z > 0 flags."""
    z = p_cam[:, 2]
    in_front = z > 1e-6
    zs = np.where(in_front, z, 1.0)
    uv = np.stack([K[0, 0] * p_cam[:, 0] / zs + K[0, 2], K[1, 1] * p_cam[:, 1] / zs + K[1, 2]], 1)
    return uv, in_front


def project_world(
    K: np.ndarray, T_world_cam: np.ndarray, p_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) projected into a camera at ``T_world_cam``: (N, 2) pixels and (N,)
    in-front flags."""
    return project_pinhole(K, transform_points(invert_se3(T_world_cam), p_world))


def pixel_rays(K: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """(N, 3) camera rays with z = 1 through undistorted pixels (N, 2)."""
    x = (uv_px[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv_px[:, 1] - K[1, 2]) / K[1, 1]
    return np.column_stack([x, y, np.ones(len(uv_px))])


def reprojection_error_px(
    K: np.ndarray, T_world_cam: np.ndarray, p_world: np.ndarray, uv_px: np.ndarray
) -> np.ndarray:
    """(N,) pixel distance between world points (N, 3) projected into a camera and the pixels
    (N, 2) it saw them at; inf for points behind the camera."""
    uv, in_front = project_world(K, T_world_cam, p_world)
    return np.where(in_front, np.linalg.norm(uv - uv_px, axis=1), np.inf)


def pose_is_sane(T: np.ndarray, max_translation_m: float = 1e4) -> bool:
    """Finite, rigid and not absurdly far: guards against exploding estimates."""
    if not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R @ R.T, np.eye(3), atol=1e-5)
        and abs(np.linalg.det(R) - 1) < 1e-5
        and np.linalg.norm(T[:3, 3]) < max_translation_m
    )


def inverse_range_error(
    T_world_body: gtsam.Pose3, p_world: np.ndarray, inverse_range_m: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """``1 / |p - t| - inverse_range_m`` for the body origin ``t``, with its Jacobians (1, 6)
    in gtsam's Pose3 tangent (rotation, then translation in the body frame: ``t + R dv``) and
    (1, 3) in the point."""
    R = T_world_body.rotation().matrix()
    delta = np.asarray(p_world, np.float64) - T_world_body.translation()
    r = float(np.linalg.norm(delta))
    d_dr = -1.0 / (r * r)
    H_pose = np.zeros((1, 6))
    H_pose[0, 3:] = d_dr * (-(delta @ R) / r)
    H_point = (d_dr * delta / r).reshape(1, 3)
    return 1.0 / r - inverse_range_m, H_pose, H_point


def triangulate_midpoint(
    K_a: np.ndarray,
    T_world_cam_a: np.ndarray,
    uv_a: np.ndarray,
    K_b: np.ndarray,
    T_world_cam_b: np.ndarray,
    uv_b: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-view triangulation of pixels (N, 2) seen by cameras a and b (midpoint of the closest
    points of the two rays): world points (N, 3), depth along b's z (N,) (NaN where the rays
    are parallel or the point is behind either camera) and the baseline across b's ray (N,) m,
    which sets the depth's precision: sigma_range = range^2 * sigma_angle / baseline.
    """

    d_a = pixel_rays(K_a, uv_a) @ T_world_cam_a[:3, :3].T  # world directions, z = 1 in the camera
    d_b = pixel_rays(K_b, uv_b) @ T_world_cam_b[:3, :3].T
    w = T_world_cam_a[:3, 3] - T_world_cam_b[:3, 3]
    a, b, c = (d_a * d_a).sum(1), (d_a * d_b).sum(1), (d_b * d_b).sum(1)
    d, e = d_a @ w, d_b @ w
    denom = a * c - b * b
    ok = denom > 1e-12 * a * c
    denom = np.where(ok, denom, 1.0)
    s = (b * e - c * d) / denom  # depth along a's z
    t = (a * e - b * d) / denom  # depth along b's z
    p_world = 0.5 * (
        T_world_cam_a[:3, 3] + s[:, None] * d_a + T_world_cam_b[:3, 3] + t[:, None] * d_b
    )
    depth_b = np.where(ok & (s > 0) & (t > 0), t, np.nan)
    r = d_b / np.linalg.norm(d_b, axis=1, keepdims=True)
    baseline_across = np.linalg.norm(w - (r @ w)[:, None] * r, axis=1)
    return p_world, depth_b, baseline_across
