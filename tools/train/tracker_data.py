"""Training data for the tracker: simulated sequences with GT tracks, in memory.

A :class:`TrackSequence` holds one sequence's events (sorted by time), templates and GT tracks
in the event plane, so that training can build SBT-Max patches at the network's own
predictions, step after step. The planes are those the tracker works in
(:mod:`evvo.frontend.rig_tracker`): on the aligned rig the frame camera's pixels (which are the
event camera's); on a side-by-side rig the rectified pair, with the template cut from the
rectified frame at the track's frame position and the GT at its rectified event-camera position
(the frame position moved by the GT disparity).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evvo.errors import TrackingError
from evvo.frontend.tracker import templates_from_frame
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth
from evvo.tools.evaluate.tracking import seen_in_image

EVENT_CAMERA, FRAME_CAMERA = "prophesee/left", "ovc/left"


@dataclass
class Start:
    """Tracks that start at one frame: their ids and (K, S, 2) GT positions on the step grid."""

    frame_index: int
    t_us: int
    gt_uv: np.ndarray  # (K, S + 1, 2): event-plane position at the start and after each step
    templates: np.ndarray  # (K, 31, 31) float32 in [0, 1], from the frame plane


class TrackSequence:
    """Events, templates and GT of one simulated sequence, for a given step length."""

    def __init__(self, data_path: Path, step_us: int, max_steps: int):
        with Sequence.open(data_path) as seq:
            aligned = seq.is_aligned_rig(EVENT_CAMERA, FRAME_CAMERA)
            stream = seq.events(EVENT_CAMERA)
            window = stream.read(stream.t_first_us, stream.t_last_us + 1)
            self.x, self.y = window.x.astype(np.float32), window.y.astype(np.float32)
            self.rect = None
            if not aligned:
                self.rect = seq.rectification(EVENT_CAMERA, FRAME_CAMERA)
                xy = self.rect.event.rectify_events(window.x, window.y)
                self.x, self.y = xy[:, 0].astype(np.float32), xy[:, 1].astype(np.float32)
            self.t_us, self.p = window.t_us, window.p
            frames = seq.frames(FRAME_CAMERA)
            self.calib = seq.calibration(EVENT_CAMERA)
            self.pose_gt = seq.pose_gt
            tracks = TracksGroundTruth(seq.paths.tracks_gt, self.rect)
            if not aligned and not tracks.has_disparity:
                raise TrackingError(f"{data_path}: side-by-side GT tracks without disparity")
            self.starts = self._starts(frames, tracks, step_us, max_steps)
        self.step_us = step_us

    @property
    def aligned(self) -> bool:
        """Aligned rig (one image plane); else the rectified side-by-side pair."""
        return self.rect is None

    def _planes(self, tr, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A track's (S, 2) event-plane positions at sample indices ``idx`` and its (2,)
        frame-plane position at the first of them."""
        if self.aligned:
            uv = tr.uv[FRAME_CAMERA][idx]
            return uv, uv[0]
        return tr.uv_rect[EVENT_CAMERA][idx], tr.uv_rect[FRAME_CAMERA][idx[0]]

    def _seen_by_events(self, tr, idx: np.ndarray, uv_event: np.ndarray) -> bool:
        """Side by side: the event camera sees the track inside its image for the whole unroll
        (a GT track lives as long as the frame camera sees it)."""
        return bool(seen_in_image(tr, EVENT_CAMERA, uv_event, self.rect.size, idx).all())

    def _starts(self, frames, tracks, step_us, max_steps) -> list[Start]:
        by_frame: dict[int, list] = {}
        for k in range(len(tracks)):
            tr = tracks.track(k)
            grid = tr.t_start_us + step_us * np.arange(max_steps + 1)
            if grid[-1] >= tr.t_end_us:
                continue  # too short for the longest unroll
            idx = np.searchsorted(tr.t_us, grid)
            if np.any(idx >= len(tr.t_us)) or np.any(
                tr.t_us[np.minimum(idx, len(tr.t_us) - 1)] != grid
            ):
                continue
            uv_event, uv_frame = self._planes(tr, idx)
            if not self.aligned and not self._seen_by_events(tr, idx, uv_event):
                continue
            by_frame.setdefault(int(tr.t_start_us), []).append((uv_event, uv_frame))
        starts = []
        for t_start, pairs in sorted(by_frame.items()):
            index = int(np.searchsorted(frames.ts_us, t_start))
            image = frames[index].image
            if not self.aligned:
                image = self.rect.frame.rectify_image(image)
            gt = np.stack([uv_event for uv_event, _ in pairs]).astype(np.float32)
            uv_template = np.stack([uv_frame for _, uv_frame in pairs]).astype(np.float32)
            templates = templates_from_frame(image, uv_template).numpy()[:, 0]
            starts.append(Start(index, t_start, gt, templates))
        return starts

    def window(self, t0_us: int, t1_us: int) -> tuple[np.ndarray, ...]:
        lo, hi = np.searchsorted(self.t_us, [t0_us, t1_us])
        return self.x[lo:hi], self.y[lo:hi], self.t_us[lo:hi], self.p[lo:hi]

    @property
    def num_tracks(self) -> int:
        return sum(len(s.gt_uv) for s in self.starts)
