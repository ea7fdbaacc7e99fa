"""The backend's pose of each step, and the steps whose pose waits for later evidence.

Two kinds of step are given out later than they are processed (:class:`evvo.backend.odometry.
Odometry` decides which):

- the steps before the run's first map (:class:`HeldStep`): nothing to localise against yet;
  when the map comes, :func:`localise_held` localises them against it, back from its keyframe;
- with ``backend.between_frames_event_weight``, the steps between frames (event positions
  alone): :class:`BetweenFrames` holds them until the next frame step and writes them on the
  interpolation between the two frame poses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from evvo.backend.geometry import blend, extrapolate, se3_log
from evvo.backend.pnp import fuse_with_prior, solve_pnp
from evvo.backend.smoother import PinholeCamera
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3

# steps that wait (before the run's first map, or between frames) at the most (5 s at 100 Hz):
# past that they are given out as they came
MAX_HELD_STEPS = 500
# frame poses further apart than this (dropped frames) leave the steps between as estimated
MAX_INTERPOLATED_GAP_US = 250_000
# the held steps' localisation prior: each near the pose after it, within a brisk motion
# (sigmas per second between the two)
HELD_PRIOR_M_PER_S = 1.0
HELD_PRIOR_DEG_PER_S = 30.0
PRIOR_MIN_SIGMA = 1e-4  # m and rad: keeps a prior's information finite


@dataclass(frozen=True)
class StepPose:
    """The backend's output for one step: ``T_world_body`` (4, 4) and how it was obtained."""

    t_us: int
    T_world_body: np.ndarray
    source: str  # "keyframe", "pnp", "predicted"
    num_inliers: int
    num_landmarks_seen: int
    is_keyframe: bool


@dataclass(frozen=True)
class HeldStep:
    """A step before the run's first map: its pose as given then and its tracks (ids (N,),
    undistorted pixels (N, 2) in ``camera``)."""

    pose: StepPose
    camera: str
    track_ids: np.ndarray
    uv_px: np.ndarray


def motion(delta: np.ndarray) -> tuple[float, float]:
    """(metres, radians) of a relative pose (4, 4)."""
    xi = se3_log(delta)
    return float(np.linalg.norm(xi[3:])), float(np.linalg.norm(xi[:3]))


def pose_jump(T: np.ndarray, T_predicted: np.ndarray, config: BackendConfig) -> str:
    """Why ``T`` is too far from the motion prediction ('' when it is not): guards against
    poses that explode on bad correspondences."""
    metres, radians = motion(invert_se3(T_predicted) @ T)
    degrees = float(np.degrees(radians))
    if metres > config.max_jump_m or degrees > config.max_jump_deg:
        return f"{metres:.2f} m / {degrees:.1f} deg from the motion prediction"
    return ""


def localise_held(
    held: list[HeldStep],
    points_by_track: dict[int, np.ndarray],
    t_keyframe_us: int,
    T_keyframe: np.ndarray,
    cameras: dict[str, PinholeCamera],
    config: BackendConfig,
) -> list[StepPose]:
    """The held steps' poses (in time order) by PnP against the world points (3,) of some
    tracks, from the newest back, each guessed from and fused with the one after it (the newest
    with the keyframe's, ``T_keyframe`` at ``t_keyframe_us``); a step PnP cannot localise keeps
    its successor's pose (no motion known)."""
    poses, T_after, t_after_us = [], T_keyframe, t_keyframe_us
    for step in reversed(held):
        have = np.array([t in points_by_track for t in step.track_ids.tolist()], bool)
        T, source, n_inliers = T_after, step.pose.source, 0
        if have.sum() >= config.pnp_min_inliers:
            cam = cameras[step.camera]
            points = np.array([points_by_track[t] for t in step.track_ids[have].tolist()])
            uv = step.uv_px[have]
            result = solve_pnp(points, uv, cam.K, cam.T_body_cam, config, T_after)
            if result.ok and not pose_jump(result.T_world_body, T_after, config):
                # a small first map can leave PnP ill-conditioned (8 landmarks: 40 cm off in
                # 10 ms): the pose is fused with its successor's, with sigmas of a brisk motion
                # over the time between them, which only the well-determined directions of PnP
                # overrule (Gauss-Newton from that pose, with PnP's inliers: the two are a step
                # apart, where PnP's own pose may not be)
                dt_s = (t_after_us - step.pose.t_us) * 1e-6
                inl = result.inliers
                T = fuse_with_prior(
                    T_after,
                    T_after,
                    points[inl],
                    uv[inl],
                    cam.K,
                    cam.T_body_cam,
                    pixel_sigma_px=config.pixel_sigma_px,
                    prior_sigma_rad=np.radians(HELD_PRIOR_DEG_PER_S) * dt_s + PRIOR_MIN_SIGMA,
                    prior_sigma_m=HELD_PRIOR_M_PER_S * dt_s + PRIOR_MIN_SIGMA,
                )
                source, n_inliers = "pnp", result.num_inliers
        p = step.pose
        poses.append(StepPose(p.t_us, T, source, n_inliers, int(have.sum()), p.is_keyframe))
        T_after = T
        if source == "pnp":  # a copied pose is no newer evidence: the prior's time runs on
            t_after_us = p.t_us
    poses.reverse()
    return poses


class BetweenFrames:
    """The steps between frames, held until the next frame step (``weight``:
    ``backend.between_frames_event_weight``; None gives every pose out at once).

    Between frames the event positions alone give a noisier pose than interpolating the frames'
    on smooth motion (docs/benchmarks.md, "Poses between frames"): each held step is moved onto
    the interpolation between the frame poses around it, up to ``weight``'s fraction of the way
    back to its own estimate.
    """

    def __init__(self, weight: float | None):
        self.weight = weight
        self.interpolated = 0  # steps written from the frame poses around them, so far
        self._held: list[StepPose] = []
        self._anchor: StepPose | None = None  # the last frame step

    def add(self, pose: StepPose, between: bool) -> list[StepPose]:
        """The poses final with ``pose``: itself, unless it is held as a step ``between``
        frames; a frame step's also releases the steps held since the previous one."""
        if self.weight is None:
            return [pose]
        if between:
            if len(self._held) < MAX_HELD_STEPS:
                self._held.append(pose)
                return []
            out, self._held, self._anchor = [*self._held, pose], [], None
            return out  # the frames stopped: as estimated
        out, a = self._held, self._anchor
        if a is not None and pose.t_us - a.t_us <= MAX_INTERPOLATED_GAP_US:
            out = [replace(p, T_world_body=self._interpolated(p, a, pose)) for p in out]
            self.interpolated += len(out)
        self._held, self._anchor = [], pose
        return [*out, pose]

    def release(self) -> list[StepPose]:
        """The steps still held (no frame after them), as estimated."""
        out, self._held = self._held, []
        return out

    def _interpolated(self, p: StepPose, a: StepPose, b: StepPose) -> np.ndarray:
        line = extrapolate(a.T_world_body, a.t_us, b.T_world_body, b.t_us, p.t_us)
        return blend(line, p.T_world_body, self.weight)
