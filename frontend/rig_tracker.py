"""The hybrid tracker on either rig geometry, read from the calibration.

- aligned (DAVIS, beam splitter): frames and events share pixels; one plane, zero offsets.
- side by side (M3ED: the frame camera above the event camera): both cameras are rectified
  (:mod:`evvo.sequence.rectify`); a feature at ``f`` in the rectified frame image sits at
  ``f + sign * d`` along the disparity axis in the rectified event image. The network follows it
  in the event image from a frame template; KLT refines it in the next rectified frame, starting
  from the event prediction moved by the disparity; the disparity of every track is refreshed at
  each frame. Both positions are kept per track (``uv`` and ``uv + offset``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from evvo.config import FeatureConfig, TrackerConfig
from evvo.frontend import features
from evvo.frontend.tracker import HybridTracker
from evvo.sequence.events import EventWindow
from evvo.sequence.m3ed import Sequence

# disparity(frame, uv_frame_rect (N, 2)) -> (disparity (N,) px at those rectified frame
# positions, NaN where unknown; its sigma (N,) px)
DisparityFn = Callable[[object, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class NewCorners:
    """Corners detected at a frame, away from the tracks: frame-plane positions (M, 2) and, on
    the side-by-side rig, their disparity (M,) px and its sigma (M,) px, measured in the same
    batched call as the tracks' refresh (one forward, frame attention over all the features)."""

    uv: np.ndarray
    disparity_px: np.ndarray | None = None
    sigma_px: np.ndarray | None = None

    @staticmethod
    def empty() -> NewCorners:
        return NewCorners(np.zeros((0, 2)))


def tracker_plane_size(
    seq: Sequence, event_camera: str, frame_camera: str, rectify_alpha: float = 0.0
) -> tuple[int, int]:
    """(width, height) px of the image plane the tracker works in: the frame camera's on an
    aligned rig, the rectified pair's on a side-by-side one."""
    if seq.is_aligned_rig(event_camera, frame_camera):
        size = seq.calibration(frame_camera).resolution
    else:
        size = seq.rectification(event_camera, frame_camera, rectify_alpha).size
    return int(size[0]), int(size[1])


class RigTracker:
    """Feeds frames and event windows to a :class:`HybridTracker` in the right image planes."""

    def __init__(
        self,
        net,
        config: TrackerConfig,
        seq: Sequence,
        event_camera: str,
        frame_camera: str,
        disparity: DisparityFn | None = None,
        rectify_alpha: float = 0.0,
        record_history: bool = False,
    ):
        self.aligned = seq.is_aligned_rig(event_camera, frame_camera)
        self.rect = None
        if not self.aligned:
            self.rect = seq.rectification(event_camera, frame_camera, rectify_alpha)
            if disparity is None:
                raise ValueError("the side-by-side rig needs a disparity source")
        size = tracker_plane_size(seq, event_camera, frame_camera, rectify_alpha)
        self.disparity = disparity
        self.tracker = HybridTracker(net, config, size, record_history)
        self.event_calib = seq.calibration(event_camera)
        # the disparity each track was given at the last frame, with its sigma:
        # (frame time, {id: (px, sigma px)})
        self._measured: tuple[int, dict[int, tuple[float, float]]] = (-1, {})

    # --- image planes ---------------------------------------------------------------------

    def frame_plane(self, image: np.ndarray) -> np.ndarray:
        return image if self.aligned else self.rect.frame.rectify_image(image)

    def frame_plane_points(self, uv_frame_raw: np.ndarray) -> np.ndarray:
        return uv_frame_raw if self.aligned else self.rect.frame.rectify_points(uv_frame_raw)

    def event_raw(self, uv_event_plane: np.ndarray) -> np.ndarray:
        """Raw event-camera pixels of event-plane positions."""
        if self.aligned:
            return uv_event_plane.copy()
        return self.rect.event.unrectify_points(uv_event_plane)

    # --- feeding ----------------------------------------------------------------------------

    def frame(
        self, frame, image_plane: np.ndarray, detect: FeatureConfig | None = None
    ) -> NewCorners:
        """A frame (``image_plane``: its frame-plane image): KLT (hybrid), then every track's
        disparity at its refined frame position. With ``detect``: new corners away from the
        refined tracks (to be given to :meth:`start`), whose disparity is measured in the same
        call as the tracks' one."""
        if self.aligned:
            self.tracker.frame(image_plane, frame.t_us)
            return (
                NewCorners.empty()
                if detect is None
                else NewCorners(self.detect(image_plane, detect))
            )
        measured: list[NewCorners] = []

        def offset_fn(uv_frame: np.ndarray) -> np.ndarray:
            corners = self._corners_away_from(image_plane, detect, uv_frame)
            d, sigma = self.disparity(frame, np.concatenate([uv_frame, corners]))
            n = len(uv_frame)
            self._remember(frame.t_us, self.tracker.tracks.ids, d[:n], sigma[:n])
            measured.append(NewCorners(corners, d[n:], sigma[n:]))
            return uv_frame - self.rect.frame_from_event(uv_frame, -d[:n])  # frame - event

        self.tracker.frame(image_plane, frame.t_us, offset_fn)
        if measured:
            return measured[0]
        corners = self._corners_away_from(image_plane, detect, np.zeros((0, 2)))  # no track yet
        if not len(corners):
            return NewCorners(corners)
        return NewCorners(corners, *self.disparity(frame, corners))

    def _corners_away_from(
        self, image_plane: np.ndarray, detect: FeatureConfig | None, uv_frame: np.ndarray
    ) -> np.ndarray:
        if detect is None:
            return np.zeros((0, 2))
        return features.detect(image_plane, detect, uv_frame).astype(np.float64).reshape(-1, 2)

    def start(
        self,
        ids: np.ndarray,
        uv_frame_plane: np.ndarray,
        image_plane: np.ndarray,
        frame,
        disparity_px: np.ndarray | None = None,
        sigma_px: np.ndarray | None = None,
    ) -> np.ndarray:
        """Start tracks at frame-plane positions; returns the (N,) bool of those started (a
        side-by-side track needs a valid disparity: given, with its sigma (0 if not given), or
        from the disparity source)."""
        uv_f = np.asarray(uv_frame_plane, np.float64).reshape(-1, 2)
        if self.aligned:
            self.tracker.add(ids, uv_f, image_plane, frame.t_us)
            return np.ones(len(uv_f), bool)
        if disparity_px is None:
            d, sigma = self.disparity(frame, uv_f)
        else:
            d = disparity_px
            sigma = np.zeros(len(uv_f)) if sigma_px is None else sigma_px
        self._remember(frame.t_us, ids, d, sigma)
        ok = np.isfinite(d) & (d > 0)
        uv_e = self.rect.frame_from_event(uv_f[ok], -np.asarray(d)[ok])  # event = frame + s d
        self.tracker.add(np.asarray(ids)[ok], uv_e, image_plane, frame.t_us, uv_f[ok] - uv_e)
        return ok

    def detect(self, image_plane: np.ndarray, config: FeatureConfig) -> np.ndarray:
        """New corners in the frame plane away from the current tracks' frame positions."""
        tr = self.tracker.tracks
        return self._corners_away_from(image_plane, config, tr.uv + tr.offset)

    def events(self, window: EventWindow) -> bool:
        """One event window; whether the tracks moved (see :meth:`HybridTracker.step`)."""
        if self.aligned:
            x, y = window.x, window.y
        else:
            xy = self.rect.event.rectify_events(window.x, window.y)
            x, y = xy[:, 0], xy[:, 1]
        return self.tracker.step(x, y, window.t_us, window.p, window.t0_us, window.t1_us)

    def flush(self) -> int | None:
        """Step on held events (see :meth:`HybridTracker.flush`)."""
        return self.tracker.flush()

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (N,), raw event-camera pixels (N, 2)) of the active tracks."""
        tr = self.tracker.tracks
        return tr.ids.copy(), self.event_raw(tr.uv)

    def _remember(self, t_us: int, ids: np.ndarray, d: np.ndarray, sigma: np.ndarray) -> None:
        t, known = self._measured
        if t != t_us:
            known = {}
        d_list = np.asarray(d, np.float64).ravel().tolist()
        pairs = zip(d_list, np.asarray(sigma, np.float64).ravel().tolist(), strict=True)
        known.update(zip(np.asarray(ids).tolist(), pairs, strict=True))
        self._measured = (t_us, known)

    def frame_disparities(self, t_us: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(disparity (N,) px, sigma (N,) px) the tracks ``ids`` were given at the frame of
        ``t_us`` (at their frame positions, by the disparity source), so that depth need not
        measure them again; None on the aligned rig or when a track has none."""
        t, known = self._measured
        if self.aligned or t != t_us or any(k not in known for k in ids.tolist()):
            return None
        pairs = np.array([known[k] for k in ids.tolist()], np.float64).reshape(-1, 2)
        return pairs[:, 0], pairs[:, 1]

    def frame_confirmed(self, ids: np.ndarray) -> np.ndarray | None:
        """(N,) bool: whether KLT confirmed the tracks ``ids`` at the last frame (see
        :meth:`HybridTracker.confirmed_at_last_frame`); None in ``events`` mode."""
        return self.tracker.confirmed_at_last_frame(ids)

    def frame_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (N,), raw frame-camera pixels (N, 2)): where the tracks are in the frame."""
        tr = self.tracker.tracks
        uv = tr.uv + tr.offset
        return tr.ids.copy(), (uv.copy() if self.aligned else self.rect.frame.unrectify_points(uv))


def drive(
    tracker: RigTracker,
    frames,
    events,
    t0_us: int,
    t1_us: int,
    window_us: int,
    on_frame: Callable[[object, np.ndarray, NewCorners], None],
    detect: FeatureConfig | None = None,
) -> Iterator[tuple[int, object | None]]:
    """Feed frames and event windows in time order from the first frame at or after ``t0_us``.

    At each frame: disparity refresh and KLT (:meth:`RigTracker.frame`, which detects new
    corners with ``detect``), then ``on_frame(frame, image_plane, corners)`` (to start tracks),
    then ``(t, frame)`` is yielded. Windows
    are ``window_us`` long and end at the next frame at the latest; after a window that moved the
    tracks and does not end at a frame, ``(t, None)`` is yielded (a window held for a longer
    step yields nothing: the positions would be those of an earlier time). Events still held at
    the end are stepped on (the tracks' history gets them).
    """
    times = frames.ts_us
    i = int(np.searchsorted(times, t0_us))
    if i >= len(frames) or times[i] >= t1_us:
        return
    t = int(times[i])
    while t < t1_us:
        if i < len(frames) and times[i] <= t:
            frame = frames[i]
            i += 1
            image = tracker.frame_plane(frame.image)
            corners = tracker.frame(frame, image, detect)
            on_frame(frame, image, corners)
            yield t, frame
        t_next = min(t + window_us, t1_us)
        if i < len(frames):
            t_next = min(t_next, int(times[i]))
        moved = tracker.events(events.read(t, t_next))
        if moved and t_next < t1_us and (i >= len(frames) or times[i] > t_next):
            yield t_next, None
        t = t_next
    last = tracker.flush()  # the held events reach the tracks' history
    if last is not None and last < t1_us:
        yield last, None
