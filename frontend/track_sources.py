"""Track sources for the pipeline: one :class:`TrackStep` per tracker step, in time order.

- ``gt``: the simulator's GT tracks at their sample times (with GT depth), in the frame camera
  at frames and in the event camera between;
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
        disparity_px: (N,) disparity the side-by-side tracker measured at this frame for each
            track (network modes), else None: the depth module reuses it.
        disparity_sigma_px: (N,) its sigma, px, with ``disparity_px``.
        klt_confirmed: (N,) bool at a ``hybrid`` frame: whether KLT confirmed each track's
            position there (False: it kept the event network's prediction), else None.
    """

    t_us: int
    camera: str
    ids: np.ndarray
    uv_px: np.ndarray
    frame: Frame | None = None
    depth_m: np.ndarray | None = None
    disparity_px: np.ndarray | None = None
    disparity_sigma_px: np.ndarray | None = None
    klt_confirmed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)


class _Ids:
    def __init__(self) -> None:
        self.next = 0

    def take(self, n: int) -> np.ndarray:
        out = np.arange(self.next, self.next + n, dtype=np.int64)
        self.next += n
        return out


def gt_steps(
    seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int, matcher=None
) -> Iterator[TrackStep]:
    """GT tracks at every GT sample time in [t0_us, t1_us): in the frame camera (with the frame)
    at frame times, so that a disparity module can measure them, in the event camera between
    (``matcher``: unused, the tracks need no disparity)."""
    if not seq.paths.tracks_gt.is_file():
        raise GroundTruthError(
            f"{seq.paths.tracks_gt}: --tracks gt needs GT tracks (simulated sequences only)"
        )
    gt = TracksGroundTruth(seq.paths.tracks_gt)
    frames = seq.frames(config.data.frame_camera)
    frame_index = {int(t): i for i, t in enumerate(frames.ts_us)}
    times = gt.sample_times_us()
    for t in times[(times >= t0_us) & (times < t1_us)].tolist():
        i = frame_index.get(int(t))
        camera = config.data.event_camera if i is None else config.data.frame_camera
        idx, uv, visible, depth = gt.samples_at(t, camera)
        keep = visible & (t >= gt.t_start_us[idx]) & (t < gt.t_end_us[idx])
        frame = None if i is None else frames[i]
        yield TrackStep(int(t), camera, idx[keep], uv[keep], frame, depth[keep])


def klt_steps(
    seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int, matcher=None
) -> Iterator[TrackStep]:
    """KLT tracks from frame to frame of the frame camera, re-detecting lost features
    (``matcher``: unused, the tracks need no disparity)."""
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


def load_network(config: EvvoConfig):
    """The tracker network of ``config``, checked against the event window it was trained on."""
    from evvo.frontend.weights import load_tracker_weights

    net = load_tracker_weights(config.tracker)
    trained = getattr(net, "trained_step_us", None)
    if trained is not None and trained != config.data.window_us:
        raise ConfigError(
            f"the tracker was trained on {trained} us event windows, not "
            f"{config.data.window_us} us (set data.window_us={trained})"
        )
    return net


def rig_tracker(seq: Sequence, config: EvvoConfig, net, record_history: bool = False, matcher=None):
    """A :class:`RigTracker` for the sequence's rig, with the configured disparity source
    (measuring with ``matcher`` when given: :func:`~evvo.frontend.depth.disparity_matcher`)."""
    from evvo.frontend.depth import disparity_source
    from evvo.frontend.rig_tracker import RigTracker

    ev_cam, fr_cam = config.data.event_camera, config.data.frame_camera
    disparity = None
    if not seq.is_aligned_rig(ev_cam, fr_cam):
        rect = seq.rectification(ev_cam, fr_cam, config.data.rectify_alpha)
        disparity = disparity_source(seq, config, rect, matcher)
    return RigTracker(
        net,
        config.tracker,
        seq,
        ev_cam,
        fr_cam,
        disparity,
        config.data.rectify_alpha,
        record_history,
    )


def network_steps(
    seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int, matcher=None
) -> Iterator[TrackStep]:
    """The learned tracker (``events`` or ``hybrid``) at every event window; at each frame,
    KLT refinement (``hybrid``) and new features where tracks were lost. Works on both rigs
    (:mod:`evvo.frontend.rig_tracker`); positions are reported in the raw frame camera at
    frames and in the raw event camera between them. On the side-by-side rig the disparities
    are measured with ``matcher`` when given (:func:`~evvo.frontend.depth.disparity_matcher`)."""
    from evvo.frontend.rig_tracker import drive

    ev_cam, fr_cam = config.data.event_camera, config.data.frame_camera
    tracker = rig_tracker(seq, config, load_network(config), matcher=matcher)
    ids_gen = _Ids()

    def start_new(frame, image, new):
        ids = ids_gen.take(len(new.uv))
        tracker.start(ids, new.uv, image, frame, new.disparity_px, new.sigma_px)

    frames, events = seq.frames(fr_cam), seq.events(ev_cam)
    window_us = config.data.window_us
    steps = drive(tracker, frames, events, t0_us, t1_us, window_us, start_new, config.features)
    for t, frame in steps:
        if frame is not None:  # at a frame the tracks are measured in the frame (KLT)
            ids, uv = tracker.frame_positions()
            d, sigma = tracker.frame_disparities(t, ids) or (None, None)
            confirmed = tracker.frame_confirmed(ids)
            yield TrackStep(
                t,
                fr_cam,
                ids,
                uv,
                frame,
                disparity_px=d,
                disparity_sigma_px=sigma,
                klt_confirmed=confirmed,
            )
        else:
            ids, uv = tracker.positions()
            yield TrackStep(t, ev_cam, ids, uv, None)


STEP_SOURCES = {
    TrackMode.gt: gt_steps,
    TrackMode.klt: klt_steps,
    TrackMode.events: network_steps,
    TrackMode.hybrid: network_steps,
}


def track_steps(
    seq: Sequence, config: EvvoConfig, t0_us: int, t1_us: int, matcher=None
) -> Iterator[TrackStep]:
    """The steps of ``config.tracker.mode`` over [t0_us, t1_us); the network modes measure
    disparities with ``matcher`` when given (the run's shared one)."""
    return STEP_SOURCES[config.tracker.mode](seq, config, t0_us, t1_us, matcher)
