"""Pyramidal Lucas-Kanade (OpenCV) with a forward-backward check.

``track(prev, next, points, config, initial=None)`` follows (N, 2) points from one frame to the
next. ``initial`` is a first guess per point (the hybrid tracker passes the event network's
prediction); a point is kept when KLT converged both ways and the forward-backward error is
under ``klt_fb_threshold_px``.
"""

from __future__ import annotations

import cv2
import numpy as np

from evvo.config import TrackerConfig

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def track(
    prev: np.ndarray,
    nxt: np.ndarray,
    points: np.ndarray,
    config: TrackerConfig,
    initial: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KLT from ``prev`` to ``nxt`` ((H, W) uint8).

    Returns:
        positions (N, 2) float32 in ``nxt``, ok (N,) bool, forward-backward error (N,) px.
    """
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, np.float32)
    win = (config.klt_window_px, config.klt_window_px)
    flags = 0
    guess = None
    if initial is not None:
        guess = np.ascontiguousarray(initial, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(
        prev,
        nxt,
        pts,
        guess,
        winSize=win,
        maxLevel=config.klt_levels,
        criteria=_CRITERIA,
        flags=flags,
    )
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(
        nxt,
        prev,
        fwd,
        pts.copy(),
        winSize=win,
        maxLevel=config.klt_levels,
        criteria=_CRITERIA,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
    h, w = nxt.shape[:2]
    out = fwd.reshape(-1, 2)
    inside = (out[:, 0] >= 0) & (out[:, 0] <= w - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h - 1)
    ok = (st_f.ravel() == 1) & (st_b.ravel() == 1) & (fb < config.klt_fb_threshold_px) & inside
    return out.astype(np.float32), ok, fb.astype(np.float32)
