"""Camera pose from 2D-3D correspondences: OpenCV RANSAC PnP, then Levenberg-Marquardt refinement;
:func:`fuse_with_prior` combines such a pose with a pose prior (the motion prediction).

Observations are undistorted pixels of a pinhole camera ``K`` (see
:func:`evvo.sequence.calib.undistort_points`); the camera sits at ``T_body_cam`` on the rig
body (the left event camera), so the result is the body's pose ``T_world_body``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evvo.backend.geometry import (
    pose_is_sane,
    project_pinhole,
    se3_exp,
    se3_log,
    transform_points,
)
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


def fuse_with_prior(
    T_world_body: np.ndarray,
    T_prior: np.ndarray,
    points_world: np.ndarray,
    uv_px: np.ndarray,
    K: np.ndarray,
    T_body_cam: np.ndarray,
    *,
    pixel_sigma_px: float,
    prior_sigma_rad: float,
    prior_sigma_m: float,
    iterations: int = 2,
) -> np.ndarray:
    """The body pose (4, 4) that best explains both the observations and a pose prior.

    Minimises the reprojection errors of world points (N, 3) seen at undistorted pixels (N, 2)
    (each with sigma ``pixel_sigma_px``) plus a Gaussian prior centred on ``T_prior`` (isotropic
    sigmas, rotation in rad and translation in m, in the body frame), by Gauss-Newton from
    ``T_world_body`` (a PnP pose) in the chart ``T @ se3_exp(xi)`` with the analytic Jacobian
    (:func:`projection_jacobian`); points behind the camera are left out. With few or noisy
    observations the result moves towards the prior, with many precise ones it stays at PnP.
    """
    T = np.asarray(T_world_body, np.float64)
    if not len(points_world):
        return np.asarray(T_prior, np.float64).copy()
    H_prior = np.diag([prior_sigma_rad**-2] * 3 + [prior_sigma_m**-2] * 3)
    for _ in range(iterations):
        uv, front, J = projection_jacobian(T, T_body_cam, K, points_world)
        J = J[front].reshape(-1, 6)
        residual = (uv - uv_px)[front].ravel()
        H = J.T @ J / pixel_sigma_px**2 + H_prior
        g = -J.T @ residual / pixel_sigma_px**2 + H_prior @ se3_log(invert_se3(T) @ T_prior)
        T = T @ se3_exp(np.linalg.solve(H, g))
    return T


def projection_jacobian(
    T_world_body: np.ndarray, T_body_cam: np.ndarray, K: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) projected into the camera at ``T_world_body @ T_body_cam``: pixels
    (N, 2), in-front flags (N,), and the Jacobian (N, 2, 6) of the pixels with respect to
    ``xi`` = (rotation rad, translation m) of the body pose ``T_world_body @ se3_exp(xi)`` at
    ``xi`` = 0 (rows of points behind the camera are not meaningful)."""
    T_body_world = invert_se3(T_world_body)
    T_cam_body = invert_se3(T_body_cam)
    p_body = transform_points(T_body_world, points_world)
    p_cam = transform_points(T_cam_body, p_body)
    uv, front = project_pinhole(K, p_cam)
    x, y = p_cam[:, 0], p_cam[:, 1]
    z = np.where(front, p_cam[:, 2], 1.0)
    n = len(p_cam)
    d_uv_d_cam = np.zeros((n, 2, 3))
    d_uv_d_cam[:, 0, 0] = K[0, 0] / z
    d_uv_d_cam[:, 0, 2] = -K[0, 0] * x / z**2
    d_uv_d_cam[:, 1, 1] = K[1, 1] / z
    d_uv_d_cam[:, 1, 2] = -K[1, 1] * y / z**2
    # p_body = exp(-[w]) R0^T (p_world - t0 - R0 v): d/dw = [p_body]_x, d/dv = -I
    d_body_d_xi = np.zeros((n, 3, 6))
    px, py, pz = p_body.T
    d_body_d_xi[:, 0, 1], d_body_d_xi[:, 0, 2] = -pz, py
    d_body_d_xi[:, 1, 0], d_body_d_xi[:, 1, 2] = pz, -px
    d_body_d_xi[:, 2, 0], d_body_d_xi[:, 2, 1] = -py, px
    d_body_d_xi[:, :, 3:] = -np.eye(3)
    return uv, front, d_uv_d_cam @ T_cam_body[:3, :3] @ d_body_d_xi
