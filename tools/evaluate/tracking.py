"""Feature-tracking metrics of the paper (feature age, inlier ratio, expected feature age).

For every GT track the tracker starts at the GT position at the track's start; predictions are
interpolated linearly to the GT sample times. For each threshold tau in 1..31 px:

- a track is an inlier if its error at the first and second GT samples after the start is
  below tau (as the reference evaluation counts it);
- its feature age is the time until the error first exceeds tau (or the tracker loses it),
  divided by the GT track's duration;
- feature age(tau) is the mean over inlier tracks, expected FA(tau) = inlier ratio x that.

The reported numbers are the means over the thresholds.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evvo.config import TrackerConfig
from evvo.errors import GroundTruthError, TrackingError
from evvo.frontend import klt
from evvo.frontend.tracker import inside_image
from evvo.outputs import prepare_out_dir, writing_to
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth

THRESHOLDS_PX = np.arange(1, 32, dtype=np.float64)


@dataclass
class PredictedTrack:
    """A tracker's output for one GT track: positions (K, 2) at times (K,) us, until lost."""

    t_us: np.ndarray
    uv: np.ndarray


def track_metrics(
    gt: list[tuple[np.ndarray, np.ndarray, int, int]],
    predicted: list[PredictedTrack],
    thresholds_px: np.ndarray = THRESHOLDS_PX,
) -> dict:
    """Metrics of predicted tracks against GT tracks ``(t_us, uv, t_start_us, t_end_us)``."""
    if len(gt) != len(predicted):
        raise TrackingError("one prediction per GT track is needed")
    ages = np.full((len(gt), len(thresholds_px)), np.nan)
    inlier = np.zeros((len(gt), len(thresholds_px)), bool)
    used = 0
    for k, ((t_gt, uv_gt, t_start, t_end), pred) in enumerate(zip(gt, predicted, strict=True)):
        alive = (t_gt >= t_start) & (t_gt < t_end)
        t_gt, uv_gt = t_gt[alive], uv_gt[alive]
        if len(t_gt) < 3 or t_end <= t_start:
            continue  # too short to judge
        used += 1
        # after the last prediction the track is lost (no prediction at all: lost at once)
        covered = t_gt <= pred.t_us[-1] if len(pred.t_us) else np.zeros(len(t_gt), bool)
        err = np.full(len(t_gt), np.inf)
        if covered.any():
            u = np.interp(t_gt[covered], pred.t_us, pred.uv[:, 0])
            v = np.interp(t_gt[covered], pred.t_us, pred.uv[:, 1])
            err[covered] = np.hypot(u - uv_gt[covered, 0], v - uv_gt[covered, 1])
        duration = float(t_end - t_start)
        for j, tau in enumerate(thresholds_px):
            inlier[k, j] = bool(np.all(err[1:3] < tau))  # within tau at both first steps
            over = np.flatnonzero(err >= tau)
            t_fail = t_gt[over[0]] if len(over) else t_end
            ages[k, j] = min(float(t_fail - t_start), duration) / duration
    if used == 0:
        raise TrackingError("no GT track long enough to evaluate (3 samples at least)")
    valid = ~np.isnan(ages[:, 0])
    ratio = inlier[valid].mean(axis=0)
    fa = np.array(
        [
            ages[valid & inlier[:, j], j].mean() if (valid & inlier[:, j]).any() else 0.0
            for j in range(len(thresholds_px))
        ]
    )
    return {
        "num_tracks": int(used),
        "inlier_ratio": float(ratio.mean()),
        "feature_age": float(fa.mean()),
        "expected_feature_age": float((ratio * fa).mean()),
        "thresholds_px": thresholds_px.tolist(),
        "inlier_ratio_per_threshold": ratio.tolist(),
        "feature_age_per_threshold": fa.tolist(),
    }


def seen_in_image(
    track, camera: str, uv: np.ndarray, image_size: tuple[int, int], samples=slice(None)
) -> np.ndarray:
    """(S,) bool: ``camera`` sees the GT track at its samples (all, or ``samples``) with the
    positions ``uv`` (S, 2) of its plane inside an image of ``image_size`` (w, h), as far as a
    tracker keeps tracks."""
    return track.visible[camera][samples] & inside_image(uv, image_size)


def gt_tracks_on(
    gt_tracks: TracksGroundTruth,
    camera: str,
    rectified: bool = False,
    image_size: tuple[int, int] | None = None,
) -> tuple[list[tuple[np.ndarray, np.ndarray, int, int]], dict[int, list[int]]]:
    """GT tracks as ``(t_us, uv, t_start_us, t_end_us)`` in ``camera`` (raw or rectified
    pixels), and track ids by start.

    ``image_size`` (w, h) of the plane: each track is judged only while ``camera`` sees it
    inside the image (as far as a tracker keeps tracks: 1 px from the border); it ends at its
    first sample outside, and one that starts outside has no span (``t_end == t_start``). A GT
    track lives as long as the frame camera sees it, and on a side-by-side rig the event camera
    may not see it at all (its event position outside the event image).
    """
    gt, starts = [], {}
    for k in range(len(gt_tracks)):
        tr = gt_tracks.track(k)
        uv = (tr.uv_rect[camera] if rectified else tr.uv[camera]).astype(np.float64)
        t_end = int(tr.t_end_us)
        if image_size is not None:
            inside = seen_in_image(tr, camera, uv, image_size)
            out = np.flatnonzero(~inside & (tr.t_us >= tr.t_start_us))
            if len(out):
                t_end = min(t_end, max(int(tr.t_us[out[0]]), int(tr.t_start_us)))
        gt.append((tr.t_us, uv, tr.t_start_us, t_end))
        starts.setdefault(int(tr.t_start_us), []).append(k)
    return gt, starts


def klt_tracks(
    seq: Sequence, gt_tracks: TracksGroundTruth, camera: str, config: TrackerConfig
) -> tuple[list, list[PredictedTrack]]:
    """Frame-only KLT tracks started at each GT track's start frame and GT position."""
    frames = seq.frames(camera)
    gt, by_time = gt_tracks_on(gt_tracks, camera)
    frame_of = {int(t): i for i, t in enumerate(frames.ts_us)}
    starts = {frame_of[t]: ids for t, ids in by_time.items() if t in frame_of}
    paths: dict[int, list] = {k: [] for k in range(len(gt_tracks))}
    active = np.zeros(0, np.int64)
    pos = np.zeros((0, 2), np.float32)
    prev = None
    last_end = max((g[3] for g in gt), default=0)
    for i in range(len(frames)):
        frame = frames[i]
        if frame.t_us > last_end:
            break
        if prev is not None and len(active):
            pos, ok, _ = klt.track(prev, frame.image, pos, config)
            active, pos = active[ok], pos[ok]
            for k, p in zip(active.tolist(), pos, strict=True):
                paths[k].append((frame.t_us, p))
        new = starts.get(i, [])
        if new:
            uv0 = np.array([gt[k][1][0] for k in new], np.float32)
            active = np.concatenate([active, new])
            pos = np.concatenate([pos, uv0])
            for k, p in zip(new, uv0, strict=True):
                paths[k].append((frame.t_us, p))
        prev = frame.image
    predicted = [
        PredictedTrack(
            np.array([t for t, _ in paths[k]], np.int64),
            np.array([p for _, p in paths[k]], np.float64).reshape(-1, 2),
        )
        for k in range(len(gt_tracks))
    ]
    return gt, predicted


def network_tracks(
    seq: Sequence,
    gt_tracks: TracksGroundTruth,
    config: TrackerConfig,
    net,
    window_us: int = 10_000,
) -> tuple[list, list[PredictedTrack], str]:
    """Event (or hybrid) tracks started at the GT tracks' starts, on either rig.

    Aligned rig: predictions and GT in the frame camera's pixels. Side-by-side rig: tracks
    start at the GT frame position with the GT disparity and are followed in the rectified event
    image; they are compared with the GT tracks' rectified event-camera positions (the
    disparity of running tracks comes from the GT depth maps). Returns (GT, predictions, the
    plane they are compared in).
    """
    from evvo.config import DisparityMethod, EvvoConfig
    from evvo.tools.evaluate.tracking_rig import plane_of, run_rig_tracker

    evvo_config = EvvoConfig(tracker=config)
    evvo_config.data.window_us = window_us
    evvo_config.disparity.method = DisparityMethod.gt  # the tracker alone is measured
    plane = plane_of(seq)
    gt, starts = gt_tracks_on(gt_tracks, "ovc/left")
    if not starts:
        raise TrackingError(f"{gt_tracks.path}: no GT tracks")
    history = run_rig_tracker(seq, gt_tracks, evvo_config, net, starts)
    if plane != "ovc/left":
        alpha = evvo_config.data.rectify_alpha
        size = seq.rectification("prophesee/left", "ovc/left", alpha).size
        gt, _ = gt_tracks_on(gt_tracks, "prophesee/left", rectified=True, image_size=size)
    predicted = []
    for k in range(len(gt)):
        hist = history.get(k, [])
        predicted.append(
            PredictedTrack(
                np.array([h[0] for h in hist], np.int64),
                np.array([h[1] for h in hist], np.float64).reshape(-1, 2),
            )
        )
    return gt, predicted, plane


def evaluate_tracks(
    sequence: str,
    data_root=None,
    mode: str = "klt",
    config: TrackerConfig | None = None,
    window_us: int = 10_000,
    out_dir=None,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """``evvo eval-tracks``: the paper's tracking metrics of one tracker mode on a sequence.

    With ``out_dir`` (created and checked before the work: a one-line
    :class:`~evvo.errors.OutputError`): ``tracks.txt`` (``id t x y`` per line, t
    in s, sub-pixel x y in the plane the tracks are judged in, ``camera``) and
    ``metrics.json``. ``on_result`` gets the result before those files are written (the CLI
    shows it there, so a failing write loses no figure).
    """
    from evvo.config import TrackMode

    config = (config or TrackerConfig()).model_copy(update={"mode": TrackMode(mode)})
    out_dir = prepare_out_dir(out_dir)
    with Sequence.open(sequence, data_root) as seq:
        if not seq.paths.tracks_gt.is_file():
            raise GroundTruthError(
                f"{seq.paths.tracks_gt}: no GT tracks (only simulated sequences have them)"
            )
        # the network tracks in the default rectified plane (side by side), as judged below
        rect = None if seq.is_aligned_rig() else seq.rectification()
        gt_tracks = TracksGroundTruth(seq.paths.tracks_gt, rect)
        if mode == "klt":
            plane = "ovc/left"
            gt, predicted = klt_tracks(seq, gt_tracks, plane, config)
        else:
            from evvo.config import EvvoConfig
            from evvo.frontend.track_sources import load_network

            evvo_config = EvvoConfig(tracker=config)
            evvo_config.data.window_us = window_us
            net = load_network(evvo_config)
            gt, predicted, plane = network_tracks(seq, gt_tracks, config, net, window_us)
    result = track_metrics(gt, predicted)
    zero = track_metrics(gt, zero_motion(gt))
    result.update(
        tracks=mode,
        camera=plane,
        zero_motion_expected_feature_age=zero["expected_feature_age"],
        zero_motion_feature_age=zero["feature_age"],
    )
    if on_result is not None:
        on_result(result)
    if out_dir is not None:
        with writing_to(out_dir, "the tracks and metrics"):
            write_tracks_txt(out_dir / "tracks.txt", predicted, plane)
            (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    return result


# what the x y of tracks.txt are, by the plane the tracks are judged in (``plane_of``)
PLANE_PIXELS = {
    "ovc/left": "px on the frame camera's raw grid",
    "prophesee/left (rectified)": "px in the event camera's rectified image, prophesee/left "
    "rectified with ovc/left",
}


def write_tracks_txt(path: Path, predicted: list[PredictedTrack], plane: str = "ovc/left") -> Path:
    """One line per track sample: ``id t x y`` (t in seconds, x y in ``plane``: see
    :data:`PLANE_PIXELS`), ordered by time then id."""
    rows = [
        (t, k, u, v)
        for k, track in enumerate(predicted)
        for t, (u, v) in zip(track.t_us.tolist(), track.uv.tolist(), strict=True)
    ]
    rows.sort()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write(f"# id t x y (t in s, x y in {PLANE_PIXELS.get(plane, f'px of {plane}')})\n")
        for t, k, u, v in rows:
            f.write(f"{k} {t / 1e6:.6f} {u:.4f} {v:.4f}\n")
    return path


def zero_motion(gt: list) -> list[PredictedTrack]:
    """The baseline that never moves: every track stays at its start position."""
    return [
        PredictedTrack(np.array([t_start, t_end], np.int64), np.stack([uv[0], uv[0]]))
        for _, uv, t_start, t_end in gt
    ]
