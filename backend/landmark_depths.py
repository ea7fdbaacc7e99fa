"""Where a new landmark's position comes from: a track's depth, a depth from the track's own
motion, and the check of a depth against the last keyframe's view.

A depth (from the disparity module, along the observing camera's z) becomes a point in the body
frame with a range and its sigma (:func:`body_points`). A track without one can be triangulated
from the last keyframe's view and the current one (:func:`triangulated`). A would-be landmark
that the last keyframe saw must reproject near the pixel its track was at there
(:func:`agrees_with_view`): a match on the other side of a depth edge moves the point along the
keyframe's ray. Which tracks get a landmark, and their ids, stay with
:class:`~evvo.backend.odometry.Odometry`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evvo.backend.geometry import (
    pixel_rays,
    reprojection_error_px,
    transform_points,
    triangulate_midpoint,
)
from evvo.backend.keyframes import KeyframeRef
from evvo.backend.smoother import PinholeCamera
from evvo.config import BackendConfig

# depth_fn(mask) -> (depth_m, sigma_m), each (mask.sum(),), along the observing camera's z;
# NaN where there is no valid depth
DepthFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def valid_depths(depth_fn: DepthFn, mask: np.ndarray):
    """(indices into mask's steps (M,), depth (M,), sigma (M,)) of the features ``mask`` selects
    that have a usable depth (finite and positive, with a positive sigma)."""
    z, sigma = depth_fn(mask)
    valid = np.isfinite(z) & (z > 0) & np.isfinite(sigma) & (sigma > 0)
    return np.flatnonzero(mask)[valid], z[valid], sigma[valid]


@dataclass(frozen=True)
class KeyframeView:
    """The last keyframe's view of some tracks: its camera and ``T_world_cam`` (4, 4), the
    pixels (K, 2) where it saw them, and their indices (K,) in the queried track ids."""

    camera: str
    T_world_cam: np.ndarray
    uv_px: np.ndarray
    seen: np.ndarray


def keyframe_view(
    ref: KeyframeRef | None,
    T_world_body: np.ndarray | None,
    cameras: dict[str, PinholeCamera],
    track_ids: np.ndarray,
) -> KeyframeView | None:
    """How the keyframe ``ref`` at pose ``T_world_body`` (4, 4) saw the tracks ``track_ids``
    (M,) among its own; None without a keyframe or its pose (left the window)."""
    if ref is None or T_world_body is None:
        return None
    _, i_ref, seen = np.intersect1d(ref.track_ids, track_ids, return_indices=True)
    T_world_cam = T_world_body @ cameras[ref.camera].T_body_cam
    return KeyframeView(ref.camera, T_world_cam, ref.uv_px[i_ref], seen)


def body_points(
    camera: PinholeCamera,
    uv_px: np.ndarray,
    z: np.ndarray,
    sigma: np.ndarray,
    max_range_sigma_fraction: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (M, 3) in the body frame of pixels (M, 2) of ``camera`` at depths ``z`` (M,) along
    its axis, with their range from the body origin (M,) and its sigma (M,), m; the sigma at
    most ``max_range_sigma_fraction`` of the range (None: no cap)."""
    rays = pixel_rays(camera.K, uv_px)
    p_body = transform_points(camera.T_body_cam, rays * z[:, None])
    range_m = np.linalg.norm(p_body, axis=1)
    range_sigma = sigma * range_m / z
    if max_range_sigma_fraction is not None:
        range_sigma = np.minimum(range_sigma, max_range_sigma_fraction * range_m)
    return p_body, range_m, range_sigma


def triangulated(
    view: KeyframeView | None,
    cameras: dict[str, PinholeCamera],
    camera: str,
    uv_px: np.ndarray,
    T_world_body: np.ndarray,
    config: BackendConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indices (K,) into the queried tracks, depth along ``camera``'s z (K,), its sigma (K,))
    of the tracks the last keyframe saw in the same camera, triangulated from that view and
    their pixels ``uv_px`` (M, 2, the queried tracks) at ``T_world_body``: a depth from the
    track's own motion. Kept where the relative sigma is at most
    ``config.triangulate_max_rel_sigma`` (None: none kept) and both views reproject within
    ``config.max_reprojection_px``; none across the rig (a disparity: the depth source's job)."""
    none = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    limit = config.triangulate_max_rel_sigma
    if limit is None or view is None or view.camera != camera or not len(view.seen):
        return none
    cam_a, cam_b = cameras[view.camera], cameras[camera]
    T_a, T_b = view.T_world_cam, T_world_body @ cam_b.T_body_cam
    uv_a, uv_b = view.uv_px, uv_px[view.seen]
    p_world, z, across = triangulate_midpoint(cam_a.K, T_a, uv_a, cam_b.K, T_b, uv_b)
    good = np.isfinite(z) & (across > 0)
    for K, T, uv in ((cam_a.K, T_a, uv_a), (cam_b.K, T_b, uv_b)):
        good &= reprojection_error_px(K, T, p_world, uv) <= config.max_reprojection_px
    # sigma_range / range = range * sigma_angle / baseline, the angle from both views' pixels
    sigma_angle = np.sqrt(2.0) * config.pixel_sigma_px / cam_b.K[0, 0]
    range_b = np.linalg.norm(p_world - T_b[:3, 3], axis=1)
    rel = range_b * sigma_angle / np.where(across > 0, across, np.inf)
    good &= rel <= limit
    return view.seen[good], z[good], rel[good] * z[good]


def agrees_with_view(
    view: KeyframeView | None,
    cameras: dict[str, PinholeCamera],
    p_world: np.ndarray,
    limit_px: float,
) -> np.ndarray:
    """(M,) bool: the would-be landmarks ``p_world`` (M, 3) that reproject within ``limit_px``
    where the last keyframe (``view``) saw their track. Tracks it did not see, and far points
    with no parallax, pass."""
    agree = np.ones(len(p_world), bool)
    if view is None:
        return agree
    K = cameras[view.camera].K
    err_px = reprojection_error_px(K, view.T_world_cam, p_world[view.seen], view.uv_px)
    agree[view.seen] = err_px <= limit_px
    return agree
