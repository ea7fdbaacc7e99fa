"""The backend: a pose for every tracker step from tracked features and their depths.

Each step gives track ids and undistorted pixels in one camera of the rig. Tracks with a live
landmark give 2D-3D correspondences for PnP (first estimate; constant-velocity prediction when
PnP fails). At keyframes the sliding window (:mod:`evvo.backend.smoother`) adds the pose with
all its observations and new landmarks (tracks without one that have a valid depth), and the
optimised pose is the step's output; observations that reproject badly retire their landmark.
When too little is tracked, the window restarts at the predicted pose and the failure is kept in
``Odometry.failures``; when gtsam cannot solve the window and names a landmark, the new window
keeps the other landmarks the keyframe sees. Tracks without a depth can get one from their own
motion between keyframes (``backend.triangulate_max_rel_sigma``, off by default); the geometry
of new landmarks is in :mod:`evvo.backend.landmark_depths`. The steps whose pose waits for
later evidence (before the first map, between frames) are handled in
:mod:`evvo.backend.step_poses`.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace

import numpy as np

from evvo.backend import step_poses
from evvo.backend.geometry import extrapolate, transform_points
from evvo.backend.keyframes import KeyframeRef, keyframe_reason
from evvo.backend.landmark_depths import (
    DepthFn,
    KeyframeView,
    agrees_with_view,
    body_points,
    keyframe_view,
    triangulated,
    valid_depths,
)
from evvo.backend.pnp import PnPResult, fuse_with_prior, solve_pnp
from evvo.backend.smoother import (
    NewLandmarks,
    Observations,
    PinholeCamera,
    Ranges,
    SlidingWindow,
)
from evvo.backend.step_poses import (
    PRIOR_MIN_SIGMA,
    BetweenFrames,
    HeldStep,
    StepPose,
    motion,
    pose_jump,
)
from evvo.config import BackendConfig
from evvo.errors import BackendError
from evvo.sequence.calib import invert_se3

log = logging.getLogger(__name__)

MAX_CONSECUTIVE_PNP_FAILURES = 5  # at frames (or every step without event-only steps)
MAX_LISTED_FAILURES = 1000  # run.json lists the first ones; its counts keep the total
# counted while a keyframe's new landmarks are made: a window restart makes them again
_NEW_LANDMARK_COUNTS = ("depth_rejected", "motion_rejected", "landmarks_triangulated")
# PnP failures in a row, between frames included, that restart the window all the same (the
# frames may have stopped while the events go on: the prediction must not extrapolate a loss)
MAX_CONSECUTIVE_STEP_FAILURES = 20
# floors of the motion prediction's sigmas, per second since the pose it extrapolates from (a
# pose that barely moves is still uncertain)
PRIOR_FLOOR_M_PER_S = 0.05
PRIOR_FLOOR_DEG_PER_S = 2.0


@dataclass
class Failure:
    t_us: int
    kind: str
    detail: str

    def to_dict(self) -> dict:
        return {"t_s": self.t_us * 1e-6, "kind": self.kind, "detail": self.detail}


@dataclass
class OdometryCounts:
    steps: int = 0
    keyframes: int = 0
    pnp_ok: int = 0
    pnp_failed: int = 0
    pnp_failed_between_frames: int = 0  # of them, steps tracked by events alone
    landmarks_created: int = 0
    landmarks_rejected: int = 0
    depth_rejected: int = 0
    motion_rejected: int = 0
    resets: int = 0
    landmarks_triangulated: int = 0  # depth from the track's motion, not its disparity
    landmarks_kept: int = 0  # carried into the window that replaced a failed one (not created)
    poses_fused: int = 0  # steps tracked by events alone: PnP fused with the motion prediction
    poses_between_frames: int = 0  # such steps written from the frame poses around them
    landmarks_behind: int = 0  # slid along their rays behind a camera that saw them: retired
    steps_localised_late: int = 0  # before the first map: localised against it once it came


@dataclass(frozen=True)
class _KeptMap:
    """Landmarks carried over a window restart: step indices (K,), world points (K, 3), range
    sigma / range (K,), their ids in the old window (K,)."""

    idx: np.ndarray
    p_world: np.ndarray
    range_rel_sigma: np.ndarray
    old_ids: np.ndarray

    @staticmethod
    def empty() -> _KeptMap:
        none = np.zeros(0, np.int64)
        return _KeptMap(none, np.zeros((0, 3)), np.zeros(0), none)


@dataclass
class _History:
    """Recent poses; the velocity is taken over ``baseline_us`` (about 100 ms), not over the
    last 10 ms step: 1 cm of pose noise is 1 m/s of velocity noise over 10 ms, and a run of PnP
    failures extrapolated with it ran away by metres (tests/test_pipeline.py, hybrid)."""

    baseline_us: int = 100_000
    poses: list[tuple[int, np.ndarray]] = field(default_factory=list)

    def add(self, t_us: int, T: np.ndarray) -> None:
        self.poses.append((t_us, T))
        # keep the newest pose at least baseline_us older than t_us, and every newer one
        while len(self.poses) > 2 and self.poses[1][0] <= t_us - self.baseline_us:
            del self.poses[0]

    def predict(self, t_us: int) -> np.ndarray:
        if not self.poses:
            return np.eye(4)
        if len(self.poses) == 1:
            return self.poses[-1][1].copy()
        (ta, Ta), (tb, Tb) = self.poses[0], self.poses[-1]
        return extrapolate(Ta, ta, Tb, tb, t_us)


class Odometry:
    """Consumes steps in time order; keeps the landmark map and the sliding window."""

    def __init__(self, cameras: dict[str, PinholeCamera], config: BackendConfig):
        self.cameras = cameras
        self.config = config
        self.window = SlidingWindow(cameras, config)
        self.counts = OdometryCounts()
        self.failures: list[Failure] = []  # the first MAX_LISTED_FAILURES of them
        self.failures_by_kind: dict[str, int] = {}  # all of them
        self.keyframes: list[tuple[int, int]] = []  # (keyframe index, t_us)
        self._track_landmark: dict[int, int] = {}
        self._range_rel_sigma: dict[int, float] = {}  # landmark -> range sigma / range at creation
        self._retired_tracks: set[int] = set()
        self._births: dict[int, tuple[int, str, float, float]] = {}  # for take_births()
        self._next_landmark = 0
        self._ref: KeyframeRef | None = None
        self._history = _History()
        self._pnp_failures = 0  # consecutive, at steps with frame (or KLT / GT) positions
        self._step_failures = 0  # consecutive, at every step
        self._map_wait_reported = False  # an empty map's wait for enough depths, said once
        # the steps before the run's first map (None once it exists), and the poses whose
        # estimate is final, in time order, for :meth:`settled`
        self._held: list[HeldStep] | None = []
        self._settled: list[StepPose] = []
        self._between_frames = BetweenFrames(config.between_frames_event_weight)

    @property
    def landmarks(self) -> dict[int, np.ndarray]:
        """Live landmarks: id -> world point (3,)."""
        return self.window.state.landmarks

    def take_births(self) -> dict[int, tuple[int, str, float, float]]:
        """The landmarks made since the last call: id -> (t_us, camera, u, v), the keyframe,
        the camera and the undistorted pixel (px) of the track each was made for."""
        out, self._births = self._births, {}
        return out

    def process(
        self,
        t_us: int,
        camera: str,
        track_ids: np.ndarray,
        uv_px: np.ndarray,
        depth_fn: DepthFn,
        keyframe_allowed: bool = True,
        pixel_sigma_px: float | None = None,
    ) -> StepPose:
        """One step: track ids (N,) seen by ``camera`` at undistorted pixels (N, 2).

        ``keyframe_allowed``: False defers a wanted keyframe to a later step (the hybrid
        tracker's positions are best at frames, after the KLT refinement; a disparity depth is
        measured at frames only).

        ``pixel_sigma_px``: given for positions the event network tracked alone (between
        frames). Such a step's PnP pose is fused with the constant-velocity prediction from the
        earlier steps without it (:meth:`_fused_with_prediction`), and, unless it becomes a
        keyframe, it is not one those predictions extrapolate from.
        """
        self.counts.steps += 1
        track_ids = np.asarray(track_ids, np.int64)
        uv_px = np.asarray(uv_px, np.float64).reshape(-1, 2)
        lm = np.array([self._landmark_of(k) for k in track_ids.tolist()], np.int64)
        seen = lm >= 0
        guess = self._history.predict(t_us)
        T, source, inliers = guess, "predicted", np.zeros(len(lm), bool)
        # no live landmark at all (the first frames, before any track has a depth): nothing to
        # localise against yet; the motion prediction stands and it is no PnP failure
        if not self.window.is_empty and self.landmarks:
            points = np.array([self.landmarks[j] for j in lm[seen]]).reshape(-1, 3)
            result = solve_pnp(
                points,
                uv_px[seen],
                self.cameras[camera].K,
                self.cameras[camera].T_body_cam,
                self.config,
                guess,
            )
            jump = pose_jump(result.T_world_body, guess, self.config) if result.ok else ""
            if result.ok and jump:
                result = PnPResult(False, None, result.inliers, f"PnP pose {jump}")
            if result.ok:
                T, source = result.T_world_body, "pnp"
                if pixel_sigma_px is not None:
                    T = self._fused_with_prediction(
                        t_us,
                        T,
                        guess,
                        points[result.inliers],
                        uv_px[seen][result.inliers],
                        camera,
                        pixel_sigma_px,
                    )
                inliers[np.flatnonzero(seen)] = result.inliers
                self.counts.pnp_ok += 1
                self._pnp_failures = self._step_failures = 0
            else:
                self.counts.pnp_failed += 1
                self._step_failures += 1
                # a step between frames (event positions alone) counts only towards the longer
                # limit: the frame steps decide (any success resets both counts)
                if pixel_sigma_px is None:
                    self._pnp_failures += 1
                    self._fail(t_us, "pnp", result.reason)
                else:
                    self.counts.pnp_failed_between_frames += 1
                    self._fail(t_us, "pnp", f"{result.reason}, between frames (event positions)")
        reason = keyframe_reason(
            self._ref, t_us, track_ids, uv_px, int(seen.sum()), self.config, camera
        )
        if not keyframe_allowed and not self.window.is_empty:
            reason = ""
        use = inliers if source == "pnp" else seen
        lost = ""
        if self._pnp_failures >= MAX_CONSECUTIVE_PNP_FAILURES:
            lost = f"{self._pnp_failures} PnP failures in a row"
        elif self._step_failures >= MAX_CONSECUTIVE_STEP_FAILURES:
            lost = f"{self._step_failures} PnP failures in a row, between frames too"
        if lost:
            self._restart(t_us, lost, keep_velocity=False)
            reason, lm, use = "restart", np.full_like(lm, -1), np.zeros(len(lm), bool)
        is_keyframe = bool(reason)
        if is_keyframe:
            T = self._keyframe(t_us, camera, track_ids, uv_px, lm, use, T, depth_fn)
            if source == "pnp":  # landmarks PnP rejected at a keyframe: their tracks drifted
                self._retire(lm[seen & ~inliers])
            source = "keyframe"
        if is_keyframe or pixel_sigma_px is None:
            self._history.add(t_us, T)
        pose = StepPose(t_us, T, source, int(inliers.sum()), int(seen.sum()), is_keyframe)
        between = pixel_sigma_px is not None and not is_keyframe
        self._settle(pose, camera, track_ids, uv_px, between)
        return pose

    # --- the steps before the first map ---------------------------------------------------------

    def settled(self) -> list[StepPose]:
        """The poses final since the last call, in time order (each step once).

        A step's pose is final when :meth:`process` returns it, except for the steps between
        frames with ``backend.between_frames_event_weight`` (final at the next frame step:
        :class:`~evvo.backend.step_poses.BetweenFrames`) and before the run's first map: there
        is nothing to localise against yet, so those steps carry the motion prediction (the
        identity) and wait. When the first map is made, each is localised by PnP against it,
        back from the map's keyframe (:func:`~evvo.backend.step_poses.localise_held`), so the
        motion of the first frames is not lost (a map that starts a frame late otherwise leaves
        the camera still until then)."""
        out, self._settled = self._settled, []
        return out

    def release_held(self) -> list[StepPose]:
        """At the end of a run: the poses still waiting for a first map or for a frame after
        them (as given), then nothing more waits."""
        held = [h.pose for h in self._held or []]
        self._held = None
        return self.settled() + held + self._between_frames.release()

    def _settle(self, pose: StepPose, camera, track_ids, uv_px, between: bool = False) -> None:
        if self._held is None:  # (the held steps went first, when this step made the map)
            self._settled += self._between_frames.add(pose, between)
            self.counts.poses_between_frames = self._between_frames.interpolated
        elif len(self._held) < step_poses.MAX_HELD_STEPS:
            self._held.append(HeldStep(pose, camera, track_ids, uv_px))
        else:
            self._settled += [h.pose for h in self._held] + [pose]
            self._held = None

    def _anchor_first_map(self, t_us, new_track_ids: np.ndarray, new: NewLandmarks, T_keyframe):
        """The run's first map (``new``, made for tracks ``new_track_ids`` at a keyframe guessed
        at ``T_keyframe``): the held steps localised against it
        (:func:`~evvo.backend.step_poses.localise_held`), and the world moved so that the first
        of them is at the identity, as the first processed pose is when the map starts with it.
        Returns the keyframe's guess and ``new`` in that world."""
        points = dict(zip(new_track_ids.tolist(), new.p_world, strict=True))
        poses = step_poses.localise_held(
            self._held or [], points, t_us, T_keyframe, self.cameras, self.config
        )
        self._held = None  # they are settled now, before this step
        if not poses:
            return T_keyframe, new
        A = invert_se3(poses[0].T_world_body)
        poses = [replace(p, T_world_body=A @ p.T_world_body) for p in poses]
        self._settled += poses
        # the motion prediction extrapolates from measured poses only: a held step PnP could
        # not localise leaves the history (a copied pose would say the camera stood still)
        localised = {p.t_us: p.T_world_body for p in poses if p.source == "pnp"}
        held_us = {p.t_us for p in poses}
        self._history.poses = [
            (t, localised.get(t, T))
            for t, T in self._history.poses
            if t in localised or t not in held_us
        ]
        self.counts.steps_localised_late += len(localised)
        moved = NewLandmarks(
            new.ids, transform_points(A, new.p_world), new.range_m, new.range_sigma_m
        )
        return A @ T_keyframe, moved

    def _fused_with_prediction(
        self, t_us, T_pnp, T_predicted, points_world, uv_px, camera, pixel_sigma_px
    ) -> np.ndarray:
        """The PnP pose of a step tracked by events alone, fused with the motion prediction.

        Between frames the network's positions are noisier than KLT's at frames, while the
        constant-velocity prediction from the last frame pose is good for a short time. Its
        sigmas are ``motion_prior_fraction`` of the motion it extrapolates since that pose (the
        velocity's error makes the prediction's error grow with the motion; tuned on demo
        sequences at 1x, 4x and 8x motion speed, docs/benchmarks.md), plus a floor per second;
        the observations' sigma is ``pixel_sigma_px``; :func:`fuse_with_prior` weighs the two.
        With fewer than two poses to extrapolate from there is no velocity, and PnP stands.
        """
        fraction = self.config.motion_prior_fraction
        if fraction is None or len(self._history.poses) < 2:
            return T_pnp
        t_last, T_last = self._history.poses[-1]
        dt_s = max(t_us - t_last, 0) * 1e-6
        moved_m, moved_rad = motion(invert_se3(T_last) @ T_predicted)
        cam = self.cameras[camera]
        self.counts.poses_fused += 1
        return fuse_with_prior(
            T_pnp,
            T_predicted,
            points_world,
            uv_px,
            cam.K,
            cam.T_body_cam,
            pixel_sigma_px=pixel_sigma_px,
            prior_sigma_rad=fraction * moved_rad
            + np.radians(PRIOR_FLOOR_DEG_PER_S) * dt_s
            + PRIOR_MIN_SIGMA,
            prior_sigma_m=fraction * moved_m + PRIOR_FLOOR_M_PER_S * dt_s + PRIOR_MIN_SIGMA,
        )

    # --- keyframes ----------------------------------------------------------------------------

    def _keyframe(self, t_us, camera, track_ids, uv_px, lm, use, T_guess, depth_fn) -> np.ndarray:
        k = len(self.keyframes)
        t_s = t_us * 1e-6
        # the map starves when too few landmarks in view pass PnP (the others retire below)
        starving = int((use & (lm >= 0)).sum()) < self.config.min_landmarks
        counted = {name: getattr(self.counts, name) for name in _NEW_LANDMARK_COUNTS}
        new, new_idx = self._new_landmarks(
            camera, track_ids, uv_px, lm, T_guess, depth_fn, starving
        )
        if not self.landmarks and len(new.ids) < self.config.pnp_min_inliers:
            # a map too small for PnP (at the start, or after a restart or a retired map)
            # would only fail the steps after it: it waits for a keyframe where enough tracks
            # have a depth (the steps until then are no PnP failures); the first keyframe of
            # a wait that had some depths says so, once
            if len(new.ids) and not self._map_wait_reported:
                n, need = len(new.ids), self.config.pnp_min_inliers
                self._fail(t_us, "map", f"empty map: {n} tracks with a depth (< {need}), waits")
                self._map_wait_reported = True
            self.counts.depth_rejected += len(new.ids)
            new, new_idx = NewLandmarks.empty(), np.zeros(0, np.int64)
        elif len(new.ids):
            self._map_wait_reported = False
        if len(new.ids) and self._held is not None and not self.landmarks:
            T_guess, new = self._anchor_first_map(t_us, track_ids[new_idx], new, T_guess)
        obs = Observations(
            camera, np.concatenate([lm[use], new.ids]), np.concatenate([uv_px[use], uv_px[new_idx]])
        )
        ranges = self._ranges_again(camera, uv_px, lm, use, depth_fn)
        try:
            T = self.window.update(k, t_s, T_guess, [obs], new, ranges)
            self.counts.landmarks_behind += len(self.window.retired)
            jump = pose_jump(T, T_guess, self.config)
            if jump:
                raise BackendError(f"smoother pose {jump}")
        except BackendError as err:
            kept, bad_idx = self._map_to_keep(str(err), track_ids, lm, use, new, new_idx)
            kept_before = self.counts.landmarks_kept
            self._restart(t_us, str(err))
            T, obs, new, new_idx = self._restarted_window(
                k, t_us, camera, track_ids, uv_px, T_guess, depth_fn, kept, bad_idx, counted
            )
            n_kept = self.counts.landmarks_kept - kept_before
        else:
            n_kept = 0
        for tid, j in zip(track_ids[new_idx].tolist(), new.ids.tolist(), strict=True):
            self._track_landmark[tid] = j
            self._retired_tracks.discard(tid)
        for j, (u, v) in zip(new.ids.tolist(), uv_px[new_idx].tolist(), strict=True):
            self._births[j] = (t_us, camera, u, v)
        self.counts.landmarks_created += len(new.ids) - n_kept
        self._reject_outliers(k, obs)
        # ended tracks never come back: keep the maps as small as the current tracks
        current = set(track_ids.tolist())
        self._retired_tracks &= current
        self._track_landmark = {
            t: j for t, j in self._track_landmark.items() if t in current and j in self.landmarks
        }
        self._range_rel_sigma = {
            j: r for j, r in self._range_rel_sigma.items() if j in self.landmarks
        }
        self.keyframes.append((k, t_us))
        self.counts.keyframes += 1
        # the next keyframes' reference counts the landmarks in view before the PnP outliers
        # of this step retire (process(), after this): a keyframe that loses many of them is
        # soon followed by another ("tracked fraction"), which restores the map. Counting
        # after the retirement was tried (2026-12-25) and made `demo` hybrid + learned worse
        # (held out 7.25 -> 7.68 %, fresh 3.44 -> 3.88 %; docs/benchmarks.md)
        n_lm = sum(1 for tid in track_ids.tolist() if self._landmark_of(tid) >= 0)
        self._ref = KeyframeRef(t_us, track_ids.copy(), uv_px.copy(), n_lm, camera)
        return T

    def _restarted_window(
        self, k, t_us, camera, track_ids, uv_px, T_guess, depth_fn, kept: _KeptMap, bad_idx, counted
    ):
        """Keyframe ``k`` as the first of a new window (the old one is reset): with the kept
        landmarks and new ones from the other tracks with a depth; if gtsam fails again,
        without the kept ones; at last the pose alone (a prior: it cannot fail). The track of
        the landmark gtsam named (``bad_idx``, -1: none) gets no landmark here. ``counted``:
        the new-landmark counters before this keyframe, so that only the attempt that stands
        counts the depths it rejected."""
        t_s = t_us * 1e-6
        attempts = [kept] + ([_KeptMap.empty()] if len(kept.idx) else [])
        for attempt in attempts:
            self.counts = replace(self.counts, **counted)
            try:
                return self._fresh_window(
                    k, t_s, camera, track_ids, uv_px, T_guess, depth_fn, attempt, bad_idx
                )
            except BackendError as again:
                log.warning("t=%.3f s: the new window failed too (%s)", t_s, again)
                self._fail(t_us, "restart", str(again))
                self.window.reset()
        self.counts = replace(self.counts, **counted)
        T = self.window.update(k, t_s, T_guess, [], NewLandmarks.empty())
        none = np.zeros(0, np.int64)
        return T, Observations(camera, none, np.zeros((0, 2))), NewLandmarks.empty(), none

    def _fresh_window(
        self, k, t_s, camera, track_ids, uv_px, T_guess, depth_fn, kept: _KeptMap, bad_idx=-1
    ):
        """One attempt of :meth:`_restarted_window`."""
        fresh = np.full(len(track_ids), -1, np.int64)
        fresh[kept.idx] = -2  # not a candidate for a new depth: it keeps its position
        if bad_idx >= 0:
            fresh[bad_idx] = -2
        new, new_idx = self._new_landmarks(
            camera, track_ids, uv_px, fresh, T_guess, depth_fn, starving=True
        )
        new, new_idx = self._with_kept(new, new_idx, kept, T_guess)
        obs = Observations(camera, new.ids, uv_px[new_idx])
        T = self.window.update(k, t_s, T_guess, [obs], new)
        self.counts.landmarks_kept += len(kept.idx)
        self.window.supersede(kept.old_ids)  # they live on under new ids: not final estimates
        return T, obs, new, new_idx

    def _map_to_keep(self, error: str, track_ids, lm, use, new, new_idx) -> tuple[_KeptMap, int]:
        """The live landmarks this keyframe sees as PnP inliers, to carry into the window that
        replaces one gtsam could not solve, and the step index of the track whose landmark the
        error names (-1 if none: then nothing is kept). Typically that landmark is a far point
        whose depth is nearly unknown; without the others the new window would hold only the
        tracks with a fresh depth, and the next steps too few landmarks for PnP."""
        named = re.search(r"Symbol: l(\d+)", error)
        if named is None:  # not a landmark's fault (a pose jump): keep nothing
            return _KeptMap.empty(), -1
        bad = int(named.group(1))
        bad_idx = np.concatenate([np.flatnonzero(lm == bad), new_idx[new.ids == bad]])
        bad_idx = int(bad_idx[0]) if len(bad_idx) else -1
        idx = np.flatnonzero(use & (lm >= 0) & (lm != bad))
        idx = np.array([i for i in idx.tolist() if lm[i] in self.landmarks], np.int64)
        if not len(idx):
            return _KeptMap.empty(), bad_idx
        p_world = np.array([self.landmarks[lm[i]] for i in idx.tolist()]).reshape(-1, 3)
        rel = np.array([self._range_rel_sigma.get(int(lm[i]), np.nan) for i in idx.tolist()])
        ok = np.isfinite(rel)
        return _KeptMap(idx[ok], p_world[ok], rel[ok], lm[idx][ok]), bad_idx

    def _with_kept(self, new: NewLandmarks, new_idx: np.ndarray, kept: _KeptMap, T_world_body):
        """``new`` plus the kept landmarks as new ones at their estimated positions, each with a
        range factor of the relative sigma it was created with."""
        if not len(kept.idx):
            return new, new_idx
        ids = np.arange(self._next_landmark, self._next_landmark + len(kept.idx), dtype=np.int64)
        self._next_landmark += len(ids)
        range_m = np.linalg.norm(kept.p_world - T_world_body[:3, 3], axis=1)
        self._range_rel_sigma.update(zip(ids.tolist(), kept.range_rel_sigma.tolist(), strict=True))
        both = NewLandmarks(
            np.concatenate([new.ids, ids]),
            np.concatenate([new.p_world, kept.p_world]),
            np.concatenate([new.range_m, range_m]),
            np.concatenate([new.range_sigma_m, kept.range_rel_sigma * range_m]),
        )
        return both, np.concatenate([new_idx, kept.idx])

    def _new_landmarks(self, camera, track_ids, uv_px, lm, T_world_body, depth_fn, starving):
        """New landmarks for the tracks without one (``lm`` -1) that have a depth. A retired
        track gets none again, unless the map is ``starving`` (fewer PnP inliers among the
        landmarks in view than ``min_landmarks``, or a restarted window): then its landmark is
        made anew from its current depth."""
        candidates = lm == -1
        if not starving:
            candidates &= ~np.isin(track_ids, list(self._retired_tracks))
        if not candidates.any():
            return NewLandmarks.empty(), np.zeros(0, np.int64)
        idx, z, sigma = valid_depths(depth_fn, candidates)
        self.counts.depth_rejected += int(candidates.sum()) - len(idx)
        idx, z, sigma = self._with_triangulated(
            camera, track_ids, uv_px, candidates, T_world_body, idx, z, sigma
        )
        p_body, range_m, range_sigma = self._body_points(camera, uv_px[idx], z, sigma)
        p_world = transform_points(T_world_body, p_body)
        agree = self._agrees_with_last_keyframe(track_ids[idx], p_world)
        self.counts.motion_rejected += int((~agree).sum())
        idx, p_world, range_m, range_sigma = (
            idx[agree],
            p_world[agree],
            range_m[agree],
            range_sigma[agree],
        )
        ids = np.arange(self._next_landmark, self._next_landmark + len(idx), dtype=np.int64)
        self._next_landmark += len(idx)
        self._range_rel_sigma.update(
            zip(ids.tolist(), (range_sigma / range_m).tolist(), strict=True)
        )
        return NewLandmarks(ids, p_world, range_m, range_sigma), idx

    def _with_triangulated(self, camera, track_ids, uv_px, candidates, T_world_body, idx, z, sigma):
        """The disparity depths (indices (M,), depth (M,), sigma (M,)) with triangulated ones
        for the candidates that have none, and, with ``triangulate_when_better``, instead of
        those whose relative sigma is larger."""
        no_depth = candidates.copy()
        if not self.config.triangulate_when_better:
            no_depth[idx] = False
        t_idx, t_z, t_sigma = self._triangulated(camera, track_ids, uv_px, no_depth, T_world_body)
        if self.config.triangulate_when_better and len(t_idx):
            stereo_rel = np.full(len(track_ids), np.inf)
            stereo_rel[idx] = sigma / z
            better = t_sigma / t_z < stereo_rel[t_idx]
            t_idx, t_z, t_sigma = t_idx[better], t_z[better], t_sigma[better]
            keep = ~np.isin(idx, t_idx)
            idx, z, sigma = idx[keep], z[keep], sigma[keep]
        self.counts.landmarks_triangulated += len(t_idx)
        return (
            np.concatenate([idx, t_idx]),
            np.concatenate([z, t_z]),
            np.concatenate([sigma, t_sigma]),
        )

    def _triangulated(self, camera, track_ids, uv_px, mask, T_world_body):
        """(indices (M,), depth along ``camera``'s z (M,), its sigma (M,)) of the tracks ``mask``
        selects that the last keyframe saw in the same camera, triangulated from their two views
        (:func:`~evvo.backend.landmark_depths.triangulated`; off without
        ``triangulate_max_rel_sigma``)."""
        if self.config.triangulate_max_rel_sigma is None or not mask.any():
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        view = self._last_keyframe_view(track_ids[mask])
        seen, z, sigma = triangulated(
            view, self.cameras, camera, uv_px[mask], T_world_body, self.config
        )
        return np.flatnonzero(mask)[seen], z, sigma

    def _agrees_with_last_keyframe(self, track_ids: np.ndarray, p_world: np.ndarray) -> np.ndarray:
        """(M,) bool: the would-be landmarks ``p_world`` (M, 3) of ``track_ids`` (M,) that
        reproject within ``new_landmark_check_px`` where their track was at the last keyframe
        (all, with the check off)."""
        limit_px = self.config.new_landmark_check_px
        if limit_px is None or not len(track_ids):
            return np.ones(len(track_ids), bool)
        view = self._last_keyframe_view(track_ids)
        return agrees_with_view(view, self.cameras, p_world, limit_px)

    def _last_keyframe_view(self, track_ids: np.ndarray) -> KeyframeView | None:
        """How the last keyframe saw the tracks ``track_ids`` (M,); None before the first
        keyframe or once its pose has left the window."""
        T_world_body = (
            self.window.state.poses.get(self.keyframes[-1][0]) if self.keyframes else None
        )
        return keyframe_view(self._ref, T_world_body, self.cameras, track_ids)

    def _ranges_again(self, camera, uv_px, lm, use, depth_fn) -> Ranges:
        """The depths this keyframe measures for landmarks it sees (``use``: (N,) bool)."""
        again = use & (lm >= 0)
        if not self.config.range_every_keyframe or not again.any():
            return Ranges.empty()
        idx, z, sigma = valid_depths(depth_fn, again)
        _, range_m, range_sigma = self._body_points(camera, uv_px[idx], z, sigma)
        return Ranges(lm[idx], range_m, range_sigma)

    def _body_points(self, camera, uv_px, z, sigma):
        """:func:`~evvo.backend.landmark_depths.body_points` in ``camera`` with the range cap."""
        return body_points(
            self.cameras[camera], uv_px, z, sigma, self.config.max_range_sigma_fraction
        )

    def _reject_outliers(self, k: int, obs: Observations) -> None:
        err = self.window.reprojection_errors(k, obs)
        self._retire(obs.ids[np.isfinite(err) & (err > self.config.max_reprojection_px)])

    def _retire(self, bad: np.ndarray) -> None:
        bad = bad[np.isin(bad, list(self.landmarks))]
        if len(bad):
            self.window.discard(bad)
            self.counts.landmarks_rejected += len(bad)
            bad_set = set(bad.tolist())
            for tid in [t for t, j in self._track_landmark.items() if j in bad_set]:
                self._retired_tracks.add(tid)  # its track drifted: never a landmark again
                del self._track_landmark[tid]

    def _landmark_of(self, track_id: int) -> int:
        j = self._track_landmark.get(track_id, -1)
        if j >= 0 and j not in self.landmarks:  # marginalised or discarded
            del self._track_landmark[track_id]
            return -1
        return j

    def _restart(self, t_us: int, why: str, keep_velocity: bool = True) -> None:
        """A new window. Lost tracking (``keep_velocity=False``) also forgets the motion: the
        steps of the loss were extrapolations, and the restart's pose (the last of them) starts
        the history alone, so the steps until a new map stand still instead of running on at
        the old velocity. A window gtsam could not solve keeps the last pose to extrapolate from
        (its keyframe's pose was measured)."""
        log.warning("t=%.3f s: restarting the sliding window (%s)", t_us * 1e-6, why)
        self._fail(t_us, "restart", why)
        self.window.reset()
        self._history.poses = self._history.poses[-1:] if keep_velocity else []
        self._track_landmark.clear()
        self._ref = None
        self._pnp_failures = self._step_failures = 0
        self.counts.resets += 1

    def _fail(self, t_us: int, kind: str, detail: str) -> None:
        self.failures_by_kind[kind] = self.failures_by_kind.get(kind, 0) + 1
        if len(self.failures) < MAX_LISTED_FAILURES:  # bounded on long sequences
            self.failures.append(Failure(t_us, kind, detail))
