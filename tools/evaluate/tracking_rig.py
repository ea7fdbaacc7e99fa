"""The learned tracker started at GT tracks, on either rig, for ``evvo eval-tracks``."""

from __future__ import annotations

import numpy as np

from evvo.config import EvvoConfig
from evvo.frontend.rig_tracker import drive
from evvo.frontend.track_sources import rig_tracker
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth


def plane_of(seq: Sequence) -> str:
    """Where predictions are compared: the frame camera's pixels on an aligned rig, the
    rectified event image on a side-by-side rig."""
    return "ovc/left" if seq.is_aligned_rig() else "prophesee/left (rectified)"


def run_rig_tracker(
    seq: Sequence,
    gt_tracks: TracksGroundTruth,
    config: EvvoConfig,
    net,
    starts: dict[int, list[int]],
) -> dict[int, list[tuple[int, np.ndarray]]]:
    """Track every GT track from its start (GT frame position, GT disparity); returns each
    track's history of event-plane positions."""
    tracker = rig_tracker(seq, config, net, record_history=True)
    first = {k: gt_tracks.track(k) for ids in starts.values() for k in ids}

    def start_gt(frame, image, _corners):
        new = starts.get(int(frame.t_us), [])
        if not new:
            return
        uv_raw = np.array([first[k].uv["ovc/left"][0] for k in new], np.float64)
        disparity = None
        if not tracker.aligned:
            disparity = np.array([first[k].disparity_px[0] for k in new], np.float64)
        tracker.start(
            np.array(new, np.int64),
            tracker.frame_plane_points(uv_raw),
            image,
            frame,
            disparity,
        )

    t0 = min(starts)
    t1 = max(int(gt_tracks.t_end_us.max()), t0) + 1
    frames, events = seq.frames(config.data.frame_camera), seq.events(config.data.event_camera)
    for _ in drive(tracker, frames, events, t0, t1, config.data.window_us, start_gt):
        pass
    return tracker.tracker.history
