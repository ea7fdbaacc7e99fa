"""Ground-truth feature tracks (``<name>_tracks_gt.h5``): Harris corners detected in frames, their
exact 3D points, and where they are over time in both cameras (layout: docs/tracks-gt-format.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from evvo.sequence.calib import invert_se3
from evvo.sequence.rectify import StereoRectification
from evvo.sequence.tracks_gt import rectify_samples
from evvo.tools.simulate.render import Renderer

TRACKS_VERSION = "evvo-tracks-1.0"
_VISIBLE_TOL = 1e-3


def detect_corners(image: np.ndarray, max_corners: int, min_distance_px: float) -> np.ndarray:
    """(N, 2) float64 sub-pixel Harris corners of a uint8 (H, W) image."""
    corners = cv2.goodFeaturesToTrack(
        image,
        maxCorners=max_corners,
        qualityLevel=0.01,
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


def observe(
    renderer: Renderer, p_world: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project (K, 3) points into the camera at one pose: uv (K, 2), visible (K,), z (K,)."""
    calib = renderer.calib
    T_cam_world = invert_se3(T_world_cam)
    p_cam = p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.linalg.norm(p_cam[:, :2], axis=1) / z
    # in front, and inside the field of view: a strong distortion can fold the projection of a
    # point outside the view back into the image
    front = (z > 0.05) & (radius <= renderer.max_radius * 1.001)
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


@dataclass
class Detection:
    """New tracks that start at one frame: their 3D points (N, 3) in the world."""

    t_us: int
    frame_index: int
    p_world: np.ndarray


_SAMPLE_FIELDS = {  # name: (dtype, trailing shape)
    "track": (np.int64, ()),
    "t_us": (np.int64, ()),
    "prophesee/left/uv": (np.float32, (2,)),
    "prophesee/left/visible": (np.bool_, ()),
    "prophesee/left/depth_m": (np.float32, ()),
    "ovc/left/uv": (np.float32, (2,)),
    "ovc/left/visible": (np.bool_, ()),
    "ovc/left/depth_m": (np.float32, ()),
}
_RECT_FIELDS = {
    "prophesee/left/uv_rect": (np.float32, (2,)),
    "ovc/left/uv_rect": (np.float32, (2,)),
    "disparity_px": (np.float32, ()),
}


class TracksWriter:
    """Appends track samples (rows ordered by time) to ``_tracks_gt.h5`` in bounded memory."""

    def __init__(self, path: Path, rect: StereoRectification | None, rig: str, flush_rows: int):
        self.file = h5py.File(path, "w")
        self.rect = rect
        self.flush_rows = flush_rows
        self.file.attrs.update(
            version=TRACKS_VERSION,
            rig=rig,
            event_camera="prophesee/left",
            frame_camera="ovc/left",
            disparity_axis="" if rect is None else rect.axis.name,
            baseline_m=0.0 if rect is None else rect.baseline_m,
        )
        fields = dict(_SAMPLE_FIELDS, **(_RECT_FIELDS if rect is not None else {}))
        self._ds = {
            name: self.file.create_dataset(
                f"samples/{name}",
                shape=(0, *shape),
                maxshape=(None, *shape),
                dtype=dtype,
                chunks=(65536, *shape),
                compression="lzf",
            )
            for name, (dtype, shape) in fields.items()
        }
        self._rows: dict[str, list[np.ndarray]] = {name: [] for name in fields}
        self._buffered = 0

    def add(self, rows: dict[str, np.ndarray]) -> None:
        if self.rect is not None:
            rows = dict(rows)
            (
                rows["prophesee/left/uv_rect"],
                rows["ovc/left/uv_rect"],
                rows["disparity_px"],
            ) = rectify_samples(self.rect, rows["prophesee/left/uv"], rows["ovc/left/uv"])
        for name, values in rows.items():
            self._rows[name].append(values)
        self._buffered += len(rows["track"])
        if self._buffered >= self.flush_rows:
            self._flush()

    def _flush(self) -> None:
        for name, parts in self._rows.items():
            if not parts:
                continue
            values = np.concatenate(parts)
            ds = self._ds[name]
            start = ds.shape[0]
            ds.resize((start + len(values), *ds.shape[1:]))
            ds[start:] = values
            parts.clear()
        self._buffered = 0

    def close(self, tracks: dict[str, np.ndarray]) -> None:
        self._flush()
        for name, values in tracks.items():
            self.file.create_dataset(f"tracks/{name}", data=values)
        self.file.close()


def sample_tracks(
    writer: TracksWriter,
    detections: list[Detection],
    t_us: np.ndarray,
    poses_event: np.ndarray,
    T_event_frame: np.ndarray,
    renderers: tuple[Renderer, Renderer],
    max_age_us: int,
) -> int:
    """Follow every detected point from its start until the event camera loses it (occlusion,
    leaving the image) or it is ``max_age_us`` old; writes one row per track and sample time.
    Returns the number of tracks."""
    event_renderer, frame_renderer = renderers
    p_world = np.zeros((0, 3))
    start_us = np.zeros(0, np.int64)
    frame_index = np.zeros(0, np.int64)
    end_us = np.zeros(0, np.int64)
    active = np.zeros(0, np.int64)
    pending = sorted(detections, key=lambda d: d.t_us)
    for j, t in enumerate(t_us):
        T_event = poses_event[j]
        T_frame = T_event @ T_event_frame
        while pending and pending[0].t_us <= t:
            det = pending.pop(0)
            _, vis_e, _ = observe(event_renderer, det.p_world, T_event)
            _, vis_f, _ = observe(frame_renderer, det.p_world, T_frame)
            keep = vis_e & vis_f  # both cameras see a new track when it starts
            new_ids = len(p_world) + np.arange(int(keep.sum()))
            p_world = np.concatenate([p_world, det.p_world[keep]])
            start_us = np.concatenate([start_us, np.full(len(new_ids), t)])
            frame_index = np.concatenate([frame_index, np.full(len(new_ids), det.frame_index)])
            end_us = np.concatenate([end_us, np.full(len(new_ids), t_us[-1] + 1)])
            active = np.concatenate([active, new_ids])
        if len(active) == 0:
            continue
        pts = p_world[active]
        uv_e, vis_e, z_e = observe(event_renderer, pts, T_event)
        uv_f, vis_f, z_f = observe(frame_renderer, pts, T_frame)
        writer.add(
            {
                "track": active,
                "t_us": np.full(len(active), t, np.int64),
                "prophesee/left/uv": uv_e.astype(np.float32),
                "prophesee/left/visible": vis_e,
                "prophesee/left/depth_m": z_e.astype(np.float32),
                "ovc/left/uv": uv_f.astype(np.float32),
                "ovc/left/visible": vis_f,
                "ovc/left/depth_m": z_f.astype(np.float32),
            }
        )
        aged = vis_e & (t - start_us[active] >= max_age_us)
        end_us[active[~vis_e]] = t  # rows before t_end_us are visible in the event camera
        end_us[active[aged]] = t + 1
        active = active[vis_e & ~aged]
    writer.close(
        {
            "id": np.arange(len(p_world), dtype=np.int64),
            "t_start_us": start_us,
            "t_end_us": end_us,
            "frame_index": frame_index,
            "p_world": p_world,
        }
    )
    return len(p_world)
