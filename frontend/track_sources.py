"""Track sources for the pipeline: one :class:`TrackStep` per tracker step, in time order.

- ``gt``: the simulator's GT tracks in the event camera, at their sample times (with GT depth);
- ``klt``: Harris corners followed by pyramidal KLT from frame to frame (frame camera);
- ``events`` / ``hybrid``: the learned tracker at every event window (KLT refinement at frames
  in ``hybrid``), on an aligned rig, where frames and events share pixels.

Every source re-detects features where tracks were lost, so the backend always has new tracks
to make landmarks from.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from evvo.config import EvvoConfig, TrackMode
from evvo.errors import ConfigError, GroundTruthError
from evvo.frontend import features, klt
from evvo.sequence.frames import Frame
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth


@dataclass
class TrackStep:
    """Tracked features at one time.

    Attributes:
        t_us: step time, us.
        camera: sensor whose raw (distorted) pixel grid ``uv_px`` lies on.
        ids: (N,) int64 track ids, unique over the run.
        uv_px: (N, 2) float64 raw pixel positions.
        frame: the frame that arrived at this step, if any.
        depth_m: (N,) GT depth along the camera's z (``gt`` tracks only), else None.
    """

    t_us: int
    camera: str
    ids: np.ndarray
    uv_px: np.ndarray
    frame: Frame | None = None
    depth_m: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)


class _Ids:
    def __init__(self) -> None:
        self.next = 0

    def take(self, n: int) -> np.ndarray:
        out = np.arange(self.next, self.next + n, dtype=np.int64)
        self.next += n
        return out


def gt_steps(seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int) -> Iterator[TrackStep]:
    """GT tracks in the event camera at every GT sample time in [t0_us, t1_us)."""
    if not seq.paths.tracks_gt.is_file():
        raise GroundTruthError(
            f"{seq.paths.tracks_gt}: --tracks gt needs GT tracks (simulated sequences only)"
        )
    gt = TracksGroundTruth(seq.paths.tracks_gt)
    camera = config.data.event_camera
    times = gt.sample_times_us()
    for t in times[(times >= t0_us) & (times < t1_us)].tolist():
        idx, uv, visible, depth = gt.samples_at(t, camera)
        keep = visible & (t >= gt.t_start_us[idx]) & (t < gt.t_end_us[idx])
        yield TrackStep(int(t), camera, idx[keep], uv[keep], None, depth[keep])


def klt_steps(seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int) -> Iterator[TrackStep]:
    """KLT tracks from frame to frame of the frame camera, re-detecting lost features."""
    camera = config.data.frame_camera
    frames = seq.frames(camera)
    ids_gen = _Ids()
    ids = np.zeros(0, np.int64)
    uv = np.zeros((0, 2), np.float64)
    prev = None
    for i in frames.indices_between(t0_us, t1_us):
        frame = frames[i]
        if prev is not None and len(ids):
            uv, ok, _ = klt.track(prev, frame.image, uv, config.tracker)
            ids, uv = ids[ok], uv[ok].astype(np.float64)
        new = features.detect(frame.image, config.features, uv)
        ids = np.concatenate([ids, ids_gen.take(len(new))])
        uv = np.concatenate([uv, new.astype(np.float64)])
        prev = frame.image
        yield TrackStep(frame.t_us, camera, ids.copy(), uv.copy(), frame)


def network_steps(seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int) -> Iterator[TrackStep]:
    """The learned tracker (``events`` or ``hybrid``) at every event window; at each frame,
    KLT refinement (``hybrid``) and new features where tracks were lost."""
    from evvo.frontend.tracker import HybridTracker
    from evvo.frontend.weights import load_tracker_weights

    ev_cam, fr_cam = config.data.event_camera, config.data.frame_camera
    if not seq.is_aligned_rig(ev_cam, fr_cam):
        raise ConfigError(
            f"{seq.name}: --tracks {config.tracker.mode.value} needs an aligned rig so far; on "
            "this side-by-side rig use --tracks klt or gt (the rectified-pair event tracker "
            "needs the disparity module)"
        )
    net = load_tracker_weights(config.tracker)
    trained = getattr(net, "trained_step_us", None)
    window_us = config.data.window_us
    if trained is not None and trained != window_us:
        raise ConfigError(
            f"the tracker was trained on {trained} us event windows, not {window_us} us "
            f"(set data.window_us={trained})"
        )
    frames = seq.frames(fr_cam)
    events = seq.events(ev_cam)
    tracker = HybridTracker(net, config.tracker, (frames.width, frames.height), False)
    ids_gen = _Ids()
    frame_times = frames.ts_us
    t = t0_us
    next_frame = int(np.searchsorted(frame_times, t0_us))
    started = False
    while t < t1_us:
        frame = None
        if next_frame < len(frames) and frame_times[next_frame] <= t:
            frame = frames[next_frame]
            next_frame += 1
            tracker.frame(frame.image, frame.t_us)
            new = features.detect(frame.image, config.features, tracker.tracks.uv)
            tracker.add(ids_gen.take(len(new)), new.astype(np.float64), frame.image, frame.t_us)
            started = True
        # a window ends at the next frame at the latest, so every frame is used at its time
        t_next = t + window_us
        if next_frame < len(frames):
            t_next = min(t_next, int(frame_times[next_frame]))
        t_next = min(t_next, t1_us)
        if started:
            if frame is not None:  # the frame's own step, before the events move on
                tr = tracker.tracks
                yield TrackStep(t, ev_cam, tr.ids.copy(), tr.uv.copy(), frame)
            w = events.read(t, t_next)
            tracker.step(w.x, w.y, w.t_us, w.p, t, t_next)
            if next_frame >= len(frames) or frame_times[next_frame] > t_next:
                tr = tracker.tracks
                yield TrackStep(t_next, ev_cam, tr.ids.copy(), tr.uv.copy(), None)
        t = t_next


STEP_SOURCES = {
    TrackMode.gt: gt_steps,
    TrackMode.klt: klt_steps,
    TrackMode.events: network_steps,
    TrackMode.hybrid: network_steps,
}


def track_steps(seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int) -> Iterator[TrackStep]:
    """The steps of ``config.tracker.mode`` over [t0_us, t1_us)."""
    return STEP_SOURCES[config.tracker.mode](seq, config, t0_us, t1_us)
