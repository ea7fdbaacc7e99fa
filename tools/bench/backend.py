"""Backend benchmark: gtsam fixed-lag smoother update latency per keyframe, by window size.

A synthetic scene (seed 0): 2,000 world points 4-12 m in front of a body that moves forward
at 0.4 m/s with a slow sway and yaw, seen by one 320x180 pinhole camera (f = 250 px) with
0.5 px pixel noise. At every keyframe (``KEYFRAME_DT_S`` apart) the camera keeps up to
``tracks`` landmarks tracked (lost ones are replaced by new ones, each with a 1 % range prior,
as the pipeline's disparity gives), and :meth:`SlidingWindow.update` adds the keyframe. The
window size is set by ``backend.lag_s``: lag / keyframe interval keyframes. The latency is the
wall time of one ``update`` (graph building, smoother update, estimate read back), median and
90th percentile over the updates after the window has filled (warm-up excluded).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from evvo.backend.geometry import project_pinhole, se3_exp, transform_points
from evvo.backend.smoother import NewLandmarks, Observations, PinholeCamera, SlidingWindow
from evvo.config import BackendConfig, SmootherKind
from evvo.sequence.calib import invert_se3

K = np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]])
SIZE = (320, 180)
KEYFRAME_DT_S = 0.1
LAGS_S = (0.5, 1.0, 2.0, 4.0)


def body_pose(t_s: float) -> np.ndarray:
    """``T_world_body`` (4, 4) of the synthetic trajectory at ``t_s``."""
    xi = [0.02 * np.sin(t_s), 0.1 * np.sin(0.7 * t_s), 0.0, 0.3 * np.sin(t_s), 0.05 * t_s]
    return se3_exp(np.array([*xi, 0.4 * t_s]))


class SyntheticTracks:
    """Up to ``tracks`` persistent landmark tracks over a random point cloud."""

    def __init__(self, tracks: int, seed: int = 0, num_points: int = 2000):
        self.rng = np.random.default_rng(seed)
        n = num_points
        self.points = np.stack(
            [self.rng.uniform(-6, 6, n), self.rng.uniform(-3, 3, n), self.rng.uniform(4, 30, n)], 1
        )
        self.tracks = tracks
        self.active = np.zeros(0, np.int64)

    def step(self, T_world_body: np.ndarray) -> tuple[Observations, NewLandmarks]:
        p_cam = transform_points(invert_se3(T_world_body), self.points)
        uv, front = project_pinhole(K, p_cam)
        inside = front & (uv[:, 0] > 0) & (uv[:, 0] < SIZE[0])
        inside &= (uv[:, 1] > 0) & (uv[:, 1] < SIZE[1]) & (p_cam[:, 2] > 1.0)
        kept = self.active[inside[self.active]]
        candidates = np.setdiff1d(np.flatnonzero(inside), kept)
        fresh = self.rng.permutation(candidates)[: max(self.tracks - len(kept), 0)]
        self.active = np.concatenate([kept, fresh])
        noisy = uv[self.active] + self.rng.normal(0, 0.5, (len(self.active), 2))
        depth = np.linalg.norm(p_cam[fresh], axis=1)
        new = NewLandmarks(
            fresh.astype(np.int64),
            self.points[fresh],
            depth * (1 + self.rng.normal(0, 0.01, len(fresh))),
            0.01 * depth,
        )
        return Observations("cam", self.active.copy(), noisy), new


def update_latency(
    smoother: SmootherKind, lag_s: float, tracks: int = 64, measured_updates: int = 20
) -> dict:
    """Latency of ``SlidingWindow.update`` once the window of ``lag_s`` is full."""
    # keyframes every KEYFRAME_DT_S, driven here (the lag must exceed the longest gap)
    config = BackendConfig(smoother=smoother, lag_s=lag_s, keyframe_max_interval_s=KEYFRAME_DT_S)
    window = SlidingWindow({"cam": PinholeCamera(K, np.eye(4))}, config)
    scene = SyntheticTracks(tracks)
    warmup = round(lag_s / KEYFRAME_DT_S) + 2
    times, sizes, errors = [], [], []
    for k in range(warmup + measured_updates):
        t_s = k * KEYFRAME_DT_S
        T_true = body_pose(t_s)
        obs, new = scene.step(T_true)
        # the first pose anchors the window: exact, the others 1 cm off as PnP would give
        offset = scene.rng.normal(0, 0.01, 3) if k else np.zeros(3)
        guess = T_true @ se3_exp(np.r_[np.zeros(3), offset])
        start = time.perf_counter()
        pose = window.update(k, t_s, guess, [obs], new)
        elapsed = time.perf_counter() - start
        if k >= warmup:
            times.append(elapsed)
            sizes.append(window.window_size)
            errors.append(float(np.linalg.norm(pose[:3, 3] - T_true[:3, 3])))
    return {
        "smoother": smoother.value,
        "lag_s": lag_s,
        "tracks": tracks,
        "window_keyframes": statistics.median(s[0] for s in sizes),
        "window_landmarks": statistics.median(s[1] for s in sizes),
        "update_ms": 1e3 * statistics.median(times),
        "update_p90_ms": 1e3 * float(np.percentile(times, 90)),
        "position_error_m": statistics.median(errors),
        "updates": measured_updates,
    }


def run_backend_benchmark(
    lags_s: tuple[float, ...] = LAGS_S,
    smoothers: tuple[SmootherKind, ...] = (SmootherKind.incremental, SmootherKind.batch),
    tracks: tuple[int, ...] = (64, 256),
    measured_updates: int = 20,
) -> dict:
    rows = [
        update_latency(smoother, lag, n, measured_updates)
        for smoother in smoothers
        for n in tracks
        for lag in lags_s
    ]
    return {"keyframe_dt_s": KEYFRAME_DT_S, "rows": rows}


def format_backend_report(result: dict) -> str:
    lines = [
        f"Smoother update per keyframe (keyframes {result['keyframe_dt_s']:g} s apart, "
        "synthetic scene, seed 0):",
        "",
        "| smoother | lag [s] | tracks | keyframes in window | landmarks in window "
        "| update ms (median) | update ms (p90) | position error [m] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['smoother']} | {r['lag_s']:g} | {r['tracks']} | {r['window_keyframes']:g} | "
            f"{r['window_landmarks']:g} | {r['update_ms']:.1f} | {r['update_p90_ms']:.1f} | "
            f"{r['position_error_m']:.4f} |"
        )
    return "\n".join(lines)
