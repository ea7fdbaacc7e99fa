"""Depth for new landmarks: where each feature's 3D point starts.

``gt`` depth on simulated sequences comes with the GT tracks; for other trackers (and on real
M3ED files, whose depth GT is lidar) it is looked up in the event camera's GT depth maps: the
feature's ray in its camera is sampled at candidate depths, moved with the GT poses into the
event camera at the depth map's time, and the first depth where the ray meets the mapped surface
is interpolated between the bracketing candidates; it must lie on the mapped surface (not on a
jump at an occluding edge), else NaN. A real M3ED map is lidar, data at under 1 % of its
pixels: there a pixel without data takes its nearest sample within ``disparity.gt_fill_px``
where the samples around it lie on one surface (:func:`fill_sparse_depth`; a filled depth can
be off by up to 10 % on a slanted surface, more than ``gt_relative_sigma``); a dense simulated
map is read as it is. The learned
and classical disparity modules give depth as ``f * baseline / disparity``.
"""

from __future__ import annotations

import cv2
import numpy as np

from evvo.backend.geometry import transform_points
from evvo.config import DisparityMethod, EvvoConfig
from evvo.errors import ConfigError, GroundTruthError
from evvo.frontend.track_sources import TrackStep
from evvo.sequence.calib import invert_se3
from evvo.sequence.m3ed import Sequence

CANDIDATES_M = np.geomspace(0.2, 200.0, 160)
SURFACE_TOLERANCE = 0.02  # relative: a crossing off the surface is a depth edge
FILL_SPREAD = 0.1  # relative: a sparse map's window with more depth spread holds an edge
SPARSE_MAP_FRACTION = 0.5  # a map with data at fewer of its pixels is sparse (lidar): filled
# the camera of the GT depth maps and GT poses (M3ED's layout), whichever event camera runs
MAP_CAMERA = "prophesee/left"


class GTDepth:
    """GT depth per feature: from the GT tracks when given, else from the GT depth maps."""

    def __init__(self, seq: Sequence, config: EvvoConfig, poses=None):
        """``poses``: the poses to move rays into the depth maps with, an object with
        ``interpolate(t_us)`` and ``covers(t_us)`` like :class:`PoseGroundTruth` (default: the
        sequence's GT poses; ``eval-tracks --pipeline`` passes the simulation's exact ones)."""
        self.seq = seq
        self.relative_sigma = config.disparity.gt_relative_sigma
        self.fill_px = config.disparity.gt_fill_px
        self._depth = seq.depth_gt
        self._poses = seq.pose_gt if poses is None else poses
        self._cache: tuple[int, np.ndarray] | None = None

    def __call__(self, step: TrackStep, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m, sigma_m) of the features ``mask`` selects, along the camera's z."""
        if step.depth_m is not None:
            z = step.depth_m[mask].astype(np.float64)
        else:
            z = self.from_maps(step.camera, step.uv_px[mask], step.t_us)
        return z, self.relative_sigma * z

    def from_maps(self, camera: str, uv_px: np.ndarray, t_us: int) -> np.ndarray:
        """(N,) depth along ``camera``'s z of raw pixels (N, 2) at ``t_us``; NaN if not found."""
        if self._depth is None or self._poses is None:
            raise GroundTruthError(
                f"{self.seq.name}: --disparity gt needs {self.seq.paths.depth_gt.name}"
            )
        if len(uv_px) == 0:
            return np.zeros(0)
        ev = self.seq.calibration(MAP_CAMERA)
        cam = self.seq.calibration(camera)
        k = self._depth.index_nearest(t_us)
        t_map = int(self._depth.t_us[k])
        if not (self._poses.covers(np.array([t_us, t_map])).all()):
            return np.full(len(uv_px), np.nan)
        if self._cache is None or self._cache[0] != k:
            self._cache = (k, fill_sparse_depth(self._depth[k], self.fill_px))
        depth_map = self._cache[1]
        T_world_ev_t, T_world_ev_map = self._poses.interpolate(np.array([t_us, t_map]))
        T_ev_cam = self.seq.transform(MAP_CAMERA, camera)
        T_map_cam = invert_se3(T_world_ev_map) @ T_world_ev_t @ T_ev_cam
        rays = np.column_stack([cam.unproject(uv_px), np.ones(len(uv_px))])  # (N, 3), z = 1
        n, m = len(rays), len(CANDIDATES_M)
        p_cam = rays[:, None, :] * CANDIDATES_M[None, :, None]  # (N, M, 3)
        p_map = transform_points(T_map_cam, p_cam.reshape(-1, 3))
        uv_map = ev.project(p_map).reshape(n, m, 2)
        z_map = p_map[:, 2].reshape(n, m)
        surface = pixel_values(depth_map, uv_map, z_map)
        # in front of the surface the residual is > 0; its first sign change is the visible one
        residual = surface - z_map
        crossing = (residual[:, :-1] > 0) & (residual[:, 1:] <= 0)
        has = crossing.any(axis=1)
        j = np.argmax(crossing, axis=1)
        rows = np.arange(n)
        r0, r1 = residual[rows, j], residual[rows, j + 1]
        z0, z1 = CANDIDATES_M[j], CANDIDATES_M[j + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            z = z0 + (z1 - z0) * r0 / (r0 - r1)
        # the crossing must lie on the surface, not on a jump between two surfaces
        p_check = transform_points(T_map_cam, rays * z[:, None])
        check = pixel_values(depth_map, ev.project(p_check), p_check[:, 2])
        consistent = np.abs(check - p_check[:, 2]) <= SURFACE_TOLERANCE * p_check[:, 2]
        return np.where(has & consistent, z, np.nan)


def fill_sparse_depth(depth_m: np.ndarray, radius_px: int) -> np.ndarray:
    """``depth_m`` (H, W), if sparse (data at fewer than ``SPARSE_MAP_FRACTION`` of its
    pixels: a lidar map), with each pixel that has no data (not finite, or not > 0) given its
    nearest sample (OpenCV's labelled distance transform: nearest to a fraction of a pixel)
    within ``radius_px``, where the samples of the square window around it lie on one surface
    (spread at most ``FILL_SPREAD`` of the nearest): across an occluding edge, or where a
    lidar map shows background points through a foreground's gaps, it stays without data, as
    the ray's surface check leaves a dense map's edges. Pixels with data keep theirs; inf
    where there is none. A dense map (a simulated one, where only the sky may lack data)
    comes back as it is; ``radius_px`` 0: no fill."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if radius_px <= 0 or not valid.any() or valid.mean() >= SPARSE_MAP_FRACTION:
        return depth_m
    _, label = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
        labelType=cv2.DIST_LABEL_PIXEL,
    )  # fmt: skip
    samples = np.concatenate([[np.inf], depth_m[valid]]).astype(np.float32)  # raster order
    nearest = samples[label]
    rows, cols = np.nonzero(valid)
    row_of = np.concatenate([[0], rows])[label]
    col_of = np.concatenate([[0], cols])[label]
    grid_r, grid_c = np.indices(depth_m.shape)
    near = np.hypot(row_of - grid_r, col_of - grid_c) <= radius_px
    window = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    none = np.float32(1e30)  # finite: OpenCV's erosion pads with FLT_MAX, not inf
    lo = cv2.erode(np.where(valid, depth_m, none).astype(np.float32), window)
    hi = cv2.dilate(np.where(valid, depth_m, 0).astype(np.float32), window)
    one_surface = hi <= lo * (1 + FILL_SPREAD)
    filled = np.where(near & one_surface, nearest, np.float32(np.inf))
    return np.where(valid, depth_m, filled).astype(np.float32)


def pixel_values(image: np.ndarray, uv: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """Values of ``image`` (H, W) at the nearest pixels of ``uv`` (..., 2); NaN outside, where
    the value is not finite (a depth map's inf: no data) or where ``z`` (...) is not > 0 (a
    point behind the camera)."""
    col = np.round(uv[..., 0])
    row = np.round(uv[..., 1])
    h, w = image.shape
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    if z is not None:
        inside &= z > 0
    out = np.full(col.shape, np.nan)
    out[inside] = image[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    out[~np.isfinite(out)] = np.nan
    return out


class GTDisparity:
    """GT disparity (px) of rectified positions in either camera of the pair, from the GT
    depth maps: ``d = f * baseline / Z`` with Z along the rectified optical axis."""

    def __init__(self, depth: GTDepth, rect, event_camera: str, frame_camera: str):
        self.depth, self.rect = depth, rect
        self.cameras = {"event": (event_camera, rect.event), "frame": (frame_camera, rect.frame)}

    def at(self, which: str, uv_rect: np.ndarray, t_us: int) -> np.ndarray:
        """(N,) disparity at (N, 2) rectified positions of the ``event`` or ``frame`` camera."""
        name, cam = self.cameras[which]
        uv_raw = cam.unrectify_points(uv_rect)
        z = self.depth.from_maps(name, uv_raw, t_us)
        rays = np.column_stack([cam.calib.unproject(uv_raw), np.ones(len(uv_raw))])
        z_rect = (rays * z[:, None]) @ cam.R_rect_cam[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(z_rect > 0, self.rect.depth_to_disparity(z_rect), np.nan)


def side_by_side_rectification(seq: Sequence, config: EvvoConfig, what: str, hint: str = ""):
    """The rectified event / frame pair of ``config.data``'s cameras; a one-line
    :class:`ConfigError` naming ``what`` needs it when the rig is aligned (no baseline)."""
    ev, fr = config.data.event_camera, config.data.frame_camera
    if seq.is_aligned_rig(ev, fr):
        raise ConfigError(
            f"{seq.name}: {what} needs a side-by-side rig (an aligned rig has no baseline){hint}"
        )
    return seq.rectification(ev, fr, config.data.rectify_alpha)


class DisparityDepth:
    """Depth of features at frames from a disparity matcher (classical or learned):
    ``Z_rect = f * baseline / d``, turned into the depth along the feature's camera.

    :meth:`observe` measures every track's disparity (and its sigma) at each frame; a
    landmark's depth needs its track's disparity to be consistent over its last frames (the
    current one within ``max_track_std_px`` of the median of the earlier ones, at least two
    frames), which rejects the matches that jump at depth discontinuities and weak matches, and
    its current sigma at most ``max_sigma_px`` (the learned module's uncertainty head). The
    run's first frame is the exception where its disparity is precise
    (``first_frame_max_rel_sigma``): nothing earlier can check it, and the map should start
    there.
    """

    HISTORY = 4  # frames of disparity kept per track

    def __init__(self, seq: Sequence, config: EvvoConfig, matcher=None):
        self.rect = side_by_side_rectification(
            seq, config, f"--disparity {config.disparity.method.value}", "; use --disparity gt"
        )
        self.frame_camera = config.data.frame_camera
        self.config = config.disparity
        # ``(frame, uv_rect) -> (d, sigma)``: the run's shared matcher (see
        # :func:`disparity_matcher`), else one of ``disparity.method`` of its own
        self.matcher = matcher if matcher is not None else disparity_matcher(seq, config)
        self._history: dict[int, list[tuple[int, float, float]]] = {}  # (t_us, d, sigma) px
        self._first_frame_us: int | None = None  # the first frame measured

    def observe(self, step: TrackStep) -> None:
        """Measure the disparity of every track of a frame step."""
        if step.frame is None or step.camera != self.frame_camera:
            return
        if step.disparity_px is not None:  # the tracker measured them at these positions
            d = self._valid(np.asarray(step.disparity_px, np.float64))
            sigma = (
                np.full(len(d), np.nan)  # no sigma given: no depth
                if step.disparity_sigma_px is None
                else np.asarray(step.disparity_sigma_px, np.float64)
            )
        else:
            d, sigma = self._measure(step, np.ones(len(step), bool))
        if self._first_frame_us is None:
            self._first_frame_us = step.t_us
        current = set(step.ids.tolist())
        self._history = {k: v for k, v in self._history.items() if k in current}
        for k, dk, sk in zip(step.ids.tolist(), d, sigma, strict=True):
            hist = self._history.setdefault(k, [])
            if not hist or hist[-1][0] != step.t_us:
                hist.append((step.t_us, float(dk), float(sk)))
                del hist[: -self.HISTORY]

    def __call__(self, step: TrackStep, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = int(mask.sum())
        if step.frame is None or step.camera != self.frame_camera or n == 0:
            return np.full(n, np.nan), np.full(n, np.nan)
        ids = step.ids[mask]
        if any(not self._history.get(k) or self._history[k][-1][0] != step.t_us for k in ids):
            self.observe(step)
        d = np.array([self._consistent(self._history.get(k, [])) for k in ids.tolist()])
        sigma_px = np.array(
            [self._history[k][-1][2] if self._history.get(k) else np.nan for k in ids.tolist()]
        )
        if self.config.max_sigma_px is not None:
            d = np.where(sigma_px <= self.config.max_sigma_px, d, np.nan)
        uv_rect = self.rect.frame.rectify_points(step.uv_px[mask])
        z_rect = self.rect.disparity_to_depth(d)
        rays = np.linalg.solve(self.rect.K_rect, np.column_stack([uv_rect, np.ones(n)]).T).T
        p_cam = (rays * z_rect[:, None]) @ self.rect.frame.R_rect_cam  # R^T p, row-wise
        z = p_cam[:, 2]
        sigma = z * sigma_px / d  # dZ = Z^2 / (f b) dd = Z dd / d
        return z, sigma

    def _measure(self, step: TrackStep, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv_rect = self.rect.frame.rectify_points(step.uv_px[mask])
        d, sigma = self.matcher(step.frame, uv_rect)
        return self._valid(d), sigma

    def _valid(self, d: np.ndarray) -> np.ndarray:
        c = self.config
        return np.where((d >= max(c.min_disparity_px, 0.5)) & (d <= c.max_disparity_px), d, np.nan)

    def _consistent(self, hist: list[tuple[int, float, float]]) -> float:
        values = np.array([d for _, d, _ in hist])
        if len(values) == 0 or not np.isfinite(values[-1]):
            return np.nan
        first = self.config.first_frame_max_rel_sigma
        if first is not None and hist[-1][0] == self._first_frame_us:
            sigma_px = hist[-1][2]
            return float(values[-1]) if sigma_px <= first * values[-1] else np.nan
        if len(values) < self.config.min_track_frames:
            return np.nan
        earlier = values[:-1][np.isfinite(values[:-1])]
        if len(earlier) == 0 or abs(values[-1] - np.median(earlier)) > self.config.max_track_std_px:
            return np.nan
        return float(values[-1])


class NoisyGTDepth:
    """GT depth of new landmarks through a disparity with zero-mean Gaussian noise of
    ``disparity.gt_noise_px``: ``d = f b / Z + n``, ``Z' = f b / d`` with the rectified pair's
    focal length and baseline (``Z`` along the feature's camera stands for the rectified depth:
    the two cameras are nearly parallel), sigma ``Z' sigma_d / d``. The noise of a track at a
    time is drawn from a generator seeded by both, so a run is repeatable and a feature
    measured twice at one time gets the same value. Disparities at most 0.5 px give no depth;
    the matchers' disparity range is not applied. Only the landmarks' depth is noisy: on a
    side-by-side rig the network tracker still places new event tracks with the exact GT
    disparity (:func:`disparity_source`)."""

    def __init__(self, seq: Sequence, config: EvvoConfig):
        rect = side_by_side_rectification(seq, config, "disparity.gt_noise_px")
        self.focal_baseline_px_m = rect.focal_px * rect.baseline_m
        self.noise_px = config.disparity.gt_noise_px
        self.gt = GTDepth(seq, config)

    def __call__(self, step: TrackStep, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z, _ = self.gt(step, mask)
        noise = np.array(
            [np.random.default_rng([k, step.t_us]).normal() for k in step.ids[mask].tolist()]
        ).reshape(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = self.focal_baseline_px_m / z + self.noise_px * noise
            z_noisy = np.where(d > 0.5, self.focal_baseline_px_m / d, np.nan)
        return z_noisy, z_noisy * self.noise_px / d


def disparity_matcher(seq: Sequence, config: EvvoConfig):
    """The matcher of a non-GT ``disparity.method`` on the side-by-side rig, for a run to build
    once and hand to both :func:`depth_source` and the track source (the side-by-side network
    tracker measures every track's disparity at each frame with it, and the depth reuses those
    answers): one set of networks, one count of what the near check left out
    (:func:`matcher_counts`). None for ``gt``; a :class:`~evvo.errors.ConfigError` on an
    aligned rig, as :class:`DisparityDepth` gives."""
    method = config.disparity.method
    if method == DisparityMethod.gt:
        return None
    rect = side_by_side_rectification(
        seq, config, f"--disparity {method.value}", "; use --disparity gt"
    )
    return matcher_class(method)(seq, config, rect)


def matcher_counts(matcher) -> dict[str, int]:
    """What a matcher counted over the run (``run.json`` ``counts``): the learned matcher's
    near check, ``near_check_measured`` feature measurements at frames and
    ``near_check_left_out`` of them left without a disparity; empty for the others."""
    counts = getattr(matcher, "counts", None)
    return counts() if counts is not None else {}


def depth_source(seq: Sequence, config: EvvoConfig, matcher=None):
    """The callable ``(step, mask) -> (depth_m, sigma_m)`` for ``disparity.method``; a non-GT
    method measures with ``matcher`` when given (:func:`disparity_matcher`)."""
    method = config.disparity.method
    if method == DisparityMethod.gt:
        return (
            NoisyGTDepth(seq, config) if config.disparity.gt_noise_px > 0 else GTDepth(seq, config)
        )
    return DisparityDepth(seq, config, matcher)


def disparity_source(seq: Sequence, config: EvvoConfig, rect, matcher=None):
    """The callable ``(frame, uv_frame_rect) -> (disparity_px, sigma_px)`` the side-by-side
    tracker uses at every frame, for ``disparity.method`` (GT: sigma 0); a non-GT method
    measures with ``matcher`` when given (:func:`disparity_matcher`)."""
    method = config.disparity.method
    if method != DisparityMethod.gt:
        return matcher if matcher is not None else matcher_class(method)(seq, config, rect)
    gt = GTDisparity(GTDepth(seq, config), rect, config.data.event_camera, config.data.frame_camera)

    def gt_disparity(frame, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = gt.at("frame", uv, frame.t_us)
        return d, np.zeros(len(d))

    return gt_disparity


def matcher_class(method: DisparityMethod):
    """The matcher of a non-GT disparity method: ``cls(seq, config, rect)(frame, uv_rect) ->
    (disparity (N,) px, sigma (N,) px)``."""
    if method == DisparityMethod.classical:
        from evvo.frontend.disparity_classical import ClassicalMatcher

        return ClassicalMatcher
    from evvo.frontend.disparity_learned import LearnedMatcher

    return LearnedMatcher
