"""Training data for the tracker: simulated aligned-rig sequences with GT tracks, in memory.

A :class:`TrackSequence` holds one sequence's events (sorted by time), frames and GT tracks
(frame-camera positions, which are the event camera's on the aligned rig) so that training can
build SBT-Max patches at the network's own predictions, step after step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evvo.errors import TrackingError
from evvo.frontend.tracker import templates_from_frame
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth


@dataclass
class Start:
    """Tracks that start at one frame: their ids and (K, S, 2) GT positions on the step grid."""

    frame_index: int
    t_us: int
    gt_uv: np.ndarray  # (K, S + 1, 2): position at the start and after each step
    templates: np.ndarray  # (K, 31, 31) float32 in [0, 1]


class TrackSequence:
    """Events, templates and GT of one simulated sequence, for a given step length."""

    def __init__(self, data_path: Path, step_us: int, max_steps: int, patch: int = 31):
        with Sequence.open(data_path) as seq:
            if not seq.is_aligned_rig():
                raise TrackingError(
                    f"{data_path}: training expects the aligned rig (--rig aligned)"
                )
            stream = seq.events()
            window = stream.read(stream.t_first_us, stream.t_last_us + 1)
            self.x, self.y = window.x.astype(np.float32), window.y.astype(np.float32)
            self.t_us, self.p = window.t_us, window.p
            frames = seq.frames("ovc/left")
            self.calib = seq.calibration("prophesee/left")
            self.pose_gt = seq.pose_gt
            tracks = TracksGroundTruth(seq.paths.tracks_gt)
            self.starts = self._starts(frames, tracks, step_us, max_steps, patch)
        self.step_us = step_us

    @staticmethod
    def _starts(frames, tracks, step_us, max_steps, patch) -> list[Start]:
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
            by_frame.setdefault(int(tr.t_start_us), []).append(tr.uv["ovc/left"][idx])
        starts = []
        for t_start, uvs in sorted(by_frame.items()):
            index = int(np.searchsorted(frames.ts_us, t_start))
            image = frames[index].image
            gt = np.stack(uvs).astype(np.float32)
            templates = templates_from_frame(image, gt[:, 0]).numpy()[:, 0]
            starts.append(Start(index, t_start, gt, templates))
        return starts

    def window(self, t0_us: int, t1_us: int) -> tuple[np.ndarray, ...]:
        lo, hi = np.searchsorted(self.t_us, [t0_us, t1_us])
        return self.x[lo:hi], self.y[lo:hi], self.t_us[lo:hi], self.p[lo:hi]

    @property
    def num_tracks(self) -> int:
        return sum(len(s.gt_uv) for s in self.starts)
