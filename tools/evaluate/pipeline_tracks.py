"""How far the pipeline's own tracks are from the points they follow, on a simulated sequence.

``evvo eval-tracks --pipeline``: the track source of ``evvo run`` (its Harris corners, its
re-detection, every tracker step, both cameras) runs alone, without the backend. Each track's
3D point is fixed at its first step: its pixel's depth in the GT depth maps (GT tracks: their
own depth), placed with the exact pose. At every later step the point is projected with the
exact pose of that step's camera; the track's error is the distance (px, undistorted pixels)
between its position and that projection. A rigid-scene tracker that follows its point keeps
the error near 0; a corner where a near edge crosses the far background (no 3D point) drifts.

The exact poses come from the simulation's record (``<name>_simulation.json``), not from the
GT poses (10 Hz on the ``m3ed`` preset, where interpolating them between samples is off by more
than the tracks are); only sequences made by ``evvo simulate`` have it. A track whose first
pixel has no GT depth (off the maps, on a depth edge) is not judged.

A *slip* is a step where a track's error grew by more than ``slip_px`` since its previous step
in the same camera: a jump (a wrong match at a frame, a period of a repeating texture), not
slow drift.
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import numpy as np

from evvo.backend.geometry import transform_points
from evvo.config import EvvoConfig
from evvo.errors import GroundTruthError
from evvo.frontend.depth import GTDepth
from evvo.frontend.track_sources import track_steps
from evvo.pipeline import rig_cameras, time_span_us
from evvo.progress import ProgressBar
from evvo.sequence.calib import invert_se3, undistort_points
from evvo.sequence.m3ed import Sequence
from evvo.tools.simulate.run import recorded_motion

log = logging.getLogger(__name__)

AGE_BINS_S = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, float("inf"))
ERRORS_CSV = "track_errors.csv"
MOTION_TOLERANCE_M = 1e-4


class TrackErrors:
    """Per-observation errors of the tracks (appended step by step, arrays at the end)."""

    def __init__(self, slip_px: float):
        self.slip_px = slip_px
        self.rows: list[tuple] = []  # (t_us, camera, ids (N,), uv (N, 2), error (N,), age_us (N,))
        self._last: dict[tuple[str, int], float] = {}  # (camera, id) -> error at its last step
        self.slips: dict[str, int] = {}
        self.tracks_with_slip: set[int] = set()

    def add(self, t_us: int, camera: str, ids, uv, error, age_us) -> None:
        previous = np.array([self._last.get((camera, int(k)), np.nan) for k in ids])
        slipped = error - previous > self.slip_px  # NaN (first step): no slip
        self.slips[camera] = self.slips.get(camera, 0) + int(slipped.sum())
        self.tracks_with_slip.update(int(k) for k in ids[slipped])
        self._last.update(((camera, int(k)), float(e)) for k, e in zip(ids, error, strict=True))
        self.rows.append((t_us, camera, ids, uv, error, age_us))

    def summary(self, camera: str | None = None) -> dict:
        rows = [r for r in self.rows if camera is None or r[1] == camera]
        error = np.concatenate([r[4] for r in rows]) if rows else np.zeros(0)
        age_s = np.concatenate([r[5] for r in rows]) * 1e-6 if rows else np.zeros(0)
        slips = sum(self.slips.values()) if camera is None else self.slips.get(camera, 0)
        out = {"num_observations": len(error), "num_slips": slips}
        if not len(error):
            return out
        out.update(
            median_error_px=float(np.median(error)),
            p90_error_px=float(np.percentile(error, 90)),
            mean_error_px=float(error.mean()),
            within_1px=float((error <= 1.0).mean()),
            within_3px=float((error <= 3.0).mean()),
        )
        lower, by_age = 0.0, []
        for upper in AGE_BINS_S:
            sel = (age_s >= lower) & (age_s < upper)
            if sel.any():
                by_age.append([lower, upper, int(sel.sum()), float(np.median(error[sel]))])
            lower = upper
        out["median_error_px_by_age_s"] = by_age  # [from, to, observations, median]
        return out

    def write_csv(self, path: Path, t_origin_us: int) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "camera", "track_id", "u_px", "v_px", "error_px", "age_s"])
            for t_us, camera, ids, uv, error, age_us in self.rows:
                t_s = f"{(t_us - t_origin_us) * 1e-6:.6f}"
                for k, (u, v), e, a in zip(ids, uv, error, age_us, strict=True):
                    w.writerow([t_s, camera, int(k), f"{u:.3f}", f"{v:.3f}", f"{e:.4f}", a * 1e-6])


def evaluate_pipeline_tracks(
    sequence: str,
    config: EvvoConfig,
    data_root=None,
    out_dir: Path | None = None,
    slip_px: float = 3.0,
    progress: bool = False,
) -> dict:
    """Errors of the pipeline's tracks against the exact projections of their points.

    Returns the summary (overall and per camera); with ``out_dir`` also writes it as
    ``metrics.json`` and every observation to ``track_errors.csv``.
    """
    with Sequence.open(sequence, data_root) as seq:
        pose_gt = seq.pose_gt
        if pose_gt is None or seq.depth_gt is None:
            raise GroundTruthError(f"{seq.name}: --pipeline needs the GT poses and depth maps")
        motion = recorded_motion(seq.paths.data)
        origin_us = int(pose_gt.t_us[0])
        exact = motion.poses((pose_gt.t_us - origin_us).astype(np.float64))
        off_m = float(np.abs(exact[:, :3, 3] - pose_gt.T_world_cam[:, :3, 3]).max())
        if off_m > MOTION_TOLERANCE_M:
            raise GroundTruthError(
                f"{seq.name}: the GT poses differ from its simulation record by {off_m:.3g} m "
                "(made by another simulator version?)"
            )
        cameras = rig_cameras(seq, config)
        calib = {name: seq.calibration(name) for name in cameras}
        depth = GTDepth(seq, config)
        t0, t1 = time_span_us(seq, config)
        errors = TrackErrors(slip_px)
        points_world: dict[int, np.ndarray] = {}  # track id -> (3,), NaN: not judged
        first_us: dict[int, int] = {}
        bar = ProgressBar(progress, (t1 - t0) * 1e-6, f"{seq.name} [{config.tracker.mode.value}]")
        t_done = t0
        try:
            for step in track_steps(seq, config, t0, t1):
                cam = cameras[step.camera]
                uv = undistort_points(
                    step.uv_px, calib[step.camera].K, calib[step.camera].distortion, P=cam.K
                )
                T_world_cam = motion.pose(float(step.t_us - origin_us)) @ cam.T_body_cam
                new = np.array([int(k) not in points_world for k in step.ids], bool)
                if new.any():
                    z, _ = depth(step, new)
                    rays = (
                        np.column_stack([uv[new], np.ones(int(new.sum()))]) @ np.linalg.inv(cam.K).T
                    )
                    p_world = transform_points(T_world_cam, rays * z[:, None])
                    for k, p in zip(step.ids[new], p_world, strict=True):
                        points_world[int(k)] = p
                        first_us[int(k)] = step.t_us
                p_world = np.array([points_world[int(k)] for k in step.ids]).reshape(-1, 3)
                judged = np.isfinite(p_world).all(axis=1)
                p_cam = transform_points(invert_se3(T_world_cam), p_world[judged])
                with np.errstate(invalid="ignore", divide="ignore"):
                    proj = p_cam[:, :2] / p_cam[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
                error = np.linalg.norm(proj - uv[judged], axis=1)
                error[p_cam[:, 2] <= 0] = np.nan  # behind the camera: not judged
                keep = np.isfinite(error)
                ids = step.ids[judged][keep]
                age_us = np.array([step.t_us - first_us[int(k)] for k in ids], np.int64)
                errors.add(step.t_us, step.camera, ids, uv[judged][keep], error[keep], age_us)
                bar.advance((step.t_us - t_done) * 1e-6, f"{(step.t_us - t0) * 1e-6:.2f} s")
                t_done = step.t_us
        finally:
            bar.close()
    judged_ids = [k for k, p in points_world.items() if np.isfinite(p).all()]
    result = {
        "sequence": seq.name,
        "tracks": config.tracker.mode.value,
        "t0_s": (t0 - origin_us) * 1e-6,
        "t1_s": (t_done - origin_us) * 1e-6,
        "slip_px": slip_px,
        "num_tracks": len(judged_ids),
        "num_tracks_without_depth": len(points_world) - len(judged_ids),
        "num_tracks_with_slip": len(errors.tracks_with_slip),
        **errors.summary(),
        "per_camera": {name: errors.summary(name) for name in sorted(errors.slips)},
    }
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        errors.write_csv(out_dir / ERRORS_CSV, origin_us)
        (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    return result
