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
slow drift. Statistics and the CSV start at each track's second step: at its first the error
is 0 by construction.

With ``hybrid`` tracks the frame camera's observations are also split by what KLT did at that
frame (``at_frames_by_klt``): confirmed (and never left unconfirmed before), unconfirmed (the
track kept the event network's prediction), and confirmed after an earlier unconfirmed frame
(KLT then follows whatever lies at the predicted position, so such a track seldom comes back
to its point).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evvo.backend.geometry import pixel_rays, reprojection_error_px, transform_points
from evvo.config import EvvoConfig, TrackMode
from evvo.errors import GroundTruthError
from evvo.frontend.depth import MAP_CAMERA, GTDepth
from evvo.frontend.track_sources import track_steps
from evvo.outputs import prepare_out_dir, writing_to
from evvo.pipeline import time_span_us
from evvo.progress import ProgressBar
from evvo.sequence.calib import undistort_points
from evvo.sequence.m3ed import Sequence
from evvo.tools.simulate.motion import SinusoidMotion
from evvo.tools.simulate.run import recorded_motion

AGE_BINS_S = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, float("inf"))
# the hybrid frame observations by what KLT did there (``at_frames_by_klt``), with their labels
KLT_CLASSES = {
    "confirmed": "confirmed by KLT",
    "unconfirmed": "unconfirmed (event prediction kept)",
    "after_unconfirmed": "confirmed after an unconfirmed frame",
}
ERRORS_CSV = "track_errors.csv"
PLOT_NAME = "track_errors.png"
MOTION_TOLERANCE_M = 1e-4


class TrackErrors:
    """Per-observation errors of the tracks, appended step by step."""

    def __init__(self, slip_px: float):
        self.slip_px = slip_px
        self.rows: list[tuple] = []  # (t_us, camera, ids (N,), uv (N, 2), error (N,), age_us (N,))
        self._last: dict[tuple[str, int], float] = {}  # (camera, id) -> error at its last step
        self.slips: dict[str, int] = {}
        self.tracks_with_slip: set[int] = set()
        self._by_klt: dict[str, list[np.ndarray]] = {}  # KLT_CLASSES key -> [(N,) px errors]
        self._ever_unconfirmed: set[int] = set()  # tracks KLT left unconfirmed at some frame

    def add(
        self,
        t_us: int,
        camera: str,
        ids: np.ndarray,
        uv_px: np.ndarray,
        error_px: np.ndarray,
        age_us: np.ndarray,
        klt_confirmed: np.ndarray | None = None,
    ) -> None:
        """One step of ``camera``: track ids (N,), undistorted positions (N, 2) px, errors (N,)
        px and ages (N,) us (0: the track's first step, counted in no statistic); at a
        ``hybrid`` frame, whether KLT confirmed each position (N,) bool (then call
        :meth:`note_unconfirmed` with the whole step's tracks)."""
        previous = np.array([self._last.get((camera, int(k)), np.nan) for k in ids])
        slipped = error_px - previous > self.slip_px  # NaN (first step here): no slip
        self.slips[camera] = self.slips.get(camera, 0) + int(slipped.sum())
        self.tracks_with_slip.update(int(k) for k in ids[slipped])
        self._last.update(((camera, int(k)), float(e)) for k, e in zip(ids, error_px, strict=True))
        later = age_us > 0
        self.rows.append((t_us, camera, ids[later], uv_px[later], error_px[later], age_us[later]))
        if klt_confirmed is not None:
            self._add_klt(ids, error_px, klt_confirmed, later)

    def note_unconfirmed(self, ids: np.ndarray, klt_confirmed: np.ndarray) -> None:
        """Remember the tracks (N,) KLT left unconfirmed at a frame ((N,) bool False), judged
        there or not: their later frames count as ``after_unconfirmed``."""
        self._ever_unconfirmed.update(int(k) for k in ids[~klt_confirmed])

    def _add_klt(
        self, ids: np.ndarray, error_px: np.ndarray, confirmed: np.ndarray, later: np.ndarray
    ) -> None:
        """Errors (N,) px of a frame's tracks ids (N,) into the KLT classes: ``confirmed``
        (N,) bool at this frame, ``later`` (N,) bool past the track's first step."""
        before = np.array([int(k) in self._ever_unconfirmed for k in ids], bool)
        classes = {
            "confirmed": confirmed & ~before,
            "unconfirmed": ~confirmed,
            "after_unconfirmed": confirmed & before,
        }
        for name, sel in classes.items():
            self._by_klt.setdefault(name, []).append(error_px[sel & later])

    def summary(self, camera: str | None = None) -> dict:
        rows = [r for r in self.rows if camera is None or r[1] == camera]
        error = np.concatenate([r[4] for r in rows]) if rows else np.zeros(0)
        age_s = np.concatenate([r[5] for r in rows]) * 1e-6 if rows else np.zeros(0)
        slips = sum(self.slips.values()) if camera is None else self.slips.get(camera, 0)
        stats = _error_stats(error)
        out = {"num_observations": stats.pop("num_observations"), "num_slips": slips, **stats}
        if not len(error):
            return out
        lower, by_age = 0.0, []
        for upper in AGE_BINS_S:
            sel = (age_s >= lower) & (age_s < upper)
            if sel.any():
                by_age.append([lower, upper, int(sel.sum()), float(np.median(error[sel]))])
            lower = upper
        out["median_error_px_by_age_s"] = by_age  # [from, to, observations, median]
        return out

    def klt_summary(self) -> dict | None:
        """The frame camera's errors per KLT outcome (:data:`KLT_CLASSES`); None without
        ``hybrid`` frames."""
        if not self._by_klt:
            return None
        return {name: _error_stats(np.concatenate(self._by_klt[name])) for name in KLT_CLASSES}

    def write_csv(self, path: Path, t_origin_us: int) -> None:
        """Every counted observation; times in s from ``t_origin_us``."""
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "camera", "track_id", "u_px", "v_px", "error_px", "age_s"])
            for t_us, camera, ids, uv, error, age_us in self.rows:
                t_s = f"{(t_us - t_origin_us) * 1e-6:.6f}"
                for k, (u, v), e, a in zip(ids, uv, error, age_us, strict=True):
                    uve = [f"{u:.3f}", f"{v:.3f}", f"{e:.4f}"]
                    w.writerow([t_s, camera, int(k), *uve, f"{a * 1e-6:.6f}"])


def _error_stats(error: np.ndarray) -> dict:
    """Count, median, p90, mean and the shares within 1 / 3 px of errors (N,) px."""
    out: dict = {"num_observations": len(error)}
    if len(error):
        out.update(
            median_error_px=float(np.median(error)),
            p90_error_px=float(np.percentile(error, 90)),
            mean_error_px=float(error.mean()),
            within_1px=float((error <= 1.0).mean()),
            within_3px=float((error <= 3.0).mean()),
        )
    return out


class _ExactPoses:
    """The simulation's motion with the interface of the GT poses (for :class:`GTDepth`)."""

    def __init__(self, motion: SinusoidMotion, origin_us: int):
        self.motion, self.origin_us = motion, origin_us

    def interpolate(self, t_us) -> np.ndarray:
        return self.motion.poses((np.atleast_1d(t_us) - self.origin_us).astype(np.float64))

    def covers(self, t_us) -> np.ndarray:
        return np.ones(np.shape(np.atleast_1d(t_us)), bool)


def plot_track_errors(errors: TrackErrors, path: Path, title: str, t_origin_us: int) -> Path:
    """Per camera over time: the median and p90 of the step's errors (log scale), the tracks
    judged at each step, and the slips."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (err_ax, n_ax) = plt.subplots(
        2, 1, figsize=(10, 6), sharex=True, constrained_layout=True, height_ratios=(2, 1)
    )
    for k, camera in enumerate(sorted(errors.slips)):
        rows = [r for r in errors.rows if r[1] == camera and len(r[4])]
        if not rows:
            continue
        t_s = np.array([(r[0] - t_origin_us) * 1e-6 for r in rows])
        median = np.array([np.median(r[4]) for r in rows])
        p90 = np.array([np.percentile(r[4], 90) for r in rows])
        err_ax.plot(t_s, np.maximum(median, 1e-3), f"C{k}-", label=f"{camera} median")
        err_ax.plot(t_s, np.maximum(p90, 1e-3), f"C{k}--", label=f"{camera} p90")
        label = f"{camera} ({errors.slips[camera]} slips)"
        n_ax.plot(t_s, [len(r[4]) for r in rows], f"C{k}-", label=label)
    err_ax.set_yscale("log")
    err_ax.set_ylabel("error to the exact projection [px]")
    err_ax.axhline(1.0, color="0.6", lw=0.8)
    err_ax.legend(fontsize="small", ncol=2)
    err_ax.set_title(title)
    n_ax.set_ylabel("tracks judged")
    n_ax.set_xlabel("time [s]")
    n_ax.legend(fontsize="small")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def evaluate_pipeline_tracks(
    sequence: str,
    config: EvvoConfig,
    data_root: Path | str | None = None,
    out_dir: Path | None = None,
    slip_px: float = 3.0,
    progress: bool = False,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Errors of the pipeline's tracks against the exact projections of their points.

    Returns the summary (overall and per camera; times in s from the sequence's start); with
    ``out_dir`` (created and checked before the work: a one-line
    :class:`~evvo.errors.OutputError`) also writes it as ``metrics.json``, the
    observations to ``track_errors.csv`` and a plot of the errors over time,
    ``track_errors.png``. ``on_result`` gets the summary before those files are written (the
    CLI shows it there, so a failing write loses no figure).
    """
    out_dir = prepare_out_dir(out_dir)
    with Sequence.open(sequence, data_root) as seq:
        pose_gt = seq.pose_gt
        if pose_gt is None:
            raise GroundTruthError(f"{seq.name}: --pipeline needs the GT poses")
        if seq.depth_gt is None and config.tracker.mode != TrackMode.gt:
            raise GroundTruthError(
                f"{seq.name}: --pipeline needs the GT depth maps ({seq.paths.depth_gt.name}) "
                "for the points of tracks other than gt"
            )
        motion = recorded_motion(seq.paths.data)
        origin_us = int(pose_gt.t_us[0])  # the simulation's t = 0
        exact = _ExactPoses(motion, origin_us)
        off_m = float(
            np.abs(exact.interpolate(pose_gt.t_us)[:, :3, 3] - pose_gt.T_world_cam[:, :3, 3]).max()
        )
        if off_m > MOTION_TOLERANCE_M:
            raise GroundTruthError(
                f"{seq.name}: the GT poses differ from its simulation record by {off_m:.3g} m "
                "(made by another simulator version?)"
            )
        cameras = (config.data.event_camera, config.data.frame_camera)
        calib = {name: seq.calibration(name) for name in cameras}
        # the motion is the left event camera's (the simulator's body, the GT poses' camera)
        T_left_cam = {name: seq.transform(MAP_CAMERA, name) for name in cameras}
        depth = GTDepth(seq, config, poses=exact)
        start_us = seq.time_range_us()[0]
        t0, t1 = time_span_us(seq, config)
        errors = TrackErrors(slip_px)
        points_world: dict[int, np.ndarray] = {}  # track id -> (3,), NaN: not judged
        first_us: dict[int, int] = {}
        bar = ProgressBar(progress, (t1 - t0) * 1e-6, f"{seq.name} [{config.tracker.mode.value}]")
        t_done = t0
        try:
            for step in track_steps(seq, config, t0, t1):
                K = calib[step.camera].K
                uv = undistort_points(step.uv_px, K, calib[step.camera].distortion, P=K)
                T_world_cam = exact.interpolate(step.t_us)[0] @ T_left_cam[step.camera]
                new = np.array([int(k) not in points_world for k in step.ids], bool)
                if new.any():
                    z, _ = depth(step, new)
                    p_world = transform_points(T_world_cam, pixel_rays(K, uv[new]) * z[:, None])
                    for k, p in zip(step.ids[new], p_world, strict=True):
                        points_world[int(k)] = p
                        first_us[int(k)] = step.t_us
                p_world = np.array([points_world[int(k)] for k in step.ids]).reshape(-1, 3)
                judged = np.isfinite(p_world).all(axis=1)
                error = reprojection_error_px(K, T_world_cam, p_world[judged], uv[judged])
                keep = np.isfinite(error)  # inf: behind the camera, not judged
                ids = step.ids[judged][keep]
                age_us = np.array([step.t_us - first_us[int(k)] for k in ids], np.int64)
                confirmed = step.klt_confirmed
                if confirmed is not None:
                    confirmed = confirmed[judged][keep]
                errors.add(
                    step.t_us, step.camera, ids, uv[judged][keep], error[keep], age_us, confirmed
                )
                if step.klt_confirmed is not None:
                    errors.note_unconfirmed(step.ids, step.klt_confirmed)
                bar.advance((step.t_us - t_done) * 1e-6, f"{(step.t_us - t0) * 1e-6:.2f} s")
                t_done = step.t_us
        finally:
            bar.close()
    judged_ids = [k for k, p in points_world.items() if np.isfinite(p).all()]
    result = {
        "sequence": seq.name,
        "tracks": config.tracker.mode.value,
        "t0_s": (t0 - start_us) * 1e-6,
        "t1_s": (t_done - start_us) * 1e-6,
        "slip_px": slip_px,
        "num_tracks": len(judged_ids),
        "num_tracks_without_depth": len(points_world) - len(judged_ids),
        "num_tracks_with_slip": len(errors.tracks_with_slip),
        **errors.summary(),
        "per_camera": {name: errors.summary(name) for name in sorted(errors.slips)},
    }
    by_klt = errors.klt_summary()
    if by_klt is not None:
        result["at_frames_by_klt"] = by_klt
    if on_result is not None:
        on_result(result)
    if out_dir is not None:
        with writing_to(out_dir, "the track errors"):
            errors.write_csv(out_dir / ERRORS_CSV, start_us)
            title = f"{seq.name}: {config.tracker.mode.value} tracks"
            plot_track_errors(errors, out_dir / PLOT_NAME, title, start_us)
            (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    return result
