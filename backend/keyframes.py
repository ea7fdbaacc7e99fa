"""When a tracker step becomes a keyframe: parallax, tracked fraction, time, landmark count, new
tracks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evvo.config import BackendConfig


@dataclass
class KeyframeRef:
    """What the last keyframe saw: its time, track ids (N,), pixels (N, 2) in ``camera``,
    landmark count."""

    t_us: int
    track_ids: np.ndarray
    uv_px: np.ndarray
    num_landmarks: int
    camera: str = ""


def keyframe_reason(
    ref: KeyframeRef | None,
    t_us: int,
    track_ids: np.ndarray,
    uv_px: np.ndarray,
    num_landmarks_seen: int,
    config: BackendConfig,
    camera: str = "",
) -> str:
    """Why this step should be a keyframe ('' when it should not)."""
    if ref is None:
        return "first"
    if num_landmarks_seen < config.min_landmarks:
        return "few landmarks"
    if (t_us - ref.t_us) * 1e-6 >= config.keyframe_max_interval_s:
        return "time"
    if ref.num_landmarks and num_landmarks_seen < config.keyframe_min_tracked_fraction * (
        ref.num_landmarks
    ):
        return "tracked fraction"
    _, a, b = np.intersect1d(ref.track_ids, track_ids, return_indices=True)
    if len(a) and camera == ref.camera:  # parallax only within one camera's pixels
        parallax = np.median(np.linalg.norm(uv_px[b] - ref.uv_px[a], axis=1))
        if parallax >= config.keyframe_min_parallax_px:
            return "parallax"
    fraction = config.keyframe_new_track_fraction
    if fraction is not None:
        # tracks started since the last keyframe have had no chance of a landmark yet
        new = int((~np.isin(track_ids, ref.track_ids)).sum())
        if new >= fraction * num_landmarks_seen:  # "few landmarks" caught an empty map
            return "new tracks"
    return ""
