"""Sliding-window bundle adjustment: a gtsam fixed-lag smoother over keyframes and landmarks.

Variables are keyframe poses ``x<k>`` (``T_world_body``, the body being the left event camera)
and landmarks ``l<j>`` (world points). Factors:

- a projection factor (``GenericProjectionFactorCal3_S2`` with the camera's ``body_P_sensor``,
  Huber kernel) per observation, in any camera of the rig;
- a range factor (Huber kernel) when a landmark is created, from the depth the disparity
  module (or GT) gave, which fixes the scale: by default (``backend.range_model:
  inverse_range``) a Gaussian in ``1 / range`` (a ``CustomFactor``), which is how a
  disparity's error maps to depth: a disparity 1 px too small pushes a far point much farther
  than one 1 px too large pulls it nearer; ``range`` gives gtsam's ``RangeFactor3D``, a
  Gaussian in range; optionally
  (``backend.range_every_keyframe``) one more at each later keyframe that measures the
  landmark's depth again (:class:`Ranges`), so a long track's depth is the average of its
  measurements, not its first one;
- a prior on the first pose (and on the first pose after a reset), and on the keyframe that
  brings the window's first landmarks (``backend.anchor_first_map``: the first keyframe may
  have none, a learned depth needs two frames), and a weak between factor from one keyframe
  to the next, so a keyframe that sees few landmarks stays determined.

Every observed landmark's timestamp is refreshed at each update; what leaves the lag is
marginalised by the smoother, and :meth:`SlidingWindow.update` drops it from ``landmarks``, so
no factor ever refers to a marginalised key.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from evvo.backend.geometry import (
    from_pose3,
    inverse_range_error,
    pose_is_sane,
    reprojection_error_px,
    to_pose3,
)
from evvo.config import BackendConfig, RangeModel, SmootherKind
from evvo.errors import BackendError
from evvo.sequence.calib import invert_se3

log = logging.getLogger(__name__)

PRIOR_SIGMAS = np.array([1e-3] * 3 + [1e-3] * 3)  # rotation rad, translation m (gtsam order)
BETWEEN_SIGMAS = np.array([0.3] * 3 + [0.5] * 3)  # weak: only keeps sparse keyframes determined
# a landmark closer than this in front of a camera that saw it (or behind it) is retired, m
MIN_DEPTH_M = 0.05
PIN_SIGMA_M = 1.0  # the prior that keeps a retired landmark determined, m
MAX_COORDINATE_M = 1e6  # an estimate farther than this from the origin has exploded, m


def X(k: int) -> int:
    return gtsam.symbol("x", k)


def L(j: int) -> int:
    return gtsam.symbol("l", j)


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera on the rig: ``K`` (3, 3), ``T_body_cam`` (4, 4)."""

    K: np.ndarray
    T_body_cam: np.ndarray

    def cal3(self) -> gtsam.Cal3_S2:
        K = self.K
        return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])


@dataclass
class Observations:
    """Landmarks ``ids`` (N,) seen by ``camera`` at undistorted pixels ``uv_px`` (N, 2)."""

    camera: str
    ids: np.ndarray
    uv_px: np.ndarray


@dataclass
class NewLandmarks:
    """Landmarks created at this keyframe: ``ids`` (M,), world points (M, 3) as initial values,
    range from the body origin (M,) m with its sigma (M,) m."""

    ids: np.ndarray
    p_world: np.ndarray
    range_m: np.ndarray
    range_sigma_m: np.ndarray

    @staticmethod
    def empty() -> NewLandmarks:
        return NewLandmarks(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0))


@dataclass
class Ranges:
    """Depths measured again at this keyframe: landmark ``ids`` (M,), range from the body origin
    (M,) m with its sigma (M,) m."""

    ids: np.ndarray
    range_m: np.ndarray
    range_sigma_m: np.ndarray

    @staticmethod
    def empty() -> Ranges:
        return Ranges(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))


@dataclass
class WindowState:
    """Current estimates: keyframe poses by index and landmark positions by id."""

    poses: dict[int, np.ndarray] = field(default_factory=dict)
    landmarks: dict[int, np.ndarray] = field(default_factory=dict)


class SlidingWindow:
    """Keyframe poses and landmarks inside ``backend.lag_s``, optimised by gtsam."""

    def __init__(self, cameras: dict[str, PinholeCamera], config: BackendConfig):
        self.cameras = cameras
        self.config = config
        self._cal = {name: cam.cal3() for name, cam in cameras.items()}
        self._body_P = {name: to_pose3(cam.T_body_cam) for name, cam in cameras.items()}
        base = gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma_px)
        huber = gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k)
        self._pixel_noise = gtsam.noiseModel.Robust.Create(huber, base)
        self.state = WindowState()
        self.retired = np.zeros(0, np.int64)  # landmarks the last update retired (behind)
        self._seen_by: dict[int, set[tuple[int, str]]] = {}  # landmark -> (keyframe, camera)
        self._to_pin: dict[int, np.ndarray] = {}  # retired landmarks, pinned in this update
        # discarded landmarks still in the window (their old factors too): id -> estimate
        self._discarded: dict[int, np.ndarray] = {}
        self._last_seen_s: dict[int, float] = {}
        self._last_keyframe: tuple[int, float] | None = None
        self.num_updates = 0
        # landmarks whose estimate is not final (outliers, behind a camera, superseded) since
        # the last take_rejected(); kept over a reset, so the outputs never write them
        self._rejected: set[int] = set()
        self.reset()

    def reset(self) -> None:
        """Start an empty window (after tracking loss); keyframe indices keep counting."""
        if self.config.smoother == SmootherKind.incremental:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(0.01)
            params.relinearizeSkip = 1
            params.setFactorization(self.config.factorization.name.upper())
            self._smoother = gtsam.IncrementalFixedLagSmoother(self.config.lag_s, params)
        else:
            self._smoother = gtsam.BatchFixedLagSmoother(self.config.lag_s)
        self.state = WindowState()
        self.retired = np.zeros(0, np.int64)
        self._seen_by = {}
        self._to_pin = {}
        self._discarded = {}
        self._last_seen_s = {}
        self._last_keyframe = None
        # a landmark was inserted since the reset (read in update() only; an update that fails
        # after setting it is followed by a reset). A window emptied by the lag keeps it: at the
        # defaults (keyframes at most 0.5 s apart, 1 s lag) a keyframe pose always remains
        self._had_landmarks = False

    @property
    def is_empty(self) -> bool:
        return self._last_keyframe is None

    def update(
        self,
        keyframe: int,
        t_s: float,
        guess_T_world_body: np.ndarray,
        observations: list[Observations],
        new: NewLandmarks,
        ranges: Ranges | None = None,
    ) -> np.ndarray:
        """Add keyframe ``keyframe`` at ``t_s`` with its observations, the landmarks it creates
        and the depths it measures again; returns its optimised ``T_world_body``. Observations
        and ranges of landmarks not in the window are ignored.

        Raises:
            BackendError: gtsam could not solve the window (the caller resets it).
        """
        self._forget_old(t_s)
        graph = gtsam.NonlinearFactorGraph()
        self.retired = self._retire_behind()
        self._pin_removed(graph)
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        xk = X(keyframe)
        values.insert(xk, to_pose3(guess_T_world_body))
        stamps[xk] = t_s
        # the keyframe that brings the first landmarks into the window (since its reset) gets
        # the prior too: the weak between factor from a keyframe without landmarks (the first
        # frame, before any depth) would be all that holds the map where it is, and the whole
        # window (poses and landmarks together, which no other factor resists) drifted by
        # tens of cm (docs/benchmarks.md, 'The window's anchor')
        first_map = not self._had_landmarks and len(new.ids) > 0
        if self._last_keyframe is None or (first_map and self.config.anchor_first_map):
            prior = gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)
            graph.add(gtsam.PriorFactorPose3(xk, to_pose3(guess_T_world_body), prior))
        if self._last_keyframe is not None:
            k_prev, _ = self._last_keyframe
            relative = invert_se3(self.state.poses[k_prev]) @ guess_T_world_body
            between = gtsam.noiseModel.Diagonal.Sigmas(BETWEEN_SIGMAS)
            graph.add(gtsam.BetweenFactorPose3(X(k_prev), xk, to_pose3(relative), between))
        new_ids = set(new.ids.tolist())
        for j, p, r, s in zip(
            new.ids.tolist(), new.p_world, new.range_m, new.range_sigma_m, strict=True
        ):
            if j in self.state.landmarks:
                continue
            values.insert(L(j), np.asarray(p, np.float64))
            self._had_landmarks = True
            graph.add(self._range_factor(xk, j, r, s))
            self.state.landmarks[j] = np.asarray(p, np.float64)
        if ranges is not None:
            for j, r, s in zip(
                ranges.ids.tolist(), ranges.range_m, ranges.range_sigma_m, strict=True
            ):
                if j in self.state.landmarks and j not in new_ids:
                    graph.add(self._range_factor(xk, j, r, s))
                    stamps[L(j)] = t_s  # a factor on it: it stays in the window
                    self._last_seen_s[j] = t_s
        for obs in observations:
            cal, body_P = self._cal[obs.camera], self._body_P[obs.camera]
            for j, uv in zip(obs.ids.tolist(), obs.uv_px, strict=True):
                if j not in self.state.landmarks:
                    continue
                graph.add(
                    gtsam.GenericProjectionFactorCal3_S2(
                        np.asarray(uv, np.float64),
                        self._pixel_noise,
                        xk,
                        L(j),
                        cal,
                        False,
                        False,
                        body_P,
                    )
                )
                stamps[L(j)] = t_s
                self._last_seen_s[j] = t_s
                self._seen_by.setdefault(j, set()).add((keyframe, obs.camera))
        try:
            self._smoother.update(graph, values, stamps)
            if self.config.smoother == SmootherKind.incremental:
                for _ in range(self.config.smoother_iterations - 1):
                    self._smoother.update()
            estimate = self._smoother.calculateEstimate()
        except RuntimeError as err:
            raise BackendError(
                f"smoother update at t={t_s:.3f} s failed: {gtsam_error_summary(err)}"
            ) from None
        self.num_updates += 1
        self._read(estimate, t_s)
        pose = self.state.poses.get(keyframe)
        if pose is None or not pose_is_sane(pose):
            raise BackendError(f"smoother gave no valid pose for keyframe {keyframe}")
        self._last_keyframe = (keyframe, t_s)
        return pose

    def _range_factor(self, xk: int, j: int, range_m: float, sigma_m: float):
        inverse = self.config.range_model == RangeModel.inverse_range
        # d(1/r) = dr / r^2: the same measurement's sigma in inverse range, 1/m
        sigma = float(sigma_m) / float(range_m) ** 2 if inverse else float(sigma_m)
        noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
        if self.config.range_huber_k > 0:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(self.config.range_huber_k)
            noise = gtsam.noiseModel.Robust.Create(huber, noise)
        if not inverse:
            return gtsam.RangeFactor3D(xk, L(j), float(range_m), noise)
        measured = 1.0 / float(range_m)

        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
            pose_key, point_key = this.keys()
            e, H_pose, H_point = inverse_range_error(
                values.atPose3(pose_key), values.atPoint3(point_key), measured
            )
            if H is not None:
                H[0], H[1] = H_pose, H_point
            return np.array([e])

        return gtsam.CustomFactor(noise, [xk, L(j)], error)

    def _retire_behind(self) -> np.ndarray:
        """Retire the landmarks whose estimate lies behind a camera that saw them in the window
        (a depth that is nearly unknown lets a landmark slide along its ray through the
        camera). There gtsam's projection factors have no Jacobian (its cheirality case): with
        every one of them so, only the range factor would hold the landmark, and the next
        relinearisation would find the system indeterminate. A retired landmark gets no new
        factor and is pinned (:meth:`_pin_removed`). A discarded landmark still in the window
        can slide so too, held by its old factors alone: it is pinned the same way. Returns the
        ids (M,) of the live landmarks retired."""
        behind = []
        views: dict = {}  # (keyframe, camera) -> T_cam_world, for this call
        slid = [j for j, p in self._discarded.items() if self._behind_a_camera(j, p, views)]
        for j in slid:
            self._to_pin[j] = self._discarded.pop(j)
        for j, p_world in self.state.landmarks.items():
            if self._behind_a_camera(j, p_world, views):
                behind.append(j)
        if behind or slid:
            log.debug("landmarks behind a camera that saw them, retired: %s %s", behind, slid)
        for j in behind:
            self._to_pin[j] = self.state.landmarks.pop(j)
        self._rejected.update(behind)
        return np.array(behind, np.int64)

    def supersede(self, ids: np.ndarray) -> None:
        """Landmarks of an earlier window carried into this one under new ids (a restart that
        keeps the map): their old estimates are not final either."""
        self._rejected.update(int(j) for j in ids)

    def take_rejected(self) -> set[int]:
        """The landmarks left out since the last call (discarded as outliers, retired behind
        a camera, superseded): not final estimates, unlike those the window marginalises."""
        out, self._rejected = self._rejected, set()
        return out

    def _behind_a_camera(self, j: int, p_world: np.ndarray, views: dict) -> bool:
        """Whether landmark ``j`` at ``p_world`` lies behind a window camera that saw it
        (``views``: the cameras' ``T_cam_world`` by (keyframe, camera), filled as needed)."""
        for k, camera in self._seen_by.get(j, ()):
            T_cam_world = views.get((k, camera))
            if T_cam_world is None:
                T_world_body = self.state.poses.get(k)
                if T_world_body is None:
                    continue  # that keyframe left the window
                T_cam_world = invert_se3(T_world_body @ self.cameras[camera].T_body_cam)
                views[(k, camera)] = T_cam_world
            if (T_cam_world[:3, :3] @ p_world + T_cam_world[:3, 3])[2] < MIN_DEPTH_M:
                return True
        return False

    def _pin_removed(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """A weak prior at its estimate on each landmark just retired: its old factors stay,
        and with all of them without a Jacobian (the landmark behind the cameras) the prior
        keeps it determined until it leaves the window. (Pinning every discarded outlier as
        well changed no failure and made the tuning seeds slightly worse: docs/benchmarks.md;
        only those that slide behind a camera are pinned.)"""
        noise = gtsam.noiseModel.Isotropic.Sigma(3, PIN_SIGMA_M)
        for j, p_world in self._to_pin.items():
            if j in self._last_seen_s:  # not marginalised yet
                graph.add(gtsam.PriorFactorPoint3(L(j), p_world, noise))
        self._to_pin = {}

    def reprojection_errors(self, keyframe: int, obs: Observations) -> np.ndarray:
        """(N,) px error of each observation against the current estimates (inf if unknown)."""
        cam = self.cameras[obs.camera]
        T_world_cam = self.state.poses[keyframe] @ cam.T_body_cam
        known = np.array([j in self.state.landmarks for j in obs.ids.tolist()], bool)
        err = np.full(len(obs.ids), np.inf)
        if known.any():
            p_world = np.array([self.state.landmarks[j] for j in obs.ids[known].tolist()])
            err[known] = reprojection_error_px(cam.K, T_world_cam, p_world, obs.uv_px[known])
        return err

    def discard(self, ids: np.ndarray) -> None:
        """Stop using landmarks (outliers): no new factors; the smoother marginalises them
        (until then they are watched for sliding behind a camera: :meth:`_retire_behind`)."""
        for j in ids.tolist():
            p_world = self.state.landmarks.pop(int(j), None)
            self._rejected.add(int(j))
            if p_world is not None and int(j) in self._last_seen_s:
                self._discarded[int(j)] = p_world

    @property
    def window_size(self) -> tuple[int, int]:
        """(keyframe poses, landmarks) currently in the smoother."""
        return len(self.state.poses), len(self.state.landmarks)

    def _forget_old(self, t_s: float) -> None:
        # the smoother marginalises keys older than t - lag in this update: never refer to them
        horizon = t_s - self.config.lag_s + 1e-6
        for j in [j for j, seen in self._last_seen_s.items() if seen <= horizon]:
            self._last_seen_s.pop(j)
            self.state.landmarks.pop(j, None)
            self._discarded.pop(j, None)
        if self._last_keyframe is not None and self._last_keyframe[1] <= horizon:
            # the previous keyframe leaves the window: the new one needs its own prior
            self._last_keyframe = None

    def _read(self, estimate: gtsam.Values, t_s: float) -> None:
        """The window's poses and landmarks from ``estimate``.

        QR solves windows Cholesky finds indeterminate, but a truly undetermined direction can
        still come back as inf (NaN makes gtsam raise): such an estimate is an error that names
        the variable, as gtsam's own, so the caller restarts without it (nothing is read).

        Raises:
            BackendError: a pose or a window landmark is not finite or absurdly far.
        """
        poses, landmarks = {}, {}
        for key in estimate.keys():
            sym = gtsam.Symbol(key)
            name, index = chr(sym.chr()), int(sym.index())
            if name == "x":
                value = poses[index] = from_pose3(estimate.atPose3(key))
            elif name == "l" and index in self.state.landmarks:  # discarded: not read back
                value = landmarks[index] = np.asarray(estimate.atPoint3(key), np.float64)
            else:
                if name == "l" and index in self._discarded:  # watched, not used
                    self._discarded[index] = np.asarray(estimate.atPoint3(key), np.float64)
                continue
            if not np.all(np.isfinite(value)) or np.abs(value).max() > MAX_COORDINATE_M:
                raise BackendError(
                    f"smoother update at t={t_s:.3f} s gave a non-finite estimate "
                    f"(Symbol: {name}{index})"
                )
        self.state.poses = poses
        self.state.landmarks = landmarks
        self._seen_by = {  # bounded: the window's landmarks, seen from the window's keyframes
            j: {(k, cam) for k, cam in seen if k in poses}
            for j, seen in self._seen_by.items()
            if j in landmarks or j in self._discarded
        }


def gtsam_error_summary(err: BaseException) -> str:
    """The first paragraph of a gtsam exception's text on one line: for an
    ``IndeterminateSystemException``, "Indeterminate linear system detected while working near
    variable ... (Symbol: l12)." without the paragraphs of advice that follow it."""
    paragraphs = [" ".join(p.split()) for p in str(err).strip().split("\n\n")]
    return next((p for p in paragraphs if p), type(err).__name__)
