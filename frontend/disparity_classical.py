"""Classical sparse disparity between the frame camera and the event camera (the baseline).

Events fire where brightness changes, that is where the image has gradient, so the frame
patch's gradient magnitude (of log intensity) is matched against an event-count image of the
rectified event camera by zero-normalised cross-correlation (``cv2.matchTemplate``,
``TM_CCOEFF_NORMED``) at every integer disparity along the epipolar axis, refined to sub-pixel by
a parabola through the best score and its neighbours. A match whose score is under
``classical_min_score`` gives NaN.
"""

from __future__ import annotations

import cv2
import numpy as np

from evvo.config import DisparityConfig, EvvoConfig
from evvo.frontend.features import by_image_width
from evvo.sequence.rectify import DisparityAxis, StereoRectification

# the default of ``disparity.event_window_us`` (null) below / from WIDE_IMAGE_PX of rectified
# width: at M3ED's 1280 px the image moves about four times as many pixels in the same time,
# and 20 ms of events smear an edge over several pixels (docs/benchmarks.md, "Classical
# disparity: a shorter event window at M3ED's resolution")
NARROW_EVENT_WINDOW_US = 20_000
WIDE_EVENT_WINDOW_US = 2_000


def event_window_us(config: DisparityConfig, width_px: int) -> int:
    """The event window before a frame the classical matcher uses, us: ``config.event_window_us``,
    else :data:`NARROW_EVENT_WINDOW_US` for a rectified pair ``width_px`` wide below
    :data:`~evvo.frontend.features.WIDE_IMAGE_PX`, :data:`WIDE_EVENT_WINDOW_US` from it."""
    return by_image_width(
        config.event_window_us, width_px, NARROW_EVENT_WINDOW_US, WIDE_EVENT_WINDOW_US
    )


def gradient_image(frame_rect: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude of the log intensity of a rectified uint8 frame."""
    log_i = np.log(frame_rect.astype(np.float32) + 8.0)
    gx = cv2.Sobel(log_i, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(log_i, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.GaussianBlur(np.hypot(gx, gy), (0, 0), 1.0)


def event_count_image(xy_rect: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 count of rectified events (N, 2) per pixel, lightly blurred."""
    w, h = size
    img = np.zeros((h, w), np.float32)
    if len(xy_rect):
        col = np.round(xy_rect[:, 0]).astype(np.int64)
        row = np.round(xy_rect[:, 1]).astype(np.int64)
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        counts = np.bincount(row[ok] * w + col[ok], minlength=h * w)  # faster than add.at
        img = counts.reshape(h, w).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def match_disparity(
    gradient: np.ndarray,
    events: np.ndarray,
    uv_frame_rect: np.ndarray,
    rect: StereoRectification,
    config: DisparityConfig,
    at_disparity_px: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Disparity (N,) px and ZNCC score (N,) of features at (N, 2) rectified frame positions;
    with ``at_disparity_px`` (N,) also the score (N,) at those disparities (nearest integer;
    NaN outside the searched range or where there is no match)."""
    n = len(uv_frame_rect)
    disparity = np.full(n, np.nan)
    score = np.full(n, np.nan)
    score_at = np.full(n, np.nan)
    p = config.classical_patch_px
    d_lo = int(np.floor(config.min_disparity_px))
    d_hi = int(np.ceil(config.max_disparity_px))
    length = p + d_hi - d_lo
    along_u = rect.axis == DisparityAxis.u
    sign = rect.disparity_sign
    for i, (u, v) in enumerate(np.asarray(uv_frame_rect, np.float64)):
        template = cv2.getRectSubPix(gradient, (p, p), (float(u), float(v)))
        if template.std() < 1e-6:
            continue  # no texture: nothing to match
        # the strip of event-image positions u + sign * d, d in [d_lo, d_hi], along the axis
        mid = d_lo + (d_hi - d_lo) / 2.0
        centre = (u + sign * mid, v) if along_u else (u, v + sign * mid)
        strip_size = (length, p) if along_u else (p, length)
        strip = cv2.getRectSubPix(events, strip_size, (float(centre[0]), float(centre[1])))
        if strip.std() < 1e-6:
            continue  # no events there
        scores = cv2.matchTemplate(strip, template, cv2.TM_CCOEFF_NORMED).ravel()
        if sign < 0:
            scores = scores[::-1]  # index k <-> disparity d_lo + k
        if at_disparity_px is not None and np.isfinite(at_disparity_px[i]):
            j = int(np.round(at_disparity_px[i])) - d_lo
            if 0 <= j < len(scores):
                score_at[i] = float(scores[j])
        k = int(np.argmax(scores))
        offset = 0.0
        if 0 < k < len(scores) - 1:
            a, b, c = scores[k - 1], scores[k], scores[k + 1]
            denom = a - 2 * b + c
            if denom < 0:
                offset = float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
        disparity[i] = d_lo + k + offset
        score[i] = float(scores[k])
    low = ~(score >= config.classical_min_score)
    disparity[low] = np.nan
    return (disparity, score) if at_disparity_px is None else (disparity, score, score_at)


class ClassicalMatcher:
    """Disparity of features at a frame from the frame and the events before it (ZNCC)."""

    def __init__(self, seq, config: EvvoConfig, rect: StereoRectification):
        self.rect = rect
        self.config = config.disparity
        self.window_us = event_window_us(self.config, rect.size[0])
        self.events = seq.events(config.data.event_camera)
        self._cache: tuple[int, np.ndarray, np.ndarray] | None = None

    def __call__(self, frame, uv_frame_rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(disparity (N,) px, its sigma (N,) px: ``classical_sigma_px``)."""
        d, _ = self.scored(frame, uv_frame_rect)
        return d, np.full(len(d), self.config.classical_sigma_px)

    def scored(
        self,
        frame,
        uv_frame_rect: np.ndarray,
        frame_rect: np.ndarray | None = None,
        at_disparity_px: np.ndarray | None = None,
    ) -> tuple[np.ndarray, ...]:
        """(disparity (N,) px, NaN under ``classical_min_score``; ZNCC score (N,)) of
        rectified frame positions (N, 2), and with ``at_disparity_px`` (N,) the score there
        too (:func:`match_disparity`); the frame's images are built once per frame, from
        ``frame_rect`` when the caller has rectified the frame already."""
        if self._cache is None or self._cache[0] != frame.t_us:
            w = self.events.read(max(0, frame.t_us - self.window_us), frame.t_us)
            xy = self.rect.event.rectify_events(w.x, w.y)
            if frame_rect is None:
                frame_rect = self.rect.frame.rectify_image(frame.image)
            grad = gradient_image(frame_rect)
            self._cache = (frame.t_us, grad, event_count_image(xy, self.rect.size))
        _, grad, events = self._cache
        return match_disparity(grad, events, uv_frame_rect, self.rect, self.config, at_disparity_px)
