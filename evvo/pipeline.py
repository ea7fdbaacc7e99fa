"""``evvo run``: sequence -> frontend (tracks, depth) -> backend (poses) -> outputs.

The loop reads as the data flow: the track source yields a :class:`TrackStep` per tracker step,
its raw pixels are undistorted for the camera they lie in, the odometry turns them (with depths
for new landmarks) into the pose of the left event camera, and the outputs are streamed. World
is the event camera at the first processed step. Once processing starts, ``run.json`` is
written even when the run fails or is interrupted, with what was done until then (its
``status``: ok, failed or interrupted).
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np

from evvo.backend.odometry import Odometry
from evvo.backend.smoother import PinholeCamera
from evvo.config import DisparityMethod, EvvoConfig, TrackMode, config_to_dict
from evvo.errors import ConfigError, EvvoError, SequenceError
from evvo.frontend.depth import depth_source, disparity_matcher, matcher_counts
from evvo.frontend.features import max_features, quality_level
from evvo.frontend.track_sources import track_steps
from evvo.outputs import (
    KEYFRAMES,
    LANDMARKS,
    RUN_INFO,
    TRAJECTORY,
    KeyframeSink,
    LandmarkSink,
    output_lock,
)
from evvo.progress import ProgressBar
from evvo.resources import library_versions, peak_rss_mb
from evvo.sequence.calib import undistort_points
from evvo.sequence.m3ed import Sequence
from evvo.tools.evaluate.trajectory import TumWriter

log = logging.getLogger(__name__)

INTERRUPTED = "interrupted (Ctrl-C)"  # run.json's error of an interrupted run


class StageTimer:
    """Wall time per stage, s."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def timed(self, stage: str, fn, *args):
        start = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.seconds[stage] += time.perf_counter() - start


def rig_cameras(seq: Sequence, config: EvvoConfig) -> dict[str, PinholeCamera]:
    """The event and frame cameras as undistorted pinholes on the body (the event camera)."""
    ev = config.data.event_camera
    return {
        name: PinholeCamera(seq.calibration(name).K, seq.transform(ev, name))
        for name in (ev, config.data.frame_camera)
    }


def time_span_us(seq: Sequence, config: EvvoConfig) -> tuple[int, int]:
    """[t0, t1) in the sequence clock from ``data.t0_s``/``t1_s`` (relative to its start)."""
    start, end = seq.time_range_us()
    t0 = start + round((config.data.t0_s or 0.0) * 1e6)
    t1 = end + 1 if config.data.t1_s is None else start + round(config.data.t1_s * 1e6)
    t1 = min(t1, end + 1)
    if t0 >= t1:
        raise ConfigError(
            f"{seq.name}: nothing to process between t0={(t0 - start) / 1e6:.3f} s and "
            f"t1={(t1 - start) / 1e6:.3f} s (the sequence lasts {(end - start) / 1e6:.3f} s)"
        )
    return t0, t1


def keyframes_at_frames_only(config: EvvoConfig) -> bool:
    """Whether keyframes wait for a frame: ``backend.keyframes_at_frames_only``, or by default
    with hybrid tracks (KLT refines them at frames) or a disparity depth (the matchers measure
    at frames: a keyframe between them would get new landmarks only from triangulation)."""
    if config.backend.keyframes_at_frames_only is not None:
        return config.backend.keyframes_at_frames_only
    return config.tracker.mode == TrackMode.hybrid or config.disparity.method != DisparityMethod.gt


def network_pixel_sigma_px(config: EvvoConfig, at_frame: bool) -> float | None:
    """The position sigma of a step the event network tracked alone between frames (``hybrid``
    tracks; at frames KLT refines them), for the backend's fusion with the motion prediction;
    None for every other step. ``events`` tracks are left to PnP: there every step is the
    network's, the prediction would extrapolate from keyframes only, and it was not tuned."""
    if config.tracker.mode == TrackMode.hybrid and not at_frame:
        return config.tracker.event_pixel_sigma_px
    return None


def network_weights(seq: Sequence, config: EvvoConfig) -> dict[str, str]:
    """The weights files the run's networks load (run.json ``weights``): the tracker's in the
    network modes, the learned disparity's (chosen by its downsampling factor) on a
    side-by-side rig, and its refining network's on a downsampled pair."""
    out = {}
    if config.tracker.mode.uses_network:
        from evvo.frontend.weights import tracker_weights_path

        out["tracker"] = str(tracker_weights_path(config.tracker))
    ev_cam, fr_cam = config.data.event_camera, config.data.frame_camera
    if config.disparity.method == DisparityMethod.learned and not seq.is_aligned_rig(
        ev_cam, fr_cam
    ):
        from evvo.frontend.disparity_learned import downsample_factor
        from evvo.frontend.weights import disparity_weights_path, refine_weights_path, refines

        rect = seq.rectification(ev_cam, fr_cam, config.data.rectify_alpha)
        factor = downsample_factor(rect.focal_px, config.disparity.learned_downsample)
        out["disparity"] = str(disparity_weights_path(config.disparity, factor))
        if refines(config.disparity, factor):
            out["disparity_refine"] = str(refine_weights_path(config.disparity))
    return out


def width_defaults(seq: Sequence, config: EvvoConfig) -> dict:
    """The values in effect for the width-dependent settings on this sequence (``run.json``'s
    ``effective``): the config's value or, where it is ``null``, the image-width default: the
    feature count and Harris quality level in the image features are detected in (the frame camera's
    for ``klt``, the tracker's plane for the network modes; ``gt`` tracks detect none), the
    tracker's step-motion split and patch-chain limits, px (0: off), and the classical
    disparity's event window, us (the rectified pair's width; with ``classical`` disparity on a
    side-by-side rig only)."""
    ev_cam, fr_cam = config.data.event_camera, config.data.frame_camera
    mode = config.tracker.mode
    effective: dict = {}
    if mode == TrackMode.klt:
        width = seq.calibration(fr_cam).resolution[0]
    elif mode.uses_network:
        from evvo.frontend.rig_tracker import tracker_plane_size

        width = tracker_plane_size(seq, ev_cam, fr_cam, config.data.rectify_alpha)[0]
    else:
        width = None  # gt tracks detect no features
    if width is not None:
        effective["features.max_features"] = max_features(config.features, width)
        effective["features.quality_level"] = quality_level(config.features, width)
    if mode.uses_network:
        from evvo.frontend.tracker import patch_shift_limit_px, step_motion_limit_px

        effective["tracker.max_step_motion_px"] = step_motion_limit_px(config.tracker, width) or 0.0
        effective["tracker.max_patch_shift_px"] = patch_shift_limit_px(config.tracker, width)
    classical = config.disparity.method == DisparityMethod.classical
    if classical and not seq.is_aligned_rig(ev_cam, fr_cam):
        from evvo.frontend.disparity_classical import event_window_us

        rect = seq.rectification(ev_cam, fr_cam, config.data.rectify_alpha)
        effective["disparity.event_window_us"] = event_window_us(config.disparity, rect.size[0])
    return effective


def run_pipeline(
    sequence: str,
    config: EvvoConfig,
    out_dir: Path,
    data_root: Path | None = None,
    progress: bool = False,
    recorder=None,
) -> dict:
    """Run the whole pipeline on one sequence; returns the content of ``run.json``. The output
    folder is held for the run (:func:`~evvo.outputs.output_lock`)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{out_dir}: cannot create the output folder ({err.strerror})") from None
    with output_lock(out_dir):
        return _run(sequence, config, out_dir, data_root, progress, recorder)


def _run(sequence, config, out_dir: Path, data_root, progress, recorder) -> dict:
    wall = time.perf_counter()
    info: dict = {
        "status": "running",
        "sequence": sequence,
        "tracks": config.tracker.mode.value,
        "disparity": config.disparity.method.value,
        "config": config_to_dict(config),
        "versions": library_versions(),
    }
    timer = StageTimer()
    with Sequence.open(sequence, data_root) as seq:
        info["sequence"] = _sequence_key(sequence, seq)
        info["weights"] = network_weights(seq, config)
        try:  # a rig that cannot be rectified fails below, with the matcher's or tracker's error
            info["effective"] = width_defaults(seq, config)
        except EvvoError:
            info["effective"] = {}
        if sequence.startswith("m3ed/"):
            info["data_root"] = str(seq.paths.data.parent.parent.resolve())
        t0, t1 = time_span_us(seq, config)
        info.update(t0_s=t0 * 1e-6, t1_s=t1 * 1e-6)
        cameras = rig_cameras(seq, config)
        calib = {name: seq.calibration(name) for name in cameras}
        odometry = Odometry(cameras, config.backend)
        matcher = disparity_matcher(seq, config)  # one for the tracker and the depth
        depth = depth_source(seq, config, matcher)
        keyframes_only_at_frames = keyframes_at_frames_only(config)
        steps = track_steps(seq, config, t0, t1, matcher)
        trajectory = TumWriter(out_dir / TRAJECTORY, "event camera pose: t tx ty tz qx qy qz qw")
        landmarks = LandmarkSink(out_dir / LANDMARKS, config.output.write_landmarks, cameras)
        keyframes = KeyframeSink(out_dir / KEYFRAMES, config.output.write_keyframes)
        keyframe_times: dict[int, int] = {}
        if recorder is not None:
            recorder.attach(seq, config, t0)
        bar = ProgressBar(progress, (t1 - t0) * 1e-6, f"{seq.name} [{info['tracks']}]")

        def emit(final_poses) -> None:
            """Write the poses the backend has made final (:meth:`Odometry.settled`)."""
            for final in final_poses:
                trajectory.write(final.t_us * 1e-6, final.T_world_body)
            if recorder is not None:
                recorder.log_poses(final_poses)

        t_done = t0
        try:
            while True:
                step = timer.timed("frontend", next, steps, None)
                if step is None:
                    break
                uv = undistort_points(
                    step.uv_px,
                    calib[step.camera].K,
                    calib[step.camera].distortion,
                    P=calib[step.camera].K,
                )

                if step.frame is not None and hasattr(depth, "observe"):
                    timer.timed("depth", depth.observe, step)

                def depth_fn(mask, step=step):
                    return timer.timed("depth_in_backend", depth, step, mask)

                start = time.perf_counter()
                allowed = step.frame is not None or not keyframes_only_at_frames
                sigma_px = network_pixel_sigma_px(config, step.frame is not None)
                pose = odometry.process(
                    step.t_us, step.camera, step.ids, uv, depth_fn, allowed, sigma_px
                )
                timer.seconds["backend"] += time.perf_counter() - start
                start = time.perf_counter()
                settled = odometry.settled()
                emit(settled)
                # steps held until the first map (keyframes among them sit in the window at
                # the prediction)
                keyframes.localised(p for p in settled if p.t_us != step.t_us)
                if pose.is_keyframe:
                    keyframe_times[odometry.keyframes[-1][0]] = step.t_us
                    keyframes.update(keyframe_times, odometry.window.state.poses)
                    landmarks.update(
                        odometry.landmarks, odometry.window.take_rejected(), odometry.take_births()
                    )
                    keyframe_times = {k: keyframe_times[k] for k in odometry.window.state.poses}
                if recorder is not None:
                    recorder.log_step(step, pose, odometry)
                timer.seconds["output"] += time.perf_counter() - start
                elapsed = time.perf_counter() - wall
                processed = (step.t_us - t0) * 1e-6
                rtf = elapsed / processed if processed > 0 else float("nan")
                bar.advance((step.t_us - t_done) * 1e-6, f"{processed:.2f} s, x{rtf:.2f} real time")
                t_done = step.t_us
            info["status"] = "ok"
        except EvvoError as err:
            info.update(status="failed", error=str(err).splitlines()[0])
            raise
        except KeyboardInterrupt:
            info.update(status="interrupted", error=INTERRUPTED)
            raise
        except Exception as err:
            info.update(status="failed", error=f"internal error: {type(err).__name__}: {err}")
            raise
        finally:
            bar.close()
            # what was done is written, whatever stopped the run (a run that never made a
            # map, or stopped, still holds steps)
            steps_to_close = [lambda: emit(odometry.release_held())]
            sinks = (trajectory, keyframes, landmarks, recorder)
            steps_to_close += [s.close for s in sinks if s is not None]
            close_error = _close_outputs(info, steps_to_close)
            counts = matcher_counts(matcher)
            _finish(info, odometry, counts, timer, wall, t0, t_done, trajectory, landmarks, out_dir)
            if close_error is not None:
                raise close_error
    return info


def _close_outputs(info: dict, steps) -> BaseException | None:
    """Run every closing step, each even when an earlier one fails. A run that was ``ok``
    until then takes the first failure as its status (Ctrl-C: interrupted) and gets it back to
    raise once run.json is written; a run already failed or interrupted keeps its own error,
    which is the one propagating."""
    first = None
    for step in steps:
        try:
            step()
        except BaseException as err:  # Ctrl-C too: the other outputs still close
            log.error("writing the outputs: %s: %s", type(err).__name__, err)
            first = first or err
    if first is None or info["status"] != "ok":
        return None
    if isinstance(first, KeyboardInterrupt):
        info.update(status="interrupted", error=INTERRUPTED)
    else:
        info.update(status="failed", error=f"writing outputs: {type(first).__name__}: {first}")
    return first


def _finish(
    info, odometry, depth_counts, timer, wall, t0, t_done, trajectory, landmarks, out_dir
) -> None:
    # the depth look-ups for new landmarks run inside the backend's process(): count them once
    inside = timer.seconds.pop("depth_in_backend", 0.0)
    timer.seconds["backend"] -= inside
    timer.seconds["depth"] += inside
    total = time.perf_counter() - wall
    processed_s = (t_done - t0) * 1e-6
    failures = [f.to_dict() for f in odometry.failures]
    info.update(
        processed_s=processed_s,
        num_poses=trajectory.count,
        num_keyframes=odometry.counts.keyframes,
        num_landmarks=landmarks.count,
        counts={**asdict(odometry.counts), **depth_counts},
        num_failures=sum(odometry.failures_by_kind.values()),
        failures_by_kind=dict(odometry.failures_by_kind),
        failures=failures,  # the first MAX_LISTED_FAILURES
        timings_s={**{k: round(v, 4) for k, v in timer.seconds.items()}, "total": round(total, 4)},
        realtime_factor=total / processed_s if processed_s > 0 else None,
        peak_rss_mb=peak_rss_mb(),
        outputs=written_outputs(info["config"]["output"]),
    )
    no_step = info["status"] == "ok" and trajectory.count == 0
    if no_step:
        info.update(status="failed", error="no tracker step in the processed time span")
    (out_dir / RUN_INFO).write_text(json.dumps(info, indent=2, default=_json_default))
    if no_step:
        raise SequenceError(f"{info['sequence']}: no tracker step between t0 and t1")


def written_outputs(output: dict) -> dict[str, str]:
    """run.json ``outputs``: the files a run writes beside it, by the ``output`` config."""
    out = {"trajectory": TRAJECTORY}
    if output["write_keyframes"]:
        out["keyframes"] = KEYFRAMES
    if output["write_landmarks"]:
        out["landmarks"] = LANDMARKS
    return out


def _sequence_key(sequence: str, seq: Sequence) -> str:
    """How run.json names the sequence: ``m3ed/<name>`` as given, else the data file's path."""
    return sequence if sequence.startswith("m3ed/") else str(seq.paths.data.resolve())


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
