"""``evvo simulate``: render a seeded scene seen by the moving rig and write an M3ED sequence.

Writes ``ROOT/NAME/NAME_{data,pose_gt,depth_gt,tracks_gt}.h5``. Events are generated between
adaptive renders (at most ``max_px_per_render`` of image motion each) and written in sorted
chunks, so memory stays bounded; frames average renders over the exposure; GT poses and depth
come at ``pose_rate_hz``; GT tracks follow Harris corners detected in the frames.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from evvo.errors import EvvoError, SequenceError
from evvo.outputs import prepare_out_dir
from evvo.progress import ProgressBar
from evvo.sequence.events import EventStream
from evvo.sequence.naming import paths_for
from evvo.sequence.rectify import rectify_pair
from evvo.sequence.writer import M3EDWriter, write_pose_gt
from evvo.tools.simulate.config import RigKind, SimulationConfig
from evvo.tools.simulate.esim import EventGenerator, draw_sensor, log_intensity
from evvo.tools.simulate.imu import imu_samples
from evvo.tools.simulate.motion import SinusoidMotion
from evvo.tools.simulate.render import Renderer
from evvo.tools.simulate.rig import build_rig, build_right_cameras
from evvo.tools.simulate.scene import random_scene
from evvo.tools.simulate.tracks import (
    Detection,
    TracksWriter,
    backproject,
    detect_corners,
    sample_tracks,
)

log = logging.getLogger(__name__)


MIN_RENDER_STEP_US = 20.0
DEPTH_EDGE_SPREAD = 0.05  # GT corners whose 3x3 depth varies more sit on an occluding edge
# Bump when the simulator's output changes: it is part of the demo cache key.
SIMULATOR_VERSION = "2"


class SimulationError(EvvoError):
    """The simulation cannot run with these settings."""


@dataclass
class SimulationResult:
    data_path: Path
    num_events: int
    num_frames: int
    num_tracks: int
    num_renders: int
    wall_s: float
    sensor: dict = field(default_factory=dict)

    def to_dict(self, duration_s: float) -> dict:
        return {
            "data_file": str(self.data_path),
            "num_events": self.num_events,
            "num_frames": self.num_frames,
            "num_tracks": self.num_tracks,
            "num_renders": self.num_renders,
            "wall_s": round(self.wall_s, 3),
            "events_per_wall_s": round(self.num_events / max(self.wall_s, 1e-9)),
            "wall_s_per_sim_s": round(self.wall_s / duration_s, 3),
            "sensor": self.sensor,
        }


def simulation_rngs(cfg: SimulationConfig) -> list[np.random.Generator]:
    """The simulation's random streams, from its seed: scene, motion, sensor, frames, events."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(5)]


def recorded_motion(data_file: Path) -> SinusoidMotion:
    """The exact motion of the rig a simulated sequence was made with, from its
    ``<name>_simulation.json`` (beside ``data_file``): ``poses(t_us)`` is ``T_world_cam`` of the
    event camera (left) at any time, us since the simulation's start (the first GT pose)."""
    path = Path(data_file).parent / f"{paths_for(Path(data_file)).name}_simulation.json"
    try:
        cfg = SimulationConfig.model_validate(json.loads(path.read_text())["config"])
    except FileNotFoundError:
        raise SequenceError(f"{path}: missing (made by evvo simulate only)") from None
    except (OSError, ValueError, KeyError) as err:
        raise SequenceError(f"{path}: not a simulation record ({type(err).__name__})") from None
    return SinusoidMotion.random(simulation_rngs(cfg)[1], cfg.motion)


class _Simulation:
    def __init__(self, cfg: SimulationConfig):
        self.cfg = cfg
        rng_scene, rng_motion, rng_sensor, self._rng_frames, seq_events = simulation_rngs(cfg)
        self.scene = random_scene(rng_scene, cfg.num_objects, cfg.near_objects)
        self.event_calib, self.frame_calib = build_rig(cfg.rig)
        self.motion = SinusoidMotion.random(rng_motion, cfg.motion)
        self.T_event_frame = self.frame_calib.T_pl_cam
        shape = (self.event_calib.height, self.event_calib.width)
        self.sensor = draw_sensor(rng_sensor, cfg.events, shape, cfg.clean)
        self._events_seed = int(seq_events.integers(2**31))
        self.event_renderer = Renderer(self.scene, self.event_calib, cfg.supersample)
        self.frame_renderer = Renderer(self.scene, self.frame_calib, cfg.supersample)
        # every camera written to the data file: (calibration, renderer, sensor or None)
        self.event_cameras = [(self.event_calib, self.event_renderer, self.sensor)]
        self.frame_cameras = [(self.frame_calib, self.frame_renderer)]
        if cfg.rig.right_cameras:
            ev_r, fr_r = build_right_cameras(cfg.rig, self.event_calib, self.frame_calib)
            sensor_r = draw_sensor(rng_sensor, cfg.events, shape, cfg.clean)
            self.event_cameras.append((ev_r, Renderer(self.scene, ev_r, cfg.supersample), sensor_r))
            self.frame_cameras.append((fr_r, Renderer(self.scene, fr_r, cfg.supersample)))
        self.duration_us = round(cfg.duration_s * 1e6)
        w, h = self.event_calib.resolution
        corners = self.event_calib.unproject(
            np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]])
        )
        self._r2 = float(1.0 + (corners**2).sum(axis=1).max())

    def pose(self, calib, t_us: float) -> np.ndarray:
        """T_world_cam of any camera of the rig at ``t_us``."""
        return self.motion.pose(t_us) @ calib.T_pl_cam

    def flow_bound_px_per_s(self, t_us: float) -> float:
        """Upper bound of image motion, px/s: f (|v| / z_min + |omega| (1 + r^2))."""
        v, w = self.motion.speeds(t_us)
        z_min = max(self.event_renderer.min_depth(self.pose(self.event_calib, t_us)), 0.2)
        f = float(self.event_calib.intrinsics[0])
        return f * (v / z_min + w * self._r2)

    # --- events ------------------------------------------------------------------------------

    def write_events(self, appenders: list, progress) -> int:
        """Events of every event camera, rendered at the same adaptive times; returns renders."""
        cfg = self.cfg
        t = 0.0
        first_images = [r.render(self.pose(calib, 0.0)) for calib, r, _ in self.event_cameras]
        gens = [
            EventGenerator(sensor, image, 0.0, self._events_seed + i)
            for i, ((_, _, sensor), image) in enumerate(
                zip(self.event_cameras, first_images, strict=True)
            )
        ]
        max_dt = 1e6 / cfg.events.min_render_rate_hz
        c_min = min(float(sensor.threshold_on.mean()) for _, _, sensor in self.event_cameras)
        limit = cfg.events.max_log_change_c * c_min
        previous = [log_intensity(image) for image in first_images]
        buffers: list[list[tuple[np.ndarray, ...]]] = [[] for _ in gens]
        buffered = renders = 0
        dt_change = max_dt  # step that keeps the brightness change near the limit
        while t < self.duration_us:
            flow = self.flow_bound_px_per_s(t)
            dt = min(cfg.events.max_px_per_render / max(flow, 1e-6) * 1e6, dt_change)
            dt = float(np.clip(dt, MIN_RENDER_STEP_US, max_dt))
            # Render; halve the step (render again) only when the change overshoots clearly.
            for split in range(cfg.events.max_render_splits + 1):
                t_next = min(t + dt, float(self.duration_us))
                images = [r.render(self.pose(calib, t_next)) for calib, r, _ in self.event_cameras]
                logs = [log_intensity(img) for img in images]
                change = max(
                    float(np.quantile(np.abs(new - old), 0.999))
                    for new, old in zip(logs, previous, strict=True)
                )
                renders += 1
                last = split == cfg.events.max_render_splits or dt <= 2 * MIN_RENDER_STEP_US
                if change <= 1.5 * limit or last:
                    break
                dt /= 2
            # the next step aims at the limit: the change grows about linearly with the step
            dt_change = dt * float(np.clip(limit / max(change, 1e-9), 0.25, 2.0))
            previous = logs
            for gen, buffer, image in zip(gens, buffers, images, strict=True):
                x, y, ts, p = gen.step(image, t_next)
                order = np.argsort(ts, kind="stable")
                buffer.append((x[order], y[order], np.floor(ts[order]).astype(np.int64), p[order]))
                buffered += len(ts)
            if buffered >= cfg.chunk_events:
                for appender, buffer in zip(appenders, buffers, strict=True):
                    _flush(appender, buffer)
                    buffer.clear()
                buffered = 0
            progress(t_next - t)
            t = t_next
        for appender, buffer in zip(appenders, buffers, strict=True):
            _flush(appender, buffer)
        return renders

    # --- frames ------------------------------------------------------------------------------

    def frame_times_us(self) -> np.ndarray:
        return time_grid_us(self.duration_us, self.cfg.frames.rate_hz)

    def render_frame(self, t_us: int, camera: int = 0) -> np.ndarray:
        """(H, W) uint8: renders averaged over the exposure, plus read and shot noise."""
        calib, renderer = self.frame_cameras[camera]
        spec = self.cfg.frames
        flow = self.flow_bound_px_per_s(float(t_us))
        n_sub = int(np.clip(np.ceil(flow * spec.exposure_us / 1e6 / 0.5), 2, 16))
        offsets = (np.arange(n_sub) + 0.5) / n_sub - 0.5
        image = np.mean(
            [renderer.render(self.pose(calib, t_us + o * spec.exposure_us)) for o in offsets],
            axis=0,
        )
        dn = image * spec.gain
        if not self.cfg.clean:
            rng = self._rng_frames
            dn = dn + rng.normal(0, 1, dn.shape) * np.sqrt(spec.read_noise_dn**2 + 0.05 * dn)
        return np.clip(np.round(dn), 0, 255).astype(np.uint8)

    # --- ground truth tracks -----------------------------------------------------------------

    def detect(self, frame_index: int, t_us: int, image: np.ndarray) -> Detection | None:
        """3D points of the Harris corners of one frame (through the rendered surfaces).

        Corners on a depth discontinuity (T-junctions of occluding edges) are dropped: their
        image position is not the projection of one 3D point once the parallax changes.
        """
        min_dist = max(4.0, self.frame_calib.width / 40)
        uv = detect_corners(image, self.cfg.max_tracks_per_detection, min_dist)
        if len(uv) == 0:
            return None
        T = self.pose(self.frame_calib, t_us)
        p_world, ok = backproject(self.frame_renderer, uv, T)
        offsets = np.stack(np.meshgrid(np.arange(-1, 2), np.arange(-1, 2)), -1).reshape(-1, 2)
        around = (uv[:, None, :] + offsets[None]).reshape(-1, 2)
        xy = self.frame_calib.unproject(around)
        hits = self.frame_renderer.intersect(T, np.column_stack([xy, np.ones(len(xy))]))
        z = hits.z_m.reshape(len(uv), len(offsets))
        quad = hits.quad.reshape(len(uv), len(offsets))
        with np.errstate(invalid="ignore"):
            spread = (z.max(axis=1) - z.min(axis=1)) / np.median(z, axis=1)
        one_surface = np.all(quad == quad[:, :1], axis=1)  # a texture corner, wherever it is
        continuous = spread < DEPTH_EDGE_SPREAD  # e.g. the convex edge between two box faces
        ok &= np.all(np.isfinite(z), axis=1) & (one_surface | continuous)
        return Detection(int(t_us), frame_index, p_world[ok]) if ok.any() else None

    def write_tracks(self, path: Path, detections: list[Detection]) -> int:
        cfg = self.cfg
        t_us = time_grid_us(self.duration_us, cfg.track_rate_hz)
        rect = None
        if cfg.rig.kind == RigKind.m3ed:
            rect = rectify_pair(self.event_calib, self.frame_calib)
        writer = TracksWriter(path, rect, cfg.rig.kind.value, flush_rows=cfg.chunk_events // 4)
        return sample_tracks(
            writer,
            detections,
            t_us,
            self.motion.poses(t_us.astype(np.float64)),
            self.T_event_frame,
            (self.event_renderer, self.frame_renderer),
            round(cfg.max_track_s * 1e6),
        )


def time_grid_us(duration_us: int, rate_hz: float) -> np.ndarray:
    """Stamps 0, P, 2P, ... <= duration with P = 1e6 / rate (an integer number of us)."""
    return np.arange(0, duration_us + 1, round(1e6 / rate_hz), dtype=np.int64)


def _flush(appender, buffer: list[tuple[np.ndarray, ...]]) -> None:
    if buffer:
        appender.append(*(np.concatenate([b[k] for b in buffer]) for k in range(4)))


def simulate(cfg: SimulationConfig, out_root: Path, progress: bool = False) -> SimulationResult:
    """Simulate ``cfg`` into ``out_root/cfg.name/``; returns counts and timings."""
    start = time.perf_counter()
    folder = Path(out_root) / cfg.name
    data_path = folder / f"{cfg.name}_data.h5"
    prepare_out_dir(folder)
    # written last, it marks a finished sequence (simulate-batch reuses those): gone while the
    # files it describes are replaced
    (folder / f"{cfg.name}_simulation.json").unlink(missing_ok=True)
    sim = _Simulation(cfg)
    bar = ProgressBar(progress, sim.duration_us, f"simulating {cfg.name}")
    advance, close_bar = bar.advance, bar.close
    tmp_path = data_path.with_name(data_path.name + ".partial")
    attrs = {"simulator": "evvo simulate", "simulation_config": cfg.model_dump_json()}
    detections: list[Detection] = []
    try:
        with M3EDWriter(tmp_path, attrs=attrs) as writer:
            appenders = [writer.add_event_camera(calib) for calib, _, _ in sim.event_cameras]
            renders = sim.write_events(appenders, advance)
            frame_t = sim.frame_times_us()
            for calib, _ in sim.frame_cameras:
                writer.add_frame_camera(calib)
            for i, t in enumerate(frame_t):  # one frame per camera in memory at a time
                images = [sim.render_frame(int(t), cam) for cam in range(len(sim.frame_cameras))]
                for (calib, _), frame in zip(sim.frame_cameras, images, strict=True):
                    writer.append_frames(calib.name, frame)
                image = images[0]
                if i % cfg.detect_every_frames == 0 and i < len(frame_t) - 1:
                    detection = sim.detect(i, int(t), image)
                    if detection is not None:
                        detections.append(detection)
            writer.set_frame_times(frame_t)
            # noise-free IMU in the frame camera's frame; an addition nothing reads, so
            # SIMULATOR_VERSION (the cache key) stays: a cached sequence may lack it
            writer.add_imu(
                *imu_samples(sim.motion.poses, sim.T_event_frame, sim.duration_us),
                sim.T_event_frame,
            )
        num_events = appenders[0].num_events
    except BaseException:
        tmp_path.unlink(missing_ok=True)  # never leave a half-written file behind
        raise
    finally:
        close_bar()
    tmp_path.replace(data_path)
    _write_ground_truth(sim, folder, data_path)
    num_tracks = sim.write_tracks(folder / f"{cfg.name}_tracks_gt.h5", detections)
    result = SimulationResult(
        data_path=data_path,
        num_events=num_events,
        num_frames=len(frame_t),
        num_tracks=num_tracks,
        num_renders=renders,
        wall_s=time.perf_counter() - start,
        sensor={calib.name: sensor.summary() for calib, _, sensor in sim.event_cameras},
    )
    (folder / f"{cfg.name}_simulation.json").write_text(
        json.dumps(
            {
                "config": json.loads(cfg.model_dump_json()),
                "simulator_version": SIMULATOR_VERSION,
                **result.to_dict(cfg.duration_s),
            },
            indent=2,
        )
    )
    return result


def _write_ground_truth(sim: _Simulation, folder: Path, data_path: Path) -> None:
    cfg = sim.cfg
    t_gt = time_grid_us(sim.duration_us, cfg.pose_rate_hz)
    poses = sim.motion.poses(t_gt.astype(np.float64))
    depth_maps = (sim.event_renderer.depth(T) for T in poses)  # one map in memory at a time
    with h5py.File(data_path, "r") as f:
        stream = EventStream(f["prophesee/left"], "prophesee/left")
        write_pose_gt(folder / f"{cfg.name}_pose_gt.h5", t_gt, poses, stream)
        write_pose_gt(folder / f"{cfg.name}_depth_gt.h5", t_gt, poses, stream, depth=depth_maps)


def default_cache_dir() -> Path:
    import os

    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "evvo" / "sequences"


def cached_sequence(
    cfg: SimulationConfig, cache_dir: Path | None = None, progress: bool = False
) -> Path:
    """Data file of ``cfg`` simulated once into the cache (keyed by the config's hash)."""
    import hashlib
    import shutil
    import tempfile

    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = hashlib.sha256((SIMULATOR_VERSION + cfg.identity_json()).encode()).hexdigest()[:12]
    folder = root / f"{cfg.name}-{key}"
    data = folder / cfg.name / f"{cfg.name}_data.h5"
    if data.is_file():
        return data
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.name}-", dir=root))
    try:
        simulate(cfg, tmp, progress)
        tmp.rename(folder)  # atomic: a half-written sequence never looks finished
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not data.is_file():
            raise
        # another process (a training rank, a batch worker) finished the same one first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return data
