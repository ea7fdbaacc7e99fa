"""Ground-truth feature tracks (``<name>_tracks_gt.h5``): Harris corners detected in frames, their
exact 3D points, and where they are over time in both cameras (layout: docs/tracks-gt-format.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
from evvo.tools.simulate.render import Renderer

from evvo.sequence.calib import CameraCalibration, invert_se3
from evvo.sequence.rectify import StereoRectification

TRACKS_VERSION = "evvo-tracks-1.0"
_VISIBLE_TOL = 1e-3


def detect_corners(image: np.ndarray, max_corners: int, min_distance_px: float) -> np.ndarray:
    """(N, 2) float64 sub-pixel Harris corners of a uint8 (H, W) image."""
    corners = cv2.goodFeaturesToTrack(
        image,
        maxCorners=max_corners,
        qualityLevel=0.02,
        minDistance=min_distance_px,
        blockSize=5,
        useHarrisDetector=True,
        k=0.04,
    )
    if corners is None:
        return np.zeros((0, 2))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01)
    refined = cv2.cornerSubPix(image, corners.astype(np.float32), (3, 3), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


@dataclass
class CameraTrack:
    """Positions of K points at S times in one camera (raw grid)."""

    uv: np.ndarray  # (K, S, 2) float32 px, NaN behind the camera
    visible: np.ndarray  # (K, S) bool: in front, inside the image, not occluded
    depth_m: np.ndarray  # (K, S) float32 z in this camera


def observe(
    renderer: Renderer, p_world: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project (K, 3) points into the camera at one pose: uv (K, 2), visible (K,), z (K,)."""
    calib = renderer.calib
    T_cam_world = invert_se3(T_world_cam)
    p_cam = p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p_cam[:, 2]
    front = z > 0.05
    uv = np.full((len(p_world), 2), np.nan)
    visible = np.zeros(len(p_world), bool)
    if front.any():
        uv[front] = calib.project(p_cam[front])
        inside = front.copy()
        inside[front] = (
            (uv[front, 0] >= 0)
            & (uv[front, 0] <= calib.width - 1)
            & (uv[front, 1] >= 0)
            & (uv[front, 1] <= calib.height - 1)
        )
        if inside.any():
            rays = (p_cam[inside] / z[inside, None]).astype(np.float32)
            hits = renderer.intersect(T_world_cam, rays)
            unoccluded = hits.z_m >= z[inside] * (1 - _VISIBLE_TOL) - _VISIBLE_TOL
            visible[np.flatnonzero(inside)[unoccluded]] = True
    return uv, visible, z


def track_over_time(renderer: Renderer, p_world: np.ndarray, poses: np.ndarray) -> CameraTrack:
    """Observe (K, 3) points from (S, 4, 4) camera poses."""
    k, s = len(p_world), len(poses)
    uv = np.full((k, s, 2), np.nan, np.float32)
    visible = np.zeros((k, s), bool)
    depth = np.zeros((k, s), np.float32)
    for j, T in enumerate(poses):
        uv[:, j], visible[:, j], depth[:, j] = observe(renderer, p_world, T)
    return CameraTrack(uv, visible, depth)


def backproject(
    renderer: Renderer, uv: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of raw pixels (N, 2) through the rendered surfaces, and a hit mask."""
    xy = renderer.calib.unproject(uv)
    rays = np.column_stack([xy, np.ones(len(xy))]).astype(np.float32)
    hits = renderer.intersect(T_world_cam, rays)
    ok = np.isfinite(hits.z_m)
    p_cam = rays.astype(np.float64) * hits.z_m[:, None].astype(np.float64)
    p_world = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return p_world, ok


def write_tracks(
    path: Path,
    t_us: np.ndarray,
    start: dict[str, np.ndarray],
    p_world: np.ndarray,
    cameras: dict[str, tuple[CameraCalibration, CameraTrack]],
    rect: StereoRectification | None,
    rig: str,
) -> None:
    """Write ``_tracks_gt.h5``; with a rectification also rectified positions and disparity."""
    event_track = cameras["prophesee/left"][1]
    t_end = _track_end(t_us, start["t_start_us"], event_track.visible)
    with h5py.File(path, "w") as f:
        f.attrs.update(
            version=TRACKS_VERSION,
            rig=rig,
            event_camera="prophesee/left",
            frame_camera="ovc/left",
            disparity_axis="" if rect is None else rect.axis.name,
            baseline_m=0.0 if rect is None else rect.baseline_m,
        )
        f.create_dataset("t_us", data=t_us.astype(np.int64))
        g = f.create_group("tracks")
        g.create_dataset("id", data=np.arange(len(p_world), dtype=np.int64))
        g.create_dataset("t_start_us", data=start["t_start_us"].astype(np.int64))
        g.create_dataset("frame_index", data=start["frame_index"].astype(np.int64))
        g.create_dataset("t_end_us", data=t_end)
        g.create_dataset("p_world", data=p_world)
        rectified = {}
        for name, (_, track) in cameras.items():
            cg = f.create_group(name)
            cg.create_dataset("uv", data=track.uv, compression="lzf")
            cg.create_dataset("visible", data=track.visible, compression="lzf")
            cg.create_dataset("depth_m", data=track.depth_m, compression="lzf")
            if rect is not None:
                cam = rect.event if name == "prophesee/left" else rect.frame
                flat = track.uv.reshape(-1, 2)
                ok = np.all(np.isfinite(flat), axis=1)
                out = np.full(flat.shape, np.nan, np.float32)
                out[ok] = cam.rectify_points(flat[ok])
                rectified[name] = out.reshape(track.uv.shape)
                cg.create_dataset("uv_rect", data=rectified[name], compression="lzf")
        if rect is not None:
            disp = rect.disparity(
                rectified["prophesee/left"].reshape(-1, 2), rectified["ovc/left"].reshape(-1, 2)
            ).reshape(event_track.visible.shape)
            f.create_dataset("disparity_px", data=disp.astype(np.float32), compression="lzf")


def _track_end(t_us: np.ndarray, t_start_us: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """First sample time after the start where the point is not visible (end: last + 1)."""
    after = t_us[None, :] >= t_start_us[:, None]
    lost = after & ~visible
    first_lost = np.where(lost.any(axis=1), lost.argmax(axis=1), -1)
    end = np.where(first_lost >= 0, t_us[np.maximum(first_lost, 0)], t_us[-1] + 1)
    return end.astype(np.int64)
