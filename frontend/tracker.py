"""The event / hybrid feature tracker in one image plane.

Positions ``uv`` live in the event image plane; each track also has an ``offset`` to its position
in the frame image plane (``frame = event + offset``): zero on an aligned rig, where frames and
events share pixels, and the disparity along the epipolar axis in a rectified side-by-side pair
(:mod:`evvo.frontend.rig_tracker` sets it up).

Between frames the network advances every active feature at each event window (``window_us``);
in ``hybrid`` mode, when a frame arrives, pyramidal KLT refines each feature from the previous
frame, starting at the event prediction, with a forward-backward check; where that fails,
plain pyramidal KLT (from no motion) tries, with the same check, and a feature neither
confirms keeps its event prediction. Plain KLT does not compete with the guided result: on a
repeating texture it locks on the nearest copy and passes the check as well as the right
match. ``events`` mode uses the network only. A track ends when it leaves the image or a step
exceeds ``max_step_px``.

Slow motion: a network step waits until the median feature patch holds ``min_patch_events``
events (or ``max_window_us`` have passed, or a frame or new tracks arrive), so a step sees
about as much motion as the network saw in training instead of a near-empty 10 ms patch
(docs/benchmarks.md, "Feature tracking").

Fast motion: with ``max_step_motion_px`` (:func:`step_motion_limit_px`), a window in which the
tracks would move more than that (at the median speed of the last step) is split into up to
``MAX_SUBSTEPS`` equal network steps, so a step sees no more motion than the network saw in
training, but into no more than leave about ``min_patch_events`` events per median patch (fast
motion brings many events). The speed is the median motion of the last network step; it
restarts at zero when a track set starts from nothing. ``max_step_px`` applies to each of the
shorter steps. By default it is on for wide event images only: at M3ED's 1280 px the tracks
move 3-6 px per 10 ms step, beyond the 128 px training images' (docs/benchmarks.md, "The
network's first step after a frame").

No events: a track whose patch holds no event in a network step does not move and keeps its
recurrent state (the network would otherwise answer an empty patch with a made-up motion: a
static scene drifted by several pixels in 250 ms); a window in which no patch holds an event,
once it may wait no longer, is no step at all.

Templates are taken, and KLT runs, at the frame-plane positions ``uv + offset``.

A frame's correction (KLT, a refreshed disparity) moves a track's position, not where the
network cuts its event patches: those follow the network's own chain of positions
(``patch_shift`` from ``uv``, up to ``max_patch_shift_px``, :func:`patch_shift_limit_px`; by
default on for wide event images only). The network reads motion from its patches against the
ones its recurrent state remembers: a patch re-centred on the corrected position jumps back by
the correction, and the next step all but cancelled the motion (as a track's very first step,
without a memory, moves it little), so every step until the next frame lagged about one step's
motion behind (m3ed-preset seed 337, `hybrid` tracks: 2.8 px median error after the first
step, 1 px with the chain kept).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from evvo.config import TrackerConfig, TrackMode
from evvo.errors import TrackingError
from evvo.frontend import klt
from evvo.frontend.events import patch_cells, sbt_max_from_cells
from evvo.frontend.features import by_image_width
from evvo.frontend.nets.tracker_net import PATCH, TrackerNet, TrackerState
from evvo.frontend.weights import inference_precision

MAX_SUBSTEPS = 4  # network steps one event window may be split into at fast motion
# the defaults of ``tracker.max_step_motion_px`` and ``tracker.max_patch_shift_px`` (null) from
# WIDE_IMAGE_PX of event image (below: no split, patches always at the tracks)
WIDE_STEP_MOTION_PX = 1.5
WIDE_PATCH_SHIFT_PX = 7.0


def patch_shift_limit_px(config: TrackerConfig, width_px: int) -> float:
    """How far from a track its patch may stay on the network's chain, px (0: never):
    ``config.max_patch_shift_px``, else :data:`WIDE_PATCH_SHIFT_PX` for an event image
    ``width_px`` wide from :data:`~evvo.frontend.features.WIDE_IMAGE_PX`, 0 below."""
    return by_image_width(config.max_patch_shift_px, width_px, 0.0, WIDE_PATCH_SHIFT_PX)


def step_motion_limit_px(config: TrackerConfig, width_px: int) -> float | None:
    """The most image motion of one network step before a window is split, px (None: never):
    ``config.max_step_motion_px`` (0: never), else :data:`WIDE_STEP_MOTION_PX` for an event
    image ``width_px`` wide from :data:`~evvo.frontend.features.WIDE_IMAGE_PX`, never below."""
    limit_px = by_image_width(config.max_step_motion_px, width_px, 0.0, WIDE_STEP_MOTION_PX)
    return limit_px or None


@dataclass
class TrackSet:
    """Active tracks: ids, positions (N, 2) px, template encodings and recurrent state."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float64))
    offset: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float64))
    # where the network's own chain of positions is, relative to ``uv`` (N, 2) px: its patches
    # are cut there, so a frame's correction of ``uv`` does not move them (see ``frame``)
    patch_shift: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float64))
    template: tuple[torch.Tensor, torch.Tensor] | None = None
    state: TrackerState | None = None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def patch_centres(self) -> np.ndarray:
        """(N, 2) px: where the network cuts each track's event patch."""
        return self.uv + self.patch_shift


def templates_from_frame(image: np.ndarray, uv: np.ndarray) -> torch.Tensor:
    """(N, 1, 31, 31) float32 in [0, 1]: sub-pixel patches of a uint8 frame around uv."""
    patches = [cv2.getRectSubPix(image, (PATCH, PATCH), (float(u), float(v))) for u, v in uv]
    return torch.from_numpy(np.stack(patches).astype(np.float32) / 255.0)[:, None]


def inside_image(uv: np.ndarray, size: tuple[int, int], margin_px: float = 1.0) -> np.ndarray:
    """(N,) bool: positions (N, 2) at least ``margin_px`` inside a (w, h) image, where a track
    is kept (NaN positions are outside)."""
    w, h = size
    with np.errstate(invalid="ignore"):
        return (
            (uv[:, 0] >= margin_px)
            & (uv[:, 0] <= w - 1 - margin_px)
            & (uv[:, 1] >= margin_px)
            & (uv[:, 1] <= h - 1 - margin_px)
        )


class HybridTracker:
    """Feeds events, frames and new features; records every track's positions over time."""

    def __init__(
        self,
        net: TrackerNet,
        config: TrackerConfig,
        image_size: tuple[int, int],
        record_history: bool = True,
    ):
        """``record_history``: keep every track's positions in ``history`` (for evaluation;
        the pipeline reads ``tracks`` at each step instead, so memory stays bounded)."""
        if not config.mode.uses_network:
            raise TrackingError(
                f"HybridTracker runs events or hybrid mode, not {config.mode.value}"
            )
        channels = net.event_encoder.stage0[0].in_channels
        if channels != 2 * config.num_bins:
            raise TrackingError(
                f"the network takes {channels // 2} temporal bins, tracker.num_bins is "
                f"{config.num_bins}"
            )
        self.net = net.eval()
        self.device = next(net.parameters()).device
        self.config = config
        self.width, self.height = image_size
        self.tracks = TrackSet()
        self.history: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.record_history = record_history
        self._frame: np.ndarray | None = None
        self._frame_positions: dict[int, np.ndarray] = {}
        self._unconfirmed = np.zeros(0, np.int64)  # ids KLT did not confirm at the last frame
        self._pending = _PendingEvents()
        self._speed_px_per_us = 0.0  # median image speed of the tracks at the last step

    @torch.no_grad()
    def add(
        self,
        ids: np.ndarray,
        uv: np.ndarray,
        frame: np.ndarray,
        t_us: int,
        offset: np.ndarray | None = None,
    ) -> None:
        """Start tracks ``ids`` at event-plane ``uv`` (N, 2) with templates from ``frame`` at
        ``uv + offset`` (frame plane; offset (N, 2), default 0) at ``t_us``."""
        if len(ids) == 0:
            return
        self.flush()  # the new tracks' first step starts at their birth
        if not len(self.tracks):
            self._speed_px_per_us = 0.0  # a fresh set: no speed from tracks long gone
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        offset = np.zeros_like(uv) if offset is None else np.asarray(offset, np.float64)
        templates = templates_from_frame(frame, uv + offset).to(self.device)
        with inference_precision(self.config.precision, self.device):
            enc = self.net.encode_template(templates)
        enc = tuple(part.float() for part in enc)  # stored in float32 whatever the precision
        t = self.tracks
        if t.template is None:
            t.template = enc
        else:
            t.template = tuple(torch.cat([a, b]) for a, b in zip(t.template, enc, strict=True))
        t.state = _grow_state(t.state, len(ids))
        t.ids = np.concatenate([t.ids, ids])
        t.uv = np.concatenate([t.uv, uv])
        t.offset = np.concatenate([t.offset, offset])
        t.patch_shift = np.concatenate([t.patch_shift, np.zeros_like(uv)])
        for k, p, o in zip(ids.tolist(), uv, offset, strict=True):
            self._frame_positions[k] = p + o
            if self.record_history:
                self.history[k] = [(t_us, p.astype(np.float64))]

    def step(self, x, y, t_us_events, p, t0_us: int, t1_us: int) -> bool:
        """Advance every active track through the events of [t0_us, t1_us) (the window may
        wait for more events, see the module docstring). Returns whether the tracks moved
        (False while the window waits: their positions are those of the last step)."""
        t = self.tracks
        if len(t) == 0:
            self._pending.take()
            return False
        x, y, t_us_events, p, t0_us = self._pending.join(x, y, t_us_events, p, t0_us)
        cells = patch_cells(x, y, t.patch_centres, PATCH, PATCH)  # counted here, filled later
        c = self.config
        if c.min_patch_events and t1_us - t0_us < c.max_window_us:
            if self._median_patch_events(cells) < c.min_patch_events:
                self._pending.hold(x, y, t_us_events, p, t0_us, t1_us)
                return False
        if not len(cells[0]):  # no event in any patch: nothing to track on
            return False
        self._advance_split(x, y, t_us_events, p, t0_us, t1_us, cells)
        return True

    def flush(self) -> int | None:
        """Step on the events still waiting for a longer window (before a frame, new tracks,
        or at the end); returns the end time of that step, None when nothing moved."""
        held, t0_us, t1_us = self._pending.take()
        if held is None or len(held[2]) == 0 or not len(self.tracks):
            return None
        x, y, ts, p = held
        cells = patch_cells(x, y, self.tracks.patch_centres, PATCH, PATCH)
        if not len(cells[0]):
            return None
        self._advance_split(x, y, ts, p, t0_us, t1_us, cells)
        return t1_us

    def _patch_events(self, cells) -> np.ndarray:
        """(N,) events in each track's patch, from :func:`patch_cells`' output."""
        return np.bincount(cells[0], minlength=len(self.tracks))

    def _median_patch_events(self, cells) -> float:
        """Events in the median track's patch."""
        return float(np.median(self._patch_events(cells)))

    def _substeps(self, window_us: int, t_us_events: np.ndarray, cells) -> int:
        """Network steps for a window: enough that each sees at most ``max_step_motion_px`` of
        image motion at the speed of the last step, at most ``MAX_SUBSTEPS``, and no more than
        leave about ``min_patch_events`` events in the median patch of each (the window's
        median count over the steps: slow motion lengthens windows for those events, and
        splitting must not undo it). 1 when off, before any step, or when the events are not
        in time order."""
        c, limit_px = self.config, step_motion_limit_px(self.config, self.width)
        if limit_px is None or self._speed_px_per_us <= 0 or window_us <= 1:
            return 1
        motion_px = self._speed_px_per_us * window_us
        n = int(min(np.ceil(motion_px / limit_px), MAX_SUBSTEPS, window_us))
        if n > 1 and c.min_patch_events:
            n = min(n, int(self._median_patch_events(cells) // c.min_patch_events))
        if n > 1 and np.any(np.diff(t_us_events) < 0):
            return 1
        return max(n, 1)

    def _advance_split(self, x, y, t_us_events, p, t0_us: int, t1_us: int, cells) -> None:
        """Advance through [t0_us, t1_us) in one network step, or, at fast motion, in equal
        shorter ones (:meth:`_substeps`), each on its own events and patches."""
        n = self._substeps(t1_us - t0_us, t_us_events, cells)
        if n == 1:
            self._advance(t_us_events, p, t0_us, t1_us, cells)
            return
        bounds = np.linspace(t0_us, t1_us, n + 1).round().astype(np.int64)
        cut = np.searchsorted(t_us_events, bounds[1:-1])
        starts, ends = np.concatenate([[0], cut]), np.concatenate([cut, [len(t_us_events)]])
        for a, b, ta, tb in zip(starts, ends, bounds[:-1], bounds[1:], strict=True):
            if not len(self.tracks):
                return
            sub = slice(int(a), int(b))
            sub_cells = patch_cells(x[sub], y[sub], self.tracks.patch_centres, PATCH, PATCH)
            self._advance(t_us_events[sub], p[sub], int(ta), int(tb), sub_cells)

    @torch.no_grad()
    def _advance(self, t_us_events, p, t0_us: int, t1_us: int, cells) -> None:
        """One network step on the events of [t0_us, t1_us), given their patch cells; tracks
        whose patch holds no event stay where they are, with their recurrent state."""
        t = self.tracks
        empty = self._patch_events(cells) == 0
        if empty.all():  # a sub-step without events (a split window)
            self._record(t1_us)
            return
        patches = sbt_max_from_cells(
            cells, t_us_events, p, t0_us, t1_us, len(t), (PATCH, PATCH), self.config.num_bins
        )
        events = torch.from_numpy(patches).to(self.device)
        with inference_precision(self.config.precision, self.device):
            delta, state = self.net(t.template, events, t.state)
        state = state.float()  # carried between steps in float32 whatever tracker.precision
        t.state = _keep_rows(state, t.state, empty) if empty.any() else state
        delta = delta.float().cpu().numpy().astype(np.float64)
        delta[empty] = 0.0
        new = t.uv + delta
        moved = np.linalg.norm(delta, axis=1)
        ok = (moved <= self.config.max_step_px) & self._inside(new)
        if (ok & ~empty).any():
            speed = float(np.median(moved[ok & ~empty])) / max(t1_us - t0_us, 1)
            self._speed_px_per_us = speed
        t.uv = new
        self._keep(ok)  # a rejected step (too large, off the image) is not recorded
        self._record(t1_us)

    def frame(self, image: np.ndarray, t_us: int, offset_fn=None) -> None:
        """A new frame (frame plane): in hybrid mode, KLT refines the event predictions.

        ``offset_fn(frame_positions (N, 2)) -> offsets (N, 2)``: the tracks' new frame-plane
        offsets at this frame, from their (refined) frame positions (the disparity changed); a
        track whose new offset is NaN keeps its previous one.
        """
        self.flush()
        self._unconfirmed = np.zeros(0, np.int64)
        t = self.tracks
        if not len(t):
            self._frame = image
            return
        frame_uv = t.uv + t.offset
        if self.config.mode == TrackMode.hybrid and self._frame is not None:
            previous = np.array([self._position_at_last_frame(k) for k in t.ids])
            # KLT from the event prediction; plain pyramidal KLT (from no motion) only where
            # that fails its forward-backward check; where neither passes, the event
            # prediction stays. On a repeating texture plain KLT locks on the nearest copy
            # and passes the check as well as the right match does, so the check cannot choose
            # between the two (docs/benchmarks.md, "KLT at frames").
            refined, ok, _ = klt.track(self._frame, image, previous, self.config, initial=frame_uv)
            retry = np.flatnonzero(~ok)
            if len(retry):
                plain, ok_p, _ = klt.track(self._frame, image, previous[retry], self.config)
                refined[retry[ok_p]] = plain[ok_p]
                ok[retry[ok_p]] = True
            frame_uv = np.where(ok[:, None], refined.astype(np.float64), frame_uv)
            self._unconfirmed = t.ids[~ok]
        if offset_fn is not None:
            offset = np.asarray(offset_fn(frame_uv), np.float64).reshape(-1, 2)
            known = np.isfinite(offset).all(axis=1)
            t.offset = np.where(known[:, None], offset, t.offset)
        centres = t.patch_centres
        t.uv = frame_uv - t.offset
        # the network's patches stay on its own chain of positions: re-centred on the
        # corrected ones, its first step sees the content jump back by the correction (its
        # recurrent state remembers the old patches) and all but cancels the motion, so
        # every step until the next frame lagged by about one step's motion
        shift = centres - t.uv
        limit_px = patch_shift_limit_px(self.config, self.width)
        far = ~(np.linalg.norm(shift, axis=1) <= limit_px)  # NaN: far
        t.patch_shift = np.where(far[:, None], 0.0, shift)
        self._record(t_us, replace=True)
        self._frame = image
        self._frame_positions = {int(k): p.copy() for k, p in zip(t.ids, frame_uv, strict=True)}

    def confirmed_at_last_frame(self, ids: np.ndarray) -> np.ndarray | None:
        """(N,) bool: whether KLT confirmed each track's position at the last frame (False:
        it kept its event prediction; a track started at or after that frame, or at a frame
        where no KLT ran (the first), counts as confirmed); None in ``events`` mode, where no
        KLT runs."""
        if self.config.mode != TrackMode.hybrid:
            return None
        return ~np.isin(ids, self._unconfirmed)

    def _position_at_last_frame(self, track_id: int) -> np.ndarray:
        return self._frame_positions[int(track_id)]

    def _inside(self, uv: np.ndarray) -> np.ndarray:
        return inside_image(uv, (self.width, self.height))

    def _record(self, t_us: int, replace: bool = False) -> None:
        if not self.record_history:
            return
        for k, p in zip(self.tracks.ids.tolist(), self.tracks.uv, strict=True):
            hist = self.history[k]
            if replace and hist and hist[-1][0] == t_us:
                hist[-1] = (t_us, p.copy())
            else:
                hist.append((t_us, p.copy()))

    def _keep(self, ok: np.ndarray) -> None:
        t = self.tracks
        if ok.all():
            return
        keep = torch.from_numpy(ok).to(self.device)
        t.ids, t.uv, t.offset = t.ids[ok], t.uv[ok], t.offset[ok]
        t.patch_shift = t.patch_shift[ok]
        t.template = tuple(a[keep] for a in t.template)
        if t.state is not None:
            t.state = t.state.select(keep)


@dataclass
class _PendingEvents:
    """Event windows held back for a longer network step (bounded by ``max_window_us``):
    their events (x, y, t_us, p) joined, and the span they cover."""

    events: tuple[np.ndarray, ...] | None = None
    t0_us: int | None = None
    t1_us: int | None = None

    def hold(self, x, y, t_us, p, t0_us: int, t1_us: int) -> None:
        self.events, self.t0_us, self.t1_us = (x, y, t_us, p), t0_us, t1_us

    def join(self, x, y, t_us, p, t0_us: int):
        """The held events followed by these: (x, y, t_us, p, window start); empties."""
        held, start, _ = self.take()
        if held is None:
            return x, y, t_us, p, t0_us
        joined = (
            np.concatenate([np.asarray(a), np.asarray(b)])
            for a, b in zip(held, (x, y, t_us, p), strict=True)
        )
        return (*joined, start)

    def take(self):
        """(held events or None, t0_us, t1_us), and forget them."""
        out = (self.events, self.t0_us, self.t1_us)
        self.events, self.t0_us, self.t1_us = None, None, None
        return out


def _keep_rows(new: TrackerState, old: TrackerState | None, rows: np.ndarray) -> TrackerState:
    """``new`` with the tracks at ``rows`` ((N,) bool) back at their ``old`` state (a track's
    first step has none: then it keeps the new one)."""
    if old is None or old.lstm is None or new.lstm is None:
        return new
    keep = torch.from_numpy(rows).to(new.lstm[0].device)

    def pick(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.where(keep.view(-1, *([1] * (a.dim() - 1))), b.to(a.dtype), a)

    lstm = (pick(new.lstm[0], old.lstm[0]), pick(new.lstm[1], old.lstm[1]))
    attention = new.attention
    if attention is not None and old.attention is not None:
        attention = pick(attention, old.attention)
    return TrackerState(lstm, attention)


def _grow_state(state: TrackerState | None, n: int) -> TrackerState | None:
    """Append zero states for ``n`` new tracks (None stays None: all tracks start fresh)."""
    if state is None or state.lstm is None:
        return state
    h, c = state.lstm
    zeros = h.new_zeros(n, *h.shape[1:])
    attention = state.attention
    att_zeros = attention.new_zeros(n, attention.shape[1])
    return TrackerState(
        (torch.cat([h, zeros]), torch.cat([c, zeros.clone()])), torch.cat([attention, att_zeros])
    )
