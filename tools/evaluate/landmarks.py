"""A run's landmarks against the GT depth: how far each one's depth is off, and since when.

Each landmark of ``landmarks.ply`` carries where it was born: the keyframe time, the camera
and the (undistorted) pixel of the track it was made for (a landmark kept across a window
restart is made again there, so it is born at the restart's keyframe). Its GT point is that
pixel's ray at the GT depth (the GT depth maps, through the GT poses:
:meth:`GTDepth.from_maps`). Two errors:

- **in its camera**: the landmark's final estimate moved into its birth camera by the run's
  own final pose of that keyframe (``keyframes.tum``, else ``trajectory.tum``), against the GT
  point in that camera. The signed relative depth error ``(z_est - z_gt) / z_gt`` tells a
  map that sits short (< 0) or long (> 0) of the scene whatever the trajectory's drift: the
  scale error a disparity bias gives;
- **in the world**: the estimate moved into the GT world by the "origin" alignment (the
  trajectory's first pose onto the GT pose at its stamp), against the GT point there; it
  holds the trajectory's drift up to the birth as well.

Both are also given per birth-time bin, so a run that goes wrong shows when its map did.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from evvo.backend.geometry import transform_points
from evvo.config import EvvoConfig, load_config
from evvo.errors import ConfigError, GroundTruthError, OutputError
from evvo.frontend.depth import MAP_CAMERA, GTDepth
from evvo.outputs import (
    KEYFRAMES,
    LANDMARKS,
    RUN_INFO,
    TRAJECTORY,
    prepare_out_dir,
    read_ply_landmarks,
    read_run_info,
    writing_to,
)
from evvo.sequence.calib import invert_se3
from evvo.sequence.m3ed import Sequence
from evvo.tools.evaluate.trajectory import Trajectory, TrajectoryError, read_tum

log = logging.getLogger(__name__)

RANGE_BINS_M = (0.0, 2.0, 5.0, 10.0, np.inf)
STAMP_SLACK_S = 1e-6  # TUM stamps are written to the microsecond


@dataclass(frozen=True)
class LandmarkErrors:
    """Per landmark with a GT point (M of them).

    Attributes:
        t_s: (M,) birth times, s.
        z_gt_m: (M,) GT depth along the birth camera's z, m.
        z_est_m: (M,) the estimate's depth in its birth camera (the run's pose), m.
        offset_cam_m: (M, 3) estimate minus GT point in the birth camera, m.
        offset_world_m: (M, 3) estimate minus GT point in the GT world, origin-aligned, m.
    """

    t_s: np.ndarray
    z_gt_m: np.ndarray
    z_est_m: np.ndarray
    offset_cam_m: np.ndarray
    offset_world_m: np.ndarray

    @property
    def relative_depth_error(self) -> np.ndarray:
        return (self.z_est_m - self.z_gt_m) / self.z_gt_m


def evaluate_run_landmarks(
    run_dir: Path,
    sequence: str | None = None,
    data_root: Path | str | None = None,
    out_dir: Path | None = None,
    bin_s: float = 0.25,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """The landmark report of the run in ``run_dir`` against ``sequence`` (default: the one
    its run.json names, under the data root it names); the run's own config (run.json) says
    which camera is the body and how the GT depth is looked up. With ``out_dir`` also writes
    :func:`write_outputs`' files; ``on_result`` gets the report before they are written."""
    run_dir = Path(run_dir)
    _check_bin(bin_s)
    out_dir = prepare_out_dir(out_dir)
    run = read_run_info(run_dir, need_sequence=False)
    if sequence is None:
        sequence = run.get("sequence")
        if not sequence:
            raise ConfigError(f"{run_dir / RUN_INFO}: names no sequence: give --sequence")
        if data_root is None:
            data_root = run.get("data_root")
    config = _run_config(run, run_dir)
    with Sequence.open(sequence, data_root) as seq:
        errors, counts = landmark_errors(run_dir, seq, config)
        report = landmark_report(errors, counts, bin_s)
        report = {"run": str(run_dir), "sequence": seq.name, **report}
    if on_result is not None:
        on_result(report)
    if out_dir is not None:
        write_outputs(report, errors, out_dir)
    return report


def landmark_report(errors: LandmarkErrors, counts: dict, bin_s: float = 0.25) -> dict:
    """``counts``, the overall figures (:func:`_stats`), and the same per GT range bin
    (``by_gt_range_m``) and per birth-time bin of ``bin_s`` (``by_birth_time_s``)."""
    _check_bin(bin_s)
    report = {**counts, **_stats(errors)}
    z = errors.z_gt_m
    report["by_gt_range_m"] = []
    for lo, hi in pairwise(RANGE_BINS_M):
        inside = (z >= lo) & (z < hi)
        if inside.any():
            bounds = [lo, None if np.isinf(hi) else hi]
            report["by_gt_range_m"].append({"range_m": bounds, **_stats(_select(errors, inside))})
    report["by_birth_time_s"] = []
    if len(z):
        t0 = float(np.floor(errors.t_s.min() / bin_s) * bin_s)
        which = np.floor((errors.t_s - t0) / bin_s + 1e-9).astype(np.int64)
        for b in np.unique(which).tolist():
            bounds = [t0 + b * bin_s, t0 + (b + 1) * bin_s]
            report["by_birth_time_s"].append({"t_s": bounds, **_stats(_select(errors, which == b))})
    return report


def _check_bin(bin_s: float) -> None:
    if not (np.isfinite(bin_s) and bin_s > 0):
        raise ConfigError(f"--bin {bin_s}: must be a number > 0 (seconds)")


def _run_config(run: dict, run_dir: Path) -> EvvoConfig:
    """The run's config; where this evvo cannot read it (a run.json from another version),
    the defaults with the run's event camera."""
    data = run.get("config")
    try:
        return EvvoConfig.model_validate(data)
    except ValidationError:
        camera = (
            (data or {}).get("data", {}).get("event_camera") if isinstance(data, dict) else None
        )
        log.warning("%s: its config does not validate here, using the defaults", run_dir / RUN_INFO)
        return load_config(None, [f"data.event_camera={camera}"] if camera else [])


def landmark_errors(
    run_dir: Path, seq: Sequence, config: EvvoConfig
) -> tuple[LandmarkErrors, dict]:
    """The errors of the landmarks of ``run_dir`` (a finished ``evvo run`` output folder) that
    have a GT point, and the counts ``num_landmarks``, ``num_with_birth`` (files written before
    landmarks carried their birth have none), ``num_with_gt``."""
    run_dir = Path(run_dir)
    for name, gt in (("depth maps", seq.depth_gt), ("poses", seq.pose_gt)):
        if gt is None:
            raise GroundTruthError(f"{seq.name}: evaluating landmarks needs the GT {name}")
    path = run_dir / LANDMARKS
    if not path.is_file():
        raise OutputError(f"{path}: no such file (a run with output.write_landmarks=false?)")
    landmarks, cameras = read_ply_landmarks(path)
    counts = {"num_landmarks": len(landmarks)}
    has_birth = np.isfinite(landmarks["t_s"])
    counts["num_with_birth"] = int(has_birth.sum())
    if len(landmarks) and not has_birth.any():
        raise OutputError(f"{path}: its landmarks carry no birth (written by an older evvo)")
    landmarks = landmarks[has_birth]
    body = config.data.event_camera
    poses = _run_poses(run_dir)
    T_map_body = seq.transform(MAP_CAMERA, body)
    t_first_us = round(poses.t_s[0] * 1e6)
    if not seq.pose_gt.covers(np.array([t_first_us]))[0]:
        raise GroundTruthError(f"{seq.name}: the GT poses do not cover the run's first pose")
    T_gtw_body0 = seq.pose_gt.interpolate(np.array([t_first_us]))[0] @ T_map_body
    T_gtw_estw = T_gtw_body0 @ invert_se3(poses.T_world_cam[0])
    depth = GTDepth(seq, config)
    views = {
        i: (name, seq.calibration(name), seq.transform(body, name))
        for i, name in enumerate(cameras)
    }
    parts = []
    for t_s in np.unique(landmarks["t_s"]).tolist():  # time first: GTDepth caches one map
        born = landmarks[landmarks["t_s"] == t_s]
        for index in np.unique(born["camera"]).tolist():
            if index not in views:
                raise OutputError(f"{path}: a landmark's camera index {index} is not in its header")
            camera, calib, T_body_cam = views[index]
            at = born[born["camera"] == index]
            parts.append(
                _errors_at(
                    at, t_s, camera, calib, T_body_cam, T_map_body, poses, T_gtw_estw, depth, seq
                )
            )
    parts = [p for p in parts if p is not None]
    if parts:
        errors = LandmarkErrors(
            *(np.concatenate(f) for f in zip(*(_fields(p) for p in parts), strict=True))
        )
    else:
        errors = LandmarkErrors(
            np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        )
    counts["num_with_gt"] = len(errors.t_s)
    return errors, counts


def _fields(e: LandmarkErrors) -> tuple:
    return e.t_s, e.z_gt_m, e.z_est_m, e.offset_cam_m, e.offset_world_m


def _select(e: LandmarkErrors, mask: np.ndarray) -> LandmarkErrors:
    return LandmarkErrors(*(f[mask] for f in _fields(e)))


def _errors_at(at, t_s, camera, calib, T_body_cam, T_map_body, poses, T_gtw_estw, depth, seq):
    """The errors of the landmarks ``at`` (structured rows) born at ``t_s`` in ``camera``;
    None where the run has no pose then or the GT gives none of them a depth."""
    T_estw_body = _pose_at(poses, t_s)
    if T_estw_body is None:
        return None
    t_us = round(t_s * 1e6)
    uv = np.column_stack([at["u"], at["v"]]).astype(np.float64)
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(calib.K).T  # z = 1
    z_gt = depth.from_maps(camera, calib.project(rays), t_us)
    ok = np.isfinite(z_gt) & (z_gt > 0)
    if not ok.any():
        return None
    p_est_w = np.column_stack([at["x"], at["y"], at["z"]]).astype(np.float64)[ok]
    p_gt_cam = rays[ok] * z_gt[ok, None]
    p_est_cam = transform_points(invert_se3(T_estw_body @ T_body_cam), p_est_w)
    T_gtw_cam = seq.pose_gt.interpolate(np.array([t_us]))[0] @ T_map_body @ T_body_cam
    p_gt_w = transform_points(T_gtw_cam, p_gt_cam)
    p_est_gtw = transform_points(T_gtw_estw, p_est_w)
    n = int(ok.sum())
    return LandmarkErrors(
        np.full(n, t_s), z_gt[ok], p_est_cam[:, 2], p_est_cam - p_gt_cam, p_est_gtw - p_gt_w
    )


def _run_poses(run_dir: Path) -> Trajectory:
    """The run's final keyframe poses and, between them, its step poses, one per stamp."""
    try:
        steps = read_tum(run_dir / TRAJECTORY)
    except TrajectoryError as err:
        raise OutputError(str(err)) from None
    path = run_dir / KEYFRAMES
    if not path.is_file():
        return steps
    try:
        keyframes = read_tum(path)
    except TrajectoryError:
        return steps  # a run that made no keyframe has an empty file
    t = np.concatenate([keyframes.t_s, steps.t_s])
    T = np.concatenate([keyframes.T_world_cam, steps.T_world_cam])
    _, first = np.unique(np.round(t * 1e6).astype(np.int64), return_index=True)  # keyframes win
    return Trajectory(t[first], T[first], steps.name)


def _pose_at(poses: Trajectory, t_s: float) -> np.ndarray | None:
    i = int(np.searchsorted(poses.t_s, t_s - STAMP_SLACK_S))
    if i < len(poses) and abs(poses.t_s[i] - t_s) <= STAMP_SLACK_S:
        return poses.T_world_cam[i]
    return None


def _stats(e: LandmarkErrors) -> dict:
    if not len(e.t_s):
        return {"num": 0}
    rel = e.relative_depth_error
    cam = np.linalg.norm(e.offset_cam_m, axis=1)
    world = np.linalg.norm(e.offset_world_m, axis=1)
    return {
        "num": len(rel),
        "depth_rel_error_median": float(np.median(rel)),
        "depth_rel_error_abs_median": float(np.median(np.abs(rel))),
        "depth_rel_error_abs_p90": float(np.percentile(np.abs(rel), 90)),
        "share_short": float(np.mean(rel < 0)),
        "offset_cam_median_m": float(np.median(cam)),
        "offset_world_median_m": float(np.median(world)),
        "offset_world_rmse_m": float(np.sqrt(np.mean(world**2))),
    }


def write_outputs(report: dict, errors: LandmarkErrors, out_dir: Path) -> list[Path]:
    """``out_dir/landmarks.json`` (the report), ``landmark_errors.csv`` (per landmark) and
    ``landmarks.png`` (:func:`plot_landmark_errors`); returns their paths."""
    with writing_to(out_dir, "the landmark report"):
        report_path = out_dir / "landmarks.json"
        report_path.write_text(json.dumps(report, indent=2) + "\n")
        csv_path = out_dir / "landmark_errors.csv"
        table = np.column_stack(
            [errors.t_s, errors.z_gt_m, errors.z_est_m, errors.offset_cam_m, errors.offset_world_m]
        )
        header = "t_s,z_gt_m,z_est_m,dx_cam_m,dy_cam_m,dz_cam_m,dx_world_m,dy_world_m,dz_world_m"
        np.savetxt(csv_path, table, fmt="%.6f", delimiter=",", header=header, comments="")
        plot_path = plot_landmark_errors(errors, out_dir / "landmarks.png", report["sequence"])
    return [report_path, csv_path, plot_path]


def plot_landmark_errors(errors: LandmarkErrors, path: Path, title: str) -> Path:
    """The estimate's depth against the GT depth (each landmark in its birth camera), and the
    signed relative depth error over birth time (each landmark, and the median per keyframe)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (depth_ax, time_ax) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    z, rel = errors.z_gt_m, errors.relative_depth_error
    if len(z):
        depth_ax.scatter(z, errors.z_est_m, s=6, alpha=0.5)
        top = float(max(z.max(), np.max(errors.z_est_m, initial=0)))
        depth_ax.plot([0, top], [0, top], color="0.5", lw=0.8, label="exact")
        time_ax.scatter(errors.t_s, 100 * rel, s=6, alpha=0.4, label="landmark")
        t = np.unique(errors.t_s)
        median = [100 * np.median(rel[errors.t_s == k]) for k in t]
        time_ax.plot(t, median, "C1.-", label="median at the keyframe")
    depth_ax.set_xlabel("GT depth in its birth camera [m]")
    depth_ax.set_ylabel("estimated depth [m]")
    depth_ax.set_title(title)
    depth_ax.legend(fontsize="small")
    time_ax.axhline(0.0, color="0.5", lw=0.8)
    time_ax.set_xlabel("birth time [s]")
    time_ax.set_ylabel("(z_est - z_gt) / z_gt [%]")
    time_ax.legend(fontsize="small")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
