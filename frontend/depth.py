"""Depth for new landmarks: where each feature's 3D point starts.

``gt`` depth on simulated sequences comes with the GT tracks; for other trackers (and on real
M3ED files, whose depth GT is lidar) it is looked up in the event camera's GT depth maps: the
feature's ray in its camera is sampled at candidate depths, moved with the GT poses into the
event camera at the depth map's time, and the first depth where the ray meets the mapped surface
is interpolated between the bracketing candidates; it must lie on the mapped surface (not on a
jump at an occluding edge), else NaN. The learned
and classical disparity modules give depth as ``f * baseline / disparity``.
"""

from __future__ import annotations

import numpy as np

from evvo.backend.geometry import transform_points
from evvo.config import DisparityMethod, EvvoConfig
from evvo.errors import ConfigError, GroundTruthError
from evvo.frontend.track_sources import TrackStep
from evvo.sequence.calib import invert_se3
from evvo.sequence.m3ed import Sequence

CANDIDATES_M = np.geomspace(0.2, 200.0, 160)
SURFACE_TOLERANCE = 0.02  # relative: a crossing off the surface is a depth edge


class GTDepth:
    """GT depth per feature: from the GT tracks when given, else from the GT depth maps."""

    def __init__(self, seq: Sequence, config: EvvoConfig):
        self.seq = seq
        self.relative_sigma = config.disparity.gt_relative_sigma
        self.event_camera = config.data.event_camera
        self._depth = seq.depth_gt
        self._poses = seq.pose_gt
        self._cache: tuple[int, np.ndarray] | None = None

    def __call__(self, step: TrackStep, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m, sigma_m) of the features ``mask`` selects, along the camera's z."""
        if step.depth_m is not None:
            z = step.depth_m[mask].astype(np.float64)
        else:
            z = self.from_maps(step.camera, step.uv_px[mask], step.t_us)
        return z, self.relative_sigma * z

    def from_maps(self, camera: str, uv_px: np.ndarray, t_us: int) -> np.ndarray:
        """(N,) depth along ``camera``'s z of raw pixels (N, 2) at ``t_us``; NaN if not found."""
        if self._depth is None or self._poses is None:
            raise GroundTruthError(
                f"{self.seq.name}: --disparity gt needs {self.seq.paths.depth_gt.name}"
            )
        if len(uv_px) == 0:
            return np.zeros(0)
        ev = self.seq.calibration(self.event_camera)
        cam = self.seq.calibration(camera)
        k = self._depth.index_nearest(t_us)
        t_map = int(self._depth.t_us[k])
        if not (self._poses.covers(np.array([t_us, t_map])).all()):
            return np.full(len(uv_px), np.nan)
        if self._cache is None or self._cache[0] != k:
            self._cache = (k, self._depth[k])
        depth_map = self._cache[1]
        T_world_ev_t, T_world_ev_map = self._poses.interpolate(np.array([t_us, t_map]))
        T_ev_cam = self.seq.transform(self.event_camera, camera)
        T_map_cam = invert_se3(T_world_ev_map) @ T_world_ev_t @ T_ev_cam
        rays = np.column_stack([cam.unproject(uv_px), np.ones(len(uv_px))])  # (N, 3), z = 1
        n, m = len(rays), len(CANDIDATES_M)
        p_cam = rays[:, None, :] * CANDIDATES_M[None, :, None]  # (N, M, 3)
        p_map = transform_points(T_map_cam, p_cam.reshape(-1, 3))
        uv_map = ev.project(p_map).reshape(n, m, 2)
        z_map = p_map[:, 2].reshape(n, m)
        surface = _lookup(depth_map, uv_map, z_map)
        # in front of the surface the residual is > 0; its first sign change is the visible one
        residual = surface - z_map
        crossing = (residual[:, :-1] > 0) & (residual[:, 1:] <= 0)
        has = crossing.any(axis=1)
        j = np.argmax(crossing, axis=1)
        rows = np.arange(n)
        r0, r1 = residual[rows, j], residual[rows, j + 1]
        z0, z1 = CANDIDATES_M[j], CANDIDATES_M[j + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            z = z0 + (z1 - z0) * r0 / (r0 - r1)
        # the crossing must lie on the surface, not on a jump between two surfaces
        p_check = transform_points(T_map_cam, rays * z[:, None])
        check = _lookup(depth_map, ev.project(p_check), p_check[:, 2])
        consistent = np.abs(check - p_check[:, 2]) <= SURFACE_TOLERANCE * p_check[:, 2]
        return np.where(has & consistent, z, np.nan)


def _lookup(depth_map: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Depth map values at the nearest pixels of ``uv`` (..., 2); NaN outside or behind."""
    col = np.round(uv[..., 0])
    row = np.round(uv[..., 1])
    h, w = depth_map.shape
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (z > 0)
    out = np.full(z.shape, np.nan)
    out[inside] = depth_map[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    out[~np.isfinite(out)] = np.nan  # inf: no data
    return out


def depth_source(seq: Sequence, config: EvvoConfig):
    """The callable ``(step, mask) -> (depth_m, sigma_m)`` for ``disparity.method``."""
    _require_available(config.disparity.method)
    return GTDepth(seq, config)


def disparity_source(seq: Sequence, config: EvvoConfig, rect):
    """The callable ``(which, uv_rect, t_us) -> disparity_px`` the side-by-side tracker uses."""
    _require_available(config.disparity.method)
    depth = GTDepth(seq, config)
    return GTDisparity(depth, rect, config.data.event_camera, config.data.frame_camera).at


def _require_available(method: DisparityMethod) -> None:
    if method != DisparityMethod.gt:
        raise ConfigError(
            f"--disparity {method.value} is not available yet (the disparity module is still "
            "to land); use --disparity gt"
        )


class GTDisparity:
    """GT disparity (px) of rectified positions in either camera of the pair, from the GT
    depth maps: ``d = f * baseline / Z`` with Z along the rectified optical axis."""

    def __init__(self, depth: GTDepth, rect, event_camera: str, frame_camera: str):
        self.depth, self.rect = depth, rect
        self.cameras = {"event": (event_camera, rect.event), "frame": (frame_camera, rect.frame)}

    def at(self, which: str, uv_rect: np.ndarray, t_us: int) -> np.ndarray:
        """(N,) disparity at (N, 2) rectified positions of the ``event`` or ``frame`` camera."""
        name, cam = self.cameras[which]
        uv_raw = cam.unrectify_points(uv_rect)
        z = self.depth.from_maps(name, uv_raw, t_us)
        rays = np.column_stack([cam.calib.unproject(uv_raw), np.ones(len(uv_raw))])
        z_rect = (rays * z[:, None]) @ cam.R_rect_cam[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(z_rect > 0, self.rect.depth_to_disparity(z_rect), np.nan)
