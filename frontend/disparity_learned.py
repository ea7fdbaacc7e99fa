"""Inputs of the learned disparity network and the matcher the pipeline uses.

Canonical orientation: the disparity axis runs down the rows and disparity grows with the row,
whatever the rig (``v`` axis with the frame camera above on M3ED, or ``u`` side by side), so one
network serves every geometry: the patches are transposed for a ``u`` axis and flipped for a
negative disparity sign.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

from evvo.frontend.events import patch_event_counts, sbt_max_patches
from evvo.frontend.weights import inference_precision
from evvo.sequence.rectify import DisparityAxis

log = logging.getLogger(__name__)


def _canonical(a: np.ndarray, axis: DisparityAxis, sign: int) -> np.ndarray:
    """(N, C, H, W) patches in image orientation -> disparity axis down the rows, growing."""
    if axis == DisparityAxis.u:
        a = np.swapaxes(a, -1, -2)
    if sign < 0:
        a = a[..., ::-1, :]
    return np.ascontiguousarray(a)


def strip_geometry(
    uv_frame_rect: np.ndarray,
    axis: DisparityAxis,
    sign: int,
    d_min: float,
    margin: int = 0,
    patch: int = 31,
) -> tuple[np.ndarray, tuple[int, int]]:
    """Centres (N, 2) of the event strips (2 ``patch`` + 2 ``margin`` rows along the axis, ``patch``
    across) of features at rectified frame positions (N, 2), and the strip's (rows, cols) in
    image orientation."""
    centre = np.asarray(uv_frame_rect, np.float64).reshape(-1, 2).copy()
    centre[:, int(axis)] += sign * (d_min + patch / 2)
    rows = 2 * patch + 2 * margin
    return centre, ((rows, patch) if axis == DisparityAxis.v else (patch, rows))


def disparity_inputs(
    frame_rect: np.ndarray,
    events_xy_rect: np.ndarray,
    t_us: np.ndarray,
    p: np.ndarray,
    t0_us: int,
    t1_us: int,
    uv_frame_rect: np.ndarray,
    axis: DisparityAxis,
    sign: int,
    d_min: float,
    num_bins: int = 5,
    margin: int = 0,
    patch: int = 31,
) -> tuple[np.ndarray, np.ndarray]:
    """Template (N, 3, P, P) and event strip (N, 2B, 2P + 2 margin, P), float32, canonical, for
    the network's template side P = ``patch`` (31 in the ``cpu`` preset, 63 in ``paper``).

    The strip covers event-image positions ``f + sign * (d_min + k)`` for the template's centre
    ``f``, k in [-P / 2 - margin, 3P / 2 + margin) (P = 31: [-15.5, 46.5)): every template-size
    window with disparity in [d_min, d_min + P), and ``margin`` rows more at each end (training
    crops them to shift the disparity range).
    """
    uv = np.asarray(uv_frame_rect, np.float64).reshape(-1, 2)
    n = len(uv)
    h, w = frame_rect.shape
    patches = (
        np.stack(
            [cv2.getRectSubPix(frame_rect, (patch, patch), (float(u), float(v))) for u, v in uv]
        )
        if n
        else np.zeros((0, patch, patch), np.uint8)
    )
    offsets = np.arange(patch) - (patch - 1) / 2
    gx = (uv[:, 0, None, None] + offsets[None, None, :]) / w - 0.5
    gy = (uv[:, 1, None, None] + offsets[None, :, None]) / h - 0.5
    # coordinate channels across, then along the disparity axis (as in training, on a v-axis
    # rig: u, v), so that they keep their meaning after _canonical turns a u-axis pair
    across, along = (gx, gy) if axis == DisparityAxis.v else (gy, gx)
    template = np.stack(
        [patches.astype(np.float32) / 255.0, *np.broadcast_arrays(across, along)], axis=1
    ).astype(np.float32)
    centre, shape = strip_geometry(uv, axis, sign, d_min, margin, patch)
    x = events_xy_rect[:, 0] if len(events_xy_rect) else np.zeros(0)
    y = events_xy_rect[:, 1] if len(events_xy_rect) else np.zeros(0)
    strip = sbt_max_patches(x, y, t_us, p, t0_us, t1_us, centre, shape, num_bins)
    return _canonical(template, axis, sign), _canonical(strip, axis, sign)


# The focal length the learned module works at, near its training sequences' (the demo
# preset's rectified 280 px), so that its 31 px patches and [0, 31) px disparity range cover
# about the view and the disparities it was trained on. On three m3ed-preset sequences (a
# rectified focal length of 1080 px) the pair downsampled 3x had the smallest disparity error
# (mean MAE 4.5 px, against 18.2 at full resolution, 6.8 at 2x, 5.7 at 4x): 2x was as good
# far away but broke on near points (over 40 px), and the odometry of 2x and 3x was alike
# (docs/benchmarks.md, "Disparity at full resolution").
WORKING_FOCAL_PX = 360.0


def downsample_factor(focal_px: float, configured: int | None = None) -> int:
    """How much the learned module downsamples a rectified pair of focal length ``focal_px``:
    ``configured``, else the integer nearest ``focal_px / WORKING_FOCAL_PX``, at least 1 (1
    on the demo preset's 280 px, 3 at M3ED's 1030-1100 px)."""
    if configured is not None:
        return int(configured)
    return max(1, round(focal_px / WORKING_FOCAL_PX))


def downsampled(uv: np.ndarray, factor: int) -> np.ndarray:
    """Pixel positions (N, 2) in an image downsampled by ``factor`` (block-averaged): a
    full-resolution position ``i`` maps to ``(i + 0.5) / factor - 0.5``, so block ``j`` (pixels
    ``factor j`` to ``factor j + factor - 1``) is centred at ``j``."""
    return (np.asarray(uv, np.float64) + 0.5) / factor - 0.5 if factor > 1 else uv


def downsample_image(image: np.ndarray, factor: int) -> np.ndarray:
    """Block average (INTER_AREA) of an image (H, W) cropped to multiples of ``factor``."""
    if factor == 1:
        return image
    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    return cv2.resize(image[:h, :w], (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def starts_inside(stream, t_us: int, window_us: int) -> bool:
    """Whether the event stream starts inside ``(t_us - window_us, t_us]``: a frame at ``t_us``
    with no full window before it (the first frames of a recording that begins with a frame, as
    the simulator's do)."""
    return t_us - window_us < stream.t_first_us <= t_us


def events_before(
    stream, t_us: int, window_us: int, mirror: bool = False
) -> tuple[np.ndarray, ...]:
    """The events (x, y, t, p) of ``stream`` in ``[t_us - window_us, t_us)``, times sorted.

    With ``mirror`` (for a frame with no full window before it, :func:`starts_inside`), the
    events of ``[t_us, t_us + window_us)`` instead, mirrored in time (``t' = 2 t_us - 1 - t``,
    order reversed, polarity flipped: a brightness increase seen backwards is a decrease). They
    show the same edges converging on their positions at ``t_us`` from the other side, so the
    frame gets a disparity (and its tracks a landmark) from its first frame on, instead of a map
    that starts one or two frames late at a pose it cannot know.
    """
    if not mirror:
        w = stream.read(max(t_us - window_us, 0), t_us)
        return w.x, w.y, w.t_us, w.p
    w = stream.read(t_us, t_us + window_us)
    flip = slice(None, None, -1)
    return w.x[flip], w.y[flip], 2 * t_us - 1 - w.t_us[flip], (1 - w.p[flip]).astype(w.p.dtype)


class LearnedMatcher:
    """Disparity of features at a frame: events of the window before it, one batched forward.

    The network sees the rectified pair downsampled by ``disparity.learned_downsample`` (by
    default :func:`downsample_factor`: 3 at M3ED's 1280 px, 1 on the demo preset), and its
    disparities and sigmas are scaled back to the full-resolution pixels. On a downsampled pair
    with ``disparity.learned_refine``, a second network (the refining one, trained for it by
    ``refine_centre_px`` in the training config) looks again at full resolution, its strip
    placed so that the coarse answer falls at the centre it was trained for, and its answer and
    sigma are the ones returned.

    The window is the one the network was trained on (20 ms), made longer (doubled, up to
    ``disparity.max_event_window_us``) while the median strip of the frame's features holds
    fewer than ``disparity.min_strip_events`` events (off by default: on the tuning sequences
    it did not help consistently; docs/benchmarks.md). The SBT-Max bins are normalised by the
    window, so a longer window at slow motion looks like the trained window at normal speed
    (as for the tracker's slow-motion steps).

    The near check (``disparity.near_check_min_px``, on by default) runs the classical matcher
    at the same features, its search reaching ``near_check_search_px``; where it finds a near
    surface with a good score that the learned answer misses, the answer is NaN, unless the
    classical score at the learned answer is within ``near_check_min_margin`` of its best
    (:meth:`_checked_near`; ``num_checked`` / ``num_vetoed`` count the features).
    """

    def __init__(self, seq, config, rect):
        from evvo.frontend.disparity_classical import NARROW_EVENT_WINDOW_US
        from evvo.frontend.weights import (
            inference_device,
            load_disparity_weights,
            load_refine_weights,
            refines,
        )

        self.rect = rect
        self.config = config.disparity
        self.device = inference_device(config.tracker)
        self.precision = config.tracker.precision  # of both networks
        self.downsample = downsample_factor(rect.focal_px, self.config.learned_downsample)
        self.net = load_disparity_weights(config.disparity, self.device, self.downsample)
        # weights that do not record their window predate the record: trained on 20 ms
        self.window_us = getattr(self.net, "trained_window_us", None) or (
            self.config.event_window_us or NARROW_EVENT_WINDOW_US
        )
        # px of the image the net sees; below its trained start by learned_strip_offset_px
        self.d_min = getattr(self.net, "trained_d_min", 0.0) - self.config.learned_strip_offset_px
        self.events = seq.events(config.data.event_camera)
        trained = getattr(self.net, "trained_downsample", 1)
        report = log.warning if trained != self.downsample else log.info
        if self.downsample > 1 or trained > 1:
            report(
                "learned disparity on the rectified pair downsampled %dx (the network was "
                "trained at %dx)",
                self.downsample,
                trained,
            )
        self.refine_net = None
        if refines(self.config, self.downsample):
            self.refine_net = load_refine_weights(config.disparity, self.device, self.window_us)
            log.info(
                "learned disparity refined at full resolution (coarse answer at %.1f px of "
                "the refining network's range)",
                self.refine_net.trained_refine_centre_px,
            )
        self.near_check = None
        if self.config.near_check_min_px is not None:
            from evvo.frontend.disparity_classical import ClassicalMatcher

            search = {"max_disparity_px": self.config.near_check_search_px}
            wide = config.model_copy(update={"disparity": self.config.model_copy(update=search)})
            self.near_check = ClassicalMatcher(seq, wide, rect)
        self.num_checked = self.num_vetoed = 0  # features the near check saw / left without
        # the last call's check, (N,) each: learned answer, classical answer, its score, the
        # classical score at the learned answer (None: no check in that call)
        self.last_check: dict[str, np.ndarray] | None = None
        # (frame time, {factor: (image the network sees, its events (xy, t, p))})
        self._cache: tuple[int, dict[int, tuple]] | None = None

    @torch.no_grad()
    def __call__(self, frame, uv_frame_rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(disparity (N,) px, its sigma (N,) px) of rectified frame positions (N, 2), all in
        full-resolution pixels: the sigma from the network's uncertainty head
        (``learned_sigma_scale * sqrt(2) * k b``), else ``k * learned_sigma_px``, for the
        downsampling factor k of the pass that answered (1 for the refining pass)."""
        n, k = len(uv_frame_rect), self.downsample
        self.last_check = None
        if n == 0:
            return np.zeros(0), np.zeros(0)
        if not self._mirrors(frame.t_us) and frame.t_us - self.window_us < 0:
            return np.full(n, np.nan), np.full(n, np.nan)  # no full event window before it
        d, scale_px = self._predict(self.net, frame, uv_frame_rect, k, self.d_min)
        if self.refine_net is not None:
            k = 1
            centre = self.refine_net.trained_refine_centre_px
            coarse = np.isfinite(d)
            # the coarse answer at the trained centre (no answer: no events, stays NaN)
            d_min = np.where(coarse, np.maximum(0.0, d - centre), 0.0)
            d, scale_px = self._predict(self.refine_net, frame, uv_frame_rect, k, d_min)
            d = np.where(coarse, d, np.nan)
        if self.near_check is not None:
            d = self._checked_near(frame, uv_frame_rect, d)
        if scale_px is None:
            return d, np.full(n, k * self.config.learned_sigma_px)
        return d, self.config.learned_sigma_scale * np.sqrt(2.0) * scale_px

    def _checked_near(self, frame, uv_frame_rect: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The learned disparities (N,) px, NaN where the classical matcher finds a near
        surface (``near_check_min_px``, ``near_check_min_score``) that the learned answer
        misses by more than ``near_check_max_diff_px``, and where the classical ZNCC score at
        the learned disparity is more than ``near_check_min_margin`` below its best (a
        learned answer the classical matcher also finds plausible stands)."""
        c = self.config
        frame_rect = self._level(frame, 1)[0]  # rectified by the forward pass already
        d_classical, score, score_at_learned = self.near_check.scored(
            frame, uv_frame_rect, frame_rect, at_disparity_px=d
        )
        with np.errstate(invalid="ignore"):
            veto = (
                (d_classical >= c.near_check_min_px)
                & (score >= c.near_check_min_score)
                & ~(np.abs(d - d_classical) <= c.near_check_max_diff_px)
            )
            if c.near_check_min_margin is not None:
                veto &= ~(score_at_learned >= score - c.near_check_min_margin)
        answered = np.isfinite(d)  # no learned answer (no events): nothing to check
        veto &= answered
        self.num_checked += int(answered.sum())
        self.num_vetoed += int(veto.sum())
        self.last_check = {
            "learned_px": d.copy(),
            "classical_px": d_classical,
            "score": score,
            "score_at_learned": score_at_learned,
        }
        if veto.any():
            log.debug(
                "near check at %d us: %d of %d disparities left out",
                frame.t_us,
                int(veto.sum()),
                len(d),
            )
        return np.where(veto, np.nan, d)

    def counts(self) -> dict[str, int]:
        """The near check's counts so far (``run.json``); empty when it is off."""
        if self.near_check is None:
            return {}
        return {"near_check_measured": self.num_checked, "near_check_left_out": self.num_vetoed}

    def _predict(
        self, net, frame, uv_frame_rect: np.ndarray, k: int, d_min: float | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One forward of ``net`` on the pair downsampled ``k`` x, strips starting at ``d_min``
        (scalar or (N,), px of that image): (disparity (N,), error scale b (N,) or None), in
        full-resolution px; NaN where the strip holds no event (nothing to match: the network
        would answer anyway, as the classical matcher does not)."""
        image, events = self._level(frame, k)
        uv = downsampled(uv_frame_rect, k)
        xy, t, p, t0 = self._window(frame.t_us, uv, d_min, net.patch, *events)
        template, strip = disparity_inputs(
            image,
            xy,
            t,
            p,
            t0,
            frame.t_us,
            uv,
            self.rect.axis,
            self.rect.disparity_sign,
            d_min,
            net.num_bins,
            patch=net.patch,
        )
        with inference_precision(self.precision, self.device):
            out, scale = net.predict(
                torch.from_numpy(template).to(self.device),
                torch.from_numpy(strip).to(self.device),
            )
        d = k * (d_min + out.float().cpu().numpy().astype(np.float64))
        no_events = ~strip.reshape(len(strip), -1).any(axis=1)
        d[no_events] = np.nan
        if scale is None:
            return d, None
        scale_px = k * scale.float().cpu().numpy().astype(np.float64)
        scale_px[no_events] = np.nan
        return d, scale_px

    def _mirrors(self, t_us: int) -> bool:
        """Whether the frame at ``t_us`` sees the mirrored window after it (no full trained
        window before it, ``disparity.mirror_first_window``)."""
        return self.config.mirror_first_window and starts_inside(self.events, t_us, self.window_us)

    def _level(self, frame, k: int) -> tuple[np.ndarray, tuple]:
        """The rectified frame and the rectified events (xy float32 (M, 2), t, p) of the longest
        window before it, downsampled ``k`` x; rectified once per frame, cached per factor."""
        if self._cache is None or self._cache[0] != frame.t_us:
            longest = self.window_us
            if self.config.min_strip_events > 0:
                longest = max(longest, self.config.max_event_window_us)
            x, y, t, p = events_before(self.events, frame.t_us, longest, self._mirrors(frame.t_us))
            xy = self.rect.event.rectify_events(x, y)
            image = self.rect.frame.rectify_image(frame.image)
            self._cache = (frame.t_us, {1: (image, (xy, t, p))})
        levels = self._cache[1]
        if k not in levels:
            image, (xy, t, p) = levels[1]
            xy_k = downsampled(xy, k).astype(np.float32, copy=False)
            levels[k] = (downsample_image(image, k), (xy_k, t, p))
        return levels[k]

    def _window(self, t_us: int, uv_frame_rect: np.ndarray, d_min, patch: int, xy, t, p) -> tuple:
        """The events (rectified xy (M, 2), t (M,), p (M,)) of the window before ``t_us`` for
        these features, and its start: the trained window, doubled while their median strip
        (starting at ``d_min``) holds fewer than ``min_strip_events`` events. Positions
        (features and events) are in the image the network sees (downsampled)."""
        c = self.config
        window = self.window_us
        mirrored = self._mirrors(t_us)

        def start(window_us: int) -> int:  # mirrored times may start before 0
            return t_us - window_us if mirrored else max(t_us - window_us, 0)

        if c.min_strip_events == 0:  # the trained window: the cache holds just that
            return xy, t, p, start(window)
        centre, shape = strip_geometry(
            uv_frame_rect,
            self.rect.axis,
            self.rect.disparity_sign,
            d_min,
            patch=patch,
        )
        while True:
            t0 = start(window)
            lo = int(np.searchsorted(t, t0))
            if window >= c.max_event_window_us or (lo == 0 if mirrored else t0 == 0):
                break  # as long as it may be, or nothing earlier to add
            counts = patch_event_counts(xy[lo:, 0], xy[lo:, 1], centre, shape)
            if np.median(counts) >= c.min_strip_events:
                break
            window = min(2 * window, c.max_event_window_us)
        return xy[lo:], t[lo:], p[lo:], t0
