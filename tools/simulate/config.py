"""Simulation settings (pydantic) and the presets ``tiny``, ``demo`` and ``m3ed``.

Sensor non-idealities are drawn per sequence from the ranges below (v2e and Prophesee's simulator,
see shared docs event-sim-notes.md) unless ``clean`` is set, which turns them all off.
"""

from __future__ import annotations

import enum

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RigKind(str, enum.Enum):
    m3ed = "m3ed"  # frame camera beside (above) the event camera, own optics
    aligned = "aligned"  # frame camera shares the event camera's optics (DAVIS, beam splitter)


class CameraSpec(_Model):
    """Intrinsics relative to the resolution, so one spec serves every preset size."""

    width: int = Field(gt=8)
    height: int = Field(gt=8)
    focal_ratio: float = Field(0.8, gt=0.1, description="fx = fy = focal_ratio * width, px")
    distortion: tuple[float, float, float, float] = (-0.08, 0.06, 0.0005, -0.0003)


class RigSpec(_Model):
    kind: RigKind = RigKind.m3ed
    event: CameraSpec
    frame: CameraSpec
    baseline_m: float = Field(0.07, gt=0, description="frame camera above the event camera, m")
    rotation_deg: tuple[float, float, float] = (0.5, -0.3, 0.2)
    right_cameras: bool = Field(False, description="also prophesee/right and ovc/right")
    stereo_baseline_m: float = Field(0.12, gt=0, description="left-right baseline, m (M3ED: 0.12)")


class MotionSpec(_Model):
    translation_m: float = Field(0.25, ge=0, description="amplitude per axis, m")
    rotation_deg: float = Field(4.0, ge=0, description="amplitude per axis, deg")
    base_frequency_hz: float = Field(0.35, gt=0, description="lowest sinusoid frequency, Hz")
    speed: float = Field(1.0, gt=0, description="time scale: 2 = same path twice as fast")


class EventSensorSpec(_Model):
    """Nominal values; per-sequence draws happen in :func:`draw_sensor`."""

    threshold: tuple[float, float] = Field((0.15, 0.25), description="ON threshold range, log")
    off_ratio: tuple[float, float] = Field((0.9, 1.4), description="OFF/ON threshold ratio")
    mismatch_sigma: tuple[float, float] = Field((0.01, 0.04), description="per-pixel sigma, log")
    refractory_us: tuple[float, float] = (10.0, 500.0)
    lowpass_hz: tuple[float, float] = Field((200.0, 900.0), description="photoreceptor f3dB, Hz")
    leak_hz: tuple[float, float] = (0.0, 0.2)
    shot_hz: tuple[float, float] = (0.0, 1.0)
    hot_pixel_fraction: tuple[float, float] = (0.0, 2e-4)
    max_px_per_render: float = Field(0.75, gt=0, le=2, description="adaptive render step, px")
    min_render_rate_hz: float = Field(200.0, gt=0, description="at least this many renders/s")
    max_log_change_c: float = Field(
        2.0, gt=0, description="halve a render step while 0.1 % of pixels change more (in C)"
    )
    max_render_splits: int = Field(2, ge=0, le=6, description="at most this many halvings")


class FrameSensorSpec(_Model):
    rate_hz: float = Field(25.0, gt=0)
    exposure_us: int = Field(6000, gt=0)
    read_noise_dn: float = Field(1.5, ge=0, description="Gaussian read noise, DN")
    gain: float = Field(230.0, gt=0, description="DN for intensity 1")


class SimulationConfig(_Model):
    name: str = Field("demo", description="the sequence's name: its folder and file prefix")
    seed: int = 0
    duration_s: float = Field(3.0, gt=0)
    rig: RigSpec
    motion: MotionSpec = Field(default_factory=MotionSpec)
    events: EventSensorSpec = Field(default_factory=EventSensorSpec)
    frames: FrameSensorSpec = Field(default_factory=FrameSensorSpec)
    pose_rate_hz: float = Field(10.0, gt=0, description="GT poses and depth maps, Hz (M3ED: 10)")
    track_rate_hz: float = Field(100.0, gt=0, description="GT track samples, Hz")
    max_tracks_per_detection: int = Field(48, gt=0)
    detect_every_frames: int = Field(5, gt=0, description="GT tracks start every N frames")
    max_track_s: float = Field(2.0, gt=0, description="GT tracks are followed at most this long")
    supersample: int = Field(2, ge=1, le=4, description="render supersampling per axis")
    num_objects: int = Field(5, ge=0, le=32, description="boxes and planes before the wall")
    near_objects: int = Field(
        0,
        ge=0,
        le=8,
        description="small boxes and planes centred 1-2.2 m ahead (large disparities)",
    )
    clean: bool = Field(False, description="ideal sensor: no noise, mismatch, refractory, lag")
    chunk_events: int = Field(2_000_000, gt=0, description="events buffered before writing")

    def identity_json(self) -> str:
        """The JSON that names this simulation (the sequence cache's key): the config, less the
        settings that earlier simulator versions lacked while they are at their default, so
        the sequences cached before them keep their keys."""
        unchanged = {
            key for key, default in _ADDED_SETTINGS.items() if getattr(self, key) == default
        }
        return self.model_dump_json(exclude=unchanged or None)

    @field_validator("name")
    @classmethod
    def _plain_name(cls, value: str) -> str:
        problem = name_problem(value)
        if problem:
            raise ValueError(problem)
        return value

    @model_validator(mode="after")
    def _check_grids(self) -> SimulationConfig:
        """Every rate must give an integer period in us; the track grid must hold every frame
        stamp (tracks start at frames) and every GT pose stamp."""
        periods = {}
        for key, rate in (
            ("frames.rate_hz", self.frames.rate_hz),
            ("pose_rate_hz", self.pose_rate_hz),
            ("track_rate_hz", self.track_rate_hz),
        ):
            period = 1e6 / rate
            if abs(period - round(period)) > 1e-9:
                raise ValueError(f"{key}={rate}: 1e6 / rate must be an integer number of us")
            periods[key] = round(period)
        track = periods["track_rate_hz"]
        for key in ("frames.rate_hz", "pose_rate_hz"):
            if periods[key] % track:
                raise ValueError(f"track_rate_hz must be a multiple of {key}")
        return self


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a sequence (one folder inside the output root, that
    ``m3ed/<name>`` finds), or ``None``."""
    if name in ("", ".", "..") or any(c in name for c in "/\\\0"):
        return "must be a plain name (not empty, '.' or '..', no '/' or '\\')"
    return None


# settings added after sequences were cached, with the default that reproduces the earlier ones
_ADDED_SETTINGS = {"near_objects": 0}

PRESETS = ("tiny", "demo", "m3ed")


def preset(name: str) -> SimulationConfig:
    """The named preset (``tiny`` for tests, ``demo`` for ``evvo demo``, ``m3ed`` native size)."""
    if name == "tiny":
        rig = RigSpec(
            event=CameraSpec(width=128, height=96), frame=CameraSpec(width=128, height=104)
        )
        return SimulationConfig(
            name="tiny",
            duration_s=0.4,
            rig=rig,
            supersample=1,
            num_objects=3,
            max_tracks_per_detection=48,
            detect_every_frames=5,
        )
    if name == "demo":
        rig = RigSpec(
            event=CameraSpec(width=320, height=180), frame=CameraSpec(width=320, height=200)
        )
        return SimulationConfig(name="demo", duration_s=3.0, rig=rig)
    if name == "m3ed":
        rig = RigSpec(
            event=CameraSpec(width=1280, height=720, focal_ratio=1030.0 / 1280),
            frame=CameraSpec(
                width=1280,
                height=800,
                focal_ratio=1055.0 / 1280,
                distortion=(-0.22, 0.05, 0.0004, -0.0002),
            ),
        )
        return SimulationConfig(
            name="m3ed", duration_s=2.0, rig=rig, supersample=1, max_tracks_per_detection=128
        )
    raise ValueError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})")


def build_config(
    preset_name: str,
    name: str | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    speed: float | None = None,
    rig: str | None = None,
    clean: bool = False,
    right_cameras: bool = False,
    pose_rate_hz: float | None = None,
    track_rate_hz: float | None = None,
    near_objects: int = 0,
) -> SimulationConfig:
    """A preset with the CLI's overrides applied (validated: bad values raise ConfigError)."""
    from pydantic import ValidationError

    from evvo.errors import ConfigError

    if preset_name not in PRESETS:
        raise ConfigError(f"--preset '{preset_name}': choose from {', '.join(PRESETS)}")
    if name is not None and name_problem(name):
        raise ConfigError(f"--name {name!r}: {name_problem(name)}")
    data = preset(preset_name).model_dump()
    data.update(
        name=preset_name if name is None else name,
        seed=seed,
        clean=clean,
        near_objects=near_objects,
    )
    if duration_s is not None:
        data["duration_s"] = duration_s
    if speed is not None:
        data["motion"]["speed"] = speed
    if rig is not None:
        data["rig"]["kind"] = rig
    data["rig"]["right_cameras"] = right_cameras
    if pose_rate_hz is not None:
        data["pose_rate_hz"] = pose_rate_hz
    if track_rate_hz is not None:
        data["track_rate_hz"] = track_rate_hz
    try:
        return SimulationConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "config"
        raise ConfigError(f"simulation setting '{key}': {first['msg']}") from None
