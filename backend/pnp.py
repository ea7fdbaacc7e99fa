"""Camera pose from 2D-3D correspondences: OpenCV RANSAC PnP, then Levenberg-Marquardt refinement.

Observations are undistorted pixels of a pinhole camera ``K`` (see
:func:`evvo.sequence.calib.undistort_points`); the camera sits at ``T_body_cam`` on the rig
body (the left event camera), so the result is the body's pose ``T_world_body``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evvo.backend.geometry import pose_is_sane, project_pinhole, transform_points
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3


@dataclass(frozen=True)
class PnPResult:
    """``T_world_body`` (4, 4) when ``ok``; ``inliers`` (N,) bool; ``reason`` when not ok."""

    ok: bool
    T_world_body: np.ndarray | None
    inliers: np.ndarray
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def solve_pnp(
    points_world: np.ndarray,
    uv_px: np.ndarray,
    K: np.ndarray,
    T_body_cam: np.ndarray,
    config: BackendConfig,
    guess_T_world_body: np.ndarray | None = None,
) -> PnPResult:
    """Pose of the body from (N, 3) world points seen at (N, 2) undistorted pixels."""
    n = len(points_world)
    none = np.zeros(n, bool)
    if n < max(config.pnp_min_inliers, 4):
        return PnPResult(False, None, none, f"{n} correspondences (< {config.pnp_min_inliers})")
    obj = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    use_guess = guess_T_world_body is not None
    rvec = np.zeros((3, 1))
    tvec = np.zeros((3, 1))
    if use_guess:
        T_cam_world = invert_se3(guess_T_world_body @ T_body_cam)
        rvec = cv2.Rodrigues(T_cam_world[:3, :3])[0]
        tvec = T_cam_world[:3, 3:].copy()
    try:
        found, rvec, tvec, idx = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            rvec,
            tvec,
            useExtrinsicGuess=use_guess,
            iterationsCount=config.pnp_iterations,
            reprojectionError=config.pnp_reprojection_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE if use_guess else cv2.SOLVEPNP_EPNP,
        )
    except cv2.error as err:
        return PnPResult(False, None, none, f"solvePnPRansac failed: {err.msg.strip()}")
    if not found or idx is None or len(idx) < config.pnp_min_inliers:
        count = 0 if idx is None else len(idx)
        return PnPResult(False, None, none, f"{count} PnP inliers (< {config.pnp_min_inliers})")
    inl = idx.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    T_cam_world = np.eye(4)
    T_cam_world[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_world[:3, 3] = tvec.ravel()
    # inliers again after refinement, over all correspondences
    uv, front = project_pinhole(K, transform_points(T_cam_world, points_world))
    err = np.linalg.norm(uv - uv_px, axis=1)
    inliers = front & (err < config.pnp_reprojection_px)
    if inliers.sum() < config.pnp_min_inliers:
        return PnPResult(False, None, none, f"{inliers.sum()} inliers after refinement")
    T_world_body = invert_se3(T_cam_world) @ invert_se3(T_body_cam)
    if not pose_is_sane(T_world_body):
        return PnPResult(False, None, none, "PnP pose not finite or not rigid")
    return PnPResult(True, T_world_body, inliers)
