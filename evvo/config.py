"""Configuration: one pydantic root model with a section per pipeline stage.

Values come, in increasing priority, from the model defaults (mirrored in ``configs/default.yaml``),
a YAML file (``--config FILE``) and ``section.key=value`` overrides (``--set``). Every model forbids
unknown keys, so a typo is an error that names the key. The config actually used is written next to
every output with :func:`save_config`.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from evvo.errors import ConfigError


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with YAML 1.2's floats: ``1e9`` and ``1E-3`` are numbers, not strings
    (YAML 1.1 wants a dot, ``1.0e9``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"
        r"|^[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9_]+)$"
        r"|^[-+]?\.(?:inf|Inf|INF)$|^\.(?:nan|NaN|NAN)$"
    ),
    list("-+0123456789."),
)


def _load_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # a SafeLoader


class _Section(BaseModel):
    # strict: "10000" is not an int, "yes" not a bool, true not a float (enums and paths opt
    # out below, since YAML gives them as strings)
    model_config = ConfigDict(extra="forbid", validate_assignment=True, strict=True)


class TrackMode(str, enum.Enum):
    """Which tracker feeds the backend."""

    hybrid = "hybrid"  # learned event tracker between frames, KLT refinement at frames
    klt = "klt"  # frames only
    events = "events"  # learned event tracker only
    gt = "gt"  # simulator ground-truth tracks

    @property
    def uses_network(self) -> bool:
        """Whether the learned event tracker runs (``events``, ``hybrid``)."""
        return self in (TrackMode.events, TrackMode.hybrid)


class DisparityMethod(str, enum.Enum):
    learned = "learned"
    classical = "classical"
    gt = "gt"


class NetworkPreset(str, enum.Enum):
    paper = "paper"  # the paper's widths (about 35 M parameters), for a GPU
    cpu = "cpu"  # narrow widths, trainable and fast on a 2-core CPU


class Precision(str, enum.Enum):
    """The number format of the networks' convolutions and matrix products at inference."""

    float32 = "float32"
    bfloat16 = "bfloat16"


class SmootherKind(str, enum.Enum):
    incremental = "incremental"  # gtsam.IncrementalFixedLagSmoother (ISAM2)
    batch = "batch"  # gtsam.BatchFixedLagSmoother (Levenberg-Marquardt)


class Factorization(str, enum.Enum):
    """How ISAM2 (the incremental smoother) factors its linear systems."""

    qr = "qr"  # Householder QR: solves ill-conditioned windows (an inf estimate is an error)
    cholesky = "cholesky"  # faster; fails ("indeterminate linear system") on ill-conditioned ones


class RangeModel(str, enum.Enum):
    """How a landmark's measured depth enters the sliding window."""

    range = "range"  # gtsam.RangeFactor3D: Gaussian in range (sigma from the disparity's)
    inverse_range = "inverse_range"  # Gaussian in 1 / range: in disparity, as stereo measures


class DataConfig(_Section):
    """Which sensors to read and how the event stream is cut into windows."""

    event_camera: str = Field("prophesee/left", description="HDF5 group of the event camera")
    frame_camera: str = Field("ovc/left", description="HDF5 group of the frame camera")
    window_us: int = Field(
        10_000, gt=0, le=1_000_000, description="event window per tracker step, us"
    )
    t0_s: float | None = Field(None, ge=0, description="first processed time, s (None: start)")
    t1_s: float | None = Field(None, gt=0, description="last processed time, s (None: end)")
    max_events_per_window: int = Field(
        20_000_000, gt=0, description="refuse windows larger than this (bounds memory)"
    )
    fast_io: bool = Field(
        True, description="decode LZF event chunks with liblzf when python-lzf is installed"
    )
    rectify_alpha: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="rectified crop: 0 valid pixels of both cameras only, 1 every pixel of both, "
        "in between interpolated (as cv2.stereoRectify's alpha)",
    )

    @model_validator(mode="after")
    def _check_range(self) -> DataConfig:
        if self.t0_s is not None and self.t1_s is not None and self.t1_s <= self.t0_s:
            raise ValueError(f"t1_s ({self.t1_s}) must be greater than t0_s ({self.t0_s})")
        return self


class FeatureConfig(_Section):
    """Harris corners in frames."""

    max_features: int | None = Field(
        None,
        gt=0,
        le=4096,
        description="features kept per image (null: by the image's width, 64 below 640 px, 96 "
        "from 640 px; tuned on the demo preset's 320 px and M3ED's 1280 px)",
    )
    min_distance_px: float = Field(12.0, gt=0, description="minimum distance between corners, px")
    quality_level: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="weakest Harris response kept, relative to the image's strongest (null: by "
        "the image's width, 0.01 below 640 px, 1e-4 from 640 px, where 0.01 left blurred regions "
        "beside sharp ones without a corner; tuned on the demo preset and M3ED's 1280 px)",
    )
    harris_k: float = Field(0.04, gt=0, lt=0.25, description="Harris detector free parameter")
    grid_cols: int = Field(4, gt=0, le=64, description="bucketing grid columns")
    grid_rows: int = Field(3, gt=0, le=64, description="bucketing grid rows")
    border_px: int = Field(16, ge=0, description="no corners closer than this to the border, px")


class TrackerConfig(_Section):
    """The hybrid event/frame tracker and its network."""

    # klt: on the held-out benchmark (docs/benchmarks.md) the short-trained network does not
    # yet beat it in the odometry; hybrid/events are selectable
    mode: TrackMode = Field(TrackMode.klt, strict=False)
    preset: NetworkPreset = Field(NetworkPreset.cpu, strict=False)
    checkpoint: Path | None = Field(
        None, strict=False, description="weights file (None: the committed cpu one)"
    )
    patch_size_px: Literal[31] = Field(
        31, description="template and event patch side, px (the tracker network is built for 31)"
    )
    num_bins: int = Field(5, gt=0, le=32, description="SBT-Max temporal bins (x2 polarities)")
    klt_levels: int = Field(3, ge=0, le=8, description="KLT pyramid levels above the base")
    klt_window_px: int = Field(21, gt=2, le=101, description="KLT search window side, px")
    klt_fb_threshold_px: float = Field(
        1.0, gt=0, description="forward-backward check threshold, px"
    )
    max_step_px: float = Field(15.0, gt=0, description="a step larger than this ends the track, px")
    max_patch_shift_px: float | None = Field(
        None,
        ge=0,
        description="a frame's correction (KLT, disparity refresh) moves a track but not where "
        "the network cuts its event patches, up to this far from the track (beyond: the "
        "patch re-centres), px (null: 7 for an event image 640 px wide or more, 0 below); 0: "
        "patches always at the tracks",
    )
    event_pixel_sigma_px: float = Field(
        1.5,
        gt=0,
        description="position sigma of the network's tracks between frames, px (weighs their PnP "
        "pose against the motion prediction: backend.motion_prior_fraction)",
    )
    min_patch_events: int = Field(
        100,
        ge=0,
        description="a network step waits for this many events in the median feature patch "
        "(slow motion: longer windows, up to max_window_us); 0: step at every window",
    )
    max_step_motion_px: float | None = Field(
        None,
        ge=0,
        description="fast motion: split an event window into up to 4 network steps so that "
        "each moves the tracks at most this far at the last step's median speed, but into no "
        "more than leave about min_patch_events per median patch, px (null: 1.5 for an event "
        "image 640 px wide or more, off below; 0: one step per window)",
    )
    max_window_us: int = Field(
        40_000,
        gt=0,
        description="longest event window of one network step, us (whole data windows: "
        "the step comes at the first window end at or past it)",
    )
    device: str = Field(
        "cpu",
        description="torch device of both networks (tracker and learned disparity): cpu, "
        "cuda, cuda:N, mps; checked when a network loads",
    )
    num_threads: int | None = Field(
        None,
        gt=0,
        le=256,
        description="torch CPU threads of both networks, set when one loads; null keeps "
        "torch's own (one per core, or the share a batch worker was given)",
    )
    precision: Precision = Field(
        Precision.float32,
        strict=False,
        description="number format of both networks' convolutions and matrix products "
        "(torch autocast): bfloat16 runs a tracker step 1.6-2.2x and a disparity forward "
        "1.3-1.6x faster at 64-256 features on a CPU with AVX512-BF16 or AMX (checked when a "
        "network loads; refused where it would be emulated), a tracker step about 0.005 px off "
        "float32's (docs/benchmarks.md, 'bfloat16 inference')",
    )


class DisparityConfig(_Section):
    """The sparse disparity module between frame camera and event camera."""

    # classical: needs no ground truth and no network (about a seventh of learned's compute
    # with klt tracks); learned gives the better odometry on most benchmarked seeds of both
    # presets (README, docs/benchmarks.md); gt needs the simulator's files
    method: DisparityMethod = Field(DisparityMethod.classical, strict=False)
    preset: NetworkPreset = Field(NetworkPreset.cpu, strict=False)
    checkpoint: Path | None = Field(None, strict=False, description="weights file")
    min_disparity_px: float = Field(0.0, ge=0, description="smallest accepted disparity, px")
    max_disparity_px: float = Field(90.0, gt=0, description="largest searched disparity, px")
    min_track_frames: int = Field(
        2,
        ge=2,
        le=4,
        description="frames of a track's disparity the consistency check needs (at most 4 kept)",
    )
    max_track_std_px: float = Field(
        2.0, gt=0, description="reject tracks whose disparity varies more, full-resolution px"
    )
    mirror_first_window: bool = Field(
        True,
        description="learned: a frame with no full event window before it (the first frames of "
        "a recording that starts with a frame) gets the events of the window after it, "
        "mirrored in time, instead of no disparity",
    )
    first_frame_max_rel_sigma: float | None = Field(
        None,
        gt=0,
        description="opt-in: the run's first frame gives a track a depth from that frame's "
        "disparity alone (there is no earlier frame to check it against) where its sigma is at "
        "most this fraction of the disparity (the depth's relative sigma), so the map starts "
        "at the first processed time instead of a frame later (0.1 helped on the m3ed tuning "
        "sequences but let wrong depths with a confident sigma start the map on a held-out "
        "one; docs/benchmarks.md); null: the first frame waits for min_track_frames too",
    )
    gt_relative_sigma: float = Field(
        0.01, gt=0, le=1, description="depth sigma of --disparity gt, relative to the depth"
    )
    gt_fill_px: int = Field(
        6,
        ge=0,
        le=50,
        description="--disparity gt from the GT depth maps: on a sparse map (data at under half "
        "its pixels) a pixel without data takes its nearest sample within this many pixels "
        "where the samples around it lie on one surface (real M3ED maps are lidar, with data at "
        "under 1 % of the pixels; a dense simulated map is unchanged); 0: no fill, px of the map",
    )
    gt_noise_px: float = Field(
        0.0,
        ge=0,
        description="--disparity gt: the depth of new landmarks through its GT disparity plus "
        "zero-mean Gaussian noise of this sigma (seeded by track and time), a study of how the "
        "odometry degrades with the disparity's precision; the depth sigma follows it; 0: "
        "exact GT, px",
    )
    learned_sigma_px: float = Field(
        1.5,
        gt=0,
        description="disparity noise of the learned module (the landmark's depth) when its "
        "network has no uncertainty head, px of the image it sees (learned_downsample)",
    )
    learned_sigma_scale: float = Field(
        2.0,
        gt=0,
        description="with the uncertainty head: a feature's disparity sigma is this times the "
        "predicted error scale's standard deviation (sqrt(2) b); 2 because the head's sigma is "
        "about half the errors' spread at the pipeline's corners, so the landmark's depth is "
        "weighed against the parallax as it deserves",
    )
    max_sigma_px: float | None = Field(
        None,
        gt=0,
        description="reject disparities whose sigma is above this, full-resolution px (null: "
        "keep all)",
    )
    learned_downsample: int | None = Field(
        None,
        ge=1,
        description="the learned module sees the rectified pair downsampled by this factor "
        "(null: the integer nearest the pair's focal length / 360 px, for the committed "
        "networks trained at 280 px: 1 on demo, 3 at M3ED's 1280 px width, focal about 1080 "
        "px; a network trained at full resolution needs 1)",
    )
    learned_strip_offset_px: float = Field(
        0.0,
        ge=0,
        le=15,
        description="opt-in: the learned module's (first) pass looks at disparities from this "
        "many px below the network's trained range start (px of the image it sees), which "
        "lowers the answers the network cannot place (its bias at small disparities; no gain "
        "on the unseen demo seeds: docs/benchmarks.md); the largest disparity it can answer is "
        "this much smaller",
    )
    learned_refine: bool = Field(
        True,
        description="on a downsampled pair (learned_downsample > 1), a second pass at full "
        "resolution by the refining network, its strip centred on the first answer",
    )
    refine_checkpoint: Path | None = Field(
        None,
        strict=False,
        description="weights of the refining pass (null: the preset's committed refining "
        "network, trained with refine_centre_px)",
    )
    classical_sigma_px: float = Field(
        0.5, gt=0, description="disparity noise of the classical matcher (its depth), px"
    )
    classical_patch_px: int = Field(21, ge=5, le=127, description="classical ZNCC patch side, px")
    event_window_us: int | None = Field(
        None,
        gt=0,
        description="classical: events before the frame that disparity is matched in, us "
        "(null: 20000 below 640 px of rectified width, 2000 from it, where the image moves more "
        "pixels in the same time; docs/benchmarks.md); learned: only for weights that do not "
        "record their trained window",
    )
    min_strip_events: int = Field(
        0,
        ge=0,
        description="learned: a longer event window until the median strip (of the image the "
        "network sees, learned_downsample; the refining pass counts its own full-resolution "
        "strips) holds this many events (0: always the trained window)",
    )
    max_event_window_us: int = Field(
        80_000, gt=0, description="learned: the longest event window before a frame, us"
    )
    classical_min_score: float = Field(
        0.3, ge=-1, le=1, description="ZNCC score below which a match is rejected"
    )
    near_check_min_px: float | None = Field(
        45.0,
        gt=0,
        description="learned: the classical matcher looks at the same features too, and where "
        "it finds a disparity of at least this (full-resolution px) with a ZNCC score of at "
        "least near_check_min_score while the learned answer differs from it by more than "
        "near_check_max_diff_px, the feature gets no disparity (no depth, and no track in the "
        "event camera from it): the learned network answers surfaces near the camera (65-115 "
        "px at M3ED's resolution) as if they lay behind them, the classical matcher often gets "
        "them right, and a near answer of the classical one alone is too often wrong to be "
        'taken (docs/benchmarks.md, "The near check"); null: off',
    )
    near_check_min_score: float = Field(
        0.5, ge=-1, le=1, description="the near check's least classical ZNCC score"
    )
    near_check_search_px: float = Field(
        150.0,
        gt=0,
        description="the near check's classical search reaches this disparity, full-resolution "
        "px (its max_disparity_px: beyond the 90 px of the depths, so that the nearest "
        "surfaces are caught too)",
    )
    near_check_max_diff_px: float = Field(
        15.0,
        gt=0,
        description="the near check's largest learned-classical difference, full-resolution px",
    )
    near_check_min_margin: float | None = Field(
        0.2,
        ge=0,
        description="the near check leaves a learned answer in place where the classical ZNCC "
        "score at the learned disparity is within this of the classical match's score (both "
        "are plausible there: a repeated texture, or an edge of the near object in the strip of "
        "a far corner); null: every disagreement is left out",
    )

    @model_validator(mode="after")
    def _check_range(self) -> DisparityConfig:
        if self.max_disparity_px <= self.min_disparity_px:
            raise ValueError("max_disparity_px must be greater than min_disparity_px")
        if self.gt_noise_px > 0 and self.method != DisparityMethod.gt:
            raise ValueError(f"gt_noise_px needs method gt (not {self.method.value})")
        if self.near_check_min_px is not None and (
            self.near_check_search_px < self.near_check_min_px
            or self.near_check_search_px <= self.min_disparity_px
        ):
            raise ValueError(
                "near_check_search_px must reach near_check_min_px and exceed min_disparity_px"
            )
        return self


class BackendConfig(_Section):
    """PnP and the gtsam fixed-lag smoother."""

    smoother: SmootherKind = Field(SmootherKind.incremental, strict=False)
    factorization: Factorization = Field(
        Factorization.qr,
        strict=False,
        description="the incremental smoother's linear solver: qr, or cholesky (faster, but at "
        "M3ED's resolution gtsam found the windows of 3 of 5 sequences 'indeterminate' with it "
        "and the window restarted; docs/benchmarks.md)",
    )
    smoother_iterations: int = Field(
        1,
        ge=1,
        le=10,
        description="incremental smoother: updates per keyframe, the first with the new "
        "factors, the others empty (each one more relinearisation and Gauss-Newton step; the "
        "batch smoother iterates to convergence anyway)",
    )
    lag_s: float = Field(1.0, gt=0, description="fixed-lag window length, s")
    pixel_sigma_px: float = Field(1.0, gt=0, description="projection factor noise, px")
    huber_k: float = Field(1.345, gt=0, description="Huber kernel threshold, in sigmas")
    pnp_reprojection_px: float = Field(2.0, gt=0, description="PnP RANSAC inlier threshold, px")
    pnp_min_inliers: int = Field(6, ge=4, description="fewer inliers -> constant-velocity prior")
    pnp_iterations: int = Field(100, gt=0, description="PnP RANSAC iterations")
    max_reprojection_px: float = Field(4.0, gt=0, description="drop observations above this, px")
    keyframe_min_parallax_px: float = Field(8.0, ge=0, description="median parallax for a keyframe")
    keyframe_min_tracked_fraction: float = Field(0.6, gt=0, le=1, description="below -> keyframe")
    keyframe_max_interval_s: float = Field(
        0.5, gt=0, description="longest gap between keyframes, s"
    )
    keyframe_new_track_fraction: float | None = Field(
        None,
        gt=0,
        description="a keyframe when the tracks started since the last one number at least "
        "this fraction of the landmarks seen (new texture gets landmarks before the map thins "
        "out); null: off",
    )
    range_every_keyframe: bool = Field(
        False, description="each keyframe measures its landmarks' depths again (range factors)"
    )
    range_huber_k: float = Field(
        1.345, ge=0, description="Huber kernel on range factors, in sigmas (0: plain Gaussian)"
    )
    range_model: RangeModel = Field(
        RangeModel.inverse_range,
        strict=False,
        description="range: Gaussian in range; inverse_range: Gaussian in 1 / range (the "
        "disparity's own error model: lenient towards far, strict towards near)",
    )
    max_range_sigma_fraction: float | None = Field(
        None,
        gt=0,
        description="cap a range factor's sigma (new landmarks, and re-measured ranges) at this "
        "fraction of the range (far points whose depth is nearly unknown can leave gtsam an "
        "indeterminate system); null: off",
    )
    triangulate_max_rel_sigma: float | None = Field(
        None,
        gt=0,
        description="a track with no usable depth, seen at the last keyframe in the same "
        "camera, gets one from its motion (two-view triangulation) when that depth's sigma is at "
        "most this fraction of it; null: off",
    )
    triangulate_when_better: bool = Field(
        False,
        description="with triangulate_max_rel_sigma: also replace a disparity depth by the "
        "triangulated one when that one's relative sigma is smaller",
    )
    keyframes_at_frames_only: bool | None = Field(
        None,
        description="keyframes (new landmarks) only at frames; null: with hybrid tracks (KLT "
        "refines them at frames) or a disparity depth (measured at frames only)",
    )
    new_landmark_check_px: float | None = Field(
        None,
        gt=0,
        description="a new landmark whose track was seen at the last keyframe must reproject "
        "there within this many px (its depth must agree with the track's motion); null: off",
    )
    between_frames_event_weight: float | None = Field(
        0.0,
        ge=0,
        le=1,
        description="hybrid tracks: each step between frames (event positions alone) is "
        "written once the next frame's pose is known, as the interpolation between the two "
        "frame poses moved this fraction of the way to the step's own estimate (0: "
        "interpolated, the best on the m3ed and demo tuning seeds; 1: its own); null: written "
        "at once, as estimated (no delay; docs/benchmarks.md, 'Poses between frames')",
    )
    motion_prior_fraction: float | None = Field(
        0.6,
        gt=0,
        description="hybrid tracks: the steps between frames (the event network's positions "
        "alone) fuse their PnP pose with the constant-velocity prediction from the frame and "
        "keyframe poses, whose position and rotation sigmas are this fraction of the motion it "
        "extrapolates (plus 0.05 m and 2 deg per second); null: PnP alone",
    )
    anchor_first_map: bool = Field(
        True,
        description="the keyframe that brings the first landmarks into the window (the first map, "
        "after keyframes without a depth; after a reset) gets a pose prior, as the window's "
        "first keyframe does; false: only the weak between factor from the keyframe before",
    )
    min_landmarks: int = Field(
        12, ge=4, description="fewer in view -> a keyframe, where retired tracks may get landmarks"
    )
    max_jump_m: float = Field(
        1.0, gt=0, description="a pose this far from the motion prediction is rejected, m"
    )
    max_jump_deg: float = Field(
        30.0, gt=0, description="a pose rotated this far from the prediction is rejected, deg"
    )

    @model_validator(mode="after")
    def _check_window(self) -> BackendConfig:
        if self.lag_s <= self.keyframe_max_interval_s:
            # the window would marginalise the previous keyframe, with its landmarks, at every
            # keyframe: PnP would have no map to localise against between them
            raise ValueError(
                f"lag_s ({self.lag_s}) must be longer than keyframe_max_interval_s "
                f"({self.keyframe_max_interval_s})"
            )
        return self


class OutputConfig(_Section):
    """What a run writes."""

    write_landmarks: bool = Field(True, description="write landmarks.ply")
    write_keyframes: bool = Field(True, description="write keyframes.tum")
    rerun_path: Path | None = Field(
        None, strict=False, description="write a rerun recording (.rrd) here"
    )
    progress: bool = Field(True, description="progress bar on a terminal")


class BatchConfig(_Section):
    """Resources of each task of a batch (``evvo eval-batch --backend ray``); not part of a
    run's result, so not of its resume key."""

    cpus_per_task: float = Field(1.0, gt=0, description="CPUs a Ray task asks for")
    gpus_per_task: float = Field(0.0, ge=0, description="GPUs a Ray task asks for")


class EvvoConfig(_Section):
    """The root configuration: one section per stage."""

    data: DataConfig = Field(default_factory=DataConfig)
    features: FeatureConfig = Field(default_factory=FeatureConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    disparity: DisparityConfig = Field(default_factory=DisparityConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    batch: BatchConfig = Field(default_factory=BatchConfig)


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line for a pydantic error: the source, the first bad key (``<root>`` for a check
    across keys) and the message, with how many more there are."""
    first = err.errors()[0]
    key = ".".join(str(part) for part in first["loc"]) or "<root>"
    if first["type"] == "extra_forbidden":
        message = "unknown key"
    else:
        message = first["msg"]
        if "input" in first and not isinstance(first["input"], dict):
            message += f" (got {first['input']!r})"
    more = len(err.errors()) - 1
    suffix = f" (+{more} more)" if more else ""
    return f"{source}: config key '{key}': {message}{suffix}"


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file: {err.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    try:
        data = _load_yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: invalid YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a mapping of sections")
    return data


def _apply_override(data: dict[str, Any], override: str) -> None:
    key, sep, raw_value = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set '{override}': expected section.key=value")
    try:
        value = _load_yaml(raw_value) if raw_value.strip() else None
    except yaml.YAMLError:
        value = raw_value
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set '{override}': config key '{part}' is not a section")
        node = child
    node[parts[-1]] = value


def load_config(path: Path | str | None = None, overrides: Iterable[str] = ()) -> EvvoConfig:
    """Build the configuration from defaults, an optional YAML file and ``key=value`` overrides.

    Raises:
        ConfigError: one line naming the file and the offending key.
    """
    data: dict[str, Any] = _read_yaml(Path(path)) if path is not None else {}
    source = str(path) if path is not None else "config"
    overrides = list(overrides)
    for override in overrides:
        _apply_override(data, override)
    if overrides:
        source = f"{source} with --set" if path is not None else "--set"
    try:
        return EvvoConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def config_to_dict(config: EvvoConfig) -> dict[str, Any]:
    """Plain JSON/YAML-ready dict (enums as strings, paths as strings)."""
    return config.model_dump(mode="json")


def save_config(config: EvvoConfig, path: Path | str) -> Path:
    """Write the config actually used, as YAML that :func:`load_config` reads back."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
    return path
