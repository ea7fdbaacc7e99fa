"""``evvo train disparity``: supervised training of the disparity network on simulated
side-by-side sequences.

Samples: at every frame of every training sequence, up to ``tracks_per_frame`` GT tracks visible
in both cameras (rectified frame position, GT disparity ``f * b / Z``) and, with
``corners_per_frame``, Harris corners with their GT disparity from the depth maps; their
template and event strip built once (float16) from the events of ``window_us`` before the
frame. An iteration takes
the samples of ``batch_frames`` random frames (frame attention within each frame), mirrors them
across the epipolar axis at random, and minimises the L1 error of the disparity with Adam.
With ``uncertainty`` the network also has the error-scale head (:class:`DisparityNet`), trained
with the Laplace negative log-likelihood of the detached disparity error; with
``train_only_uncertainty`` only that head trains, on top of ``init_checkpoint``'s frozen
weights, ideally on sequences the disparity never trained on (so that the errors it learns are
those of unseen data). Checkpoints hold weights, optimiser, config and metrics; ``--resume``
continues.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from evvo.config import EvvoConfig, FeatureConfig
from evvo.errors import ConfigError, TrackingError
from evvo.frontend.disparity_learned import disparity_inputs, downsample_image, downsampled
from evvo.frontend.nets.disparity_net import PRESETS, DisparityNet, DisparityPreset
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth
from evvo.tools.distributed.ddp import DistContext, training_device
from evvo.tools.evaluate.disparity import (
    CornerDisparity,
    disparity_metrics,
    gt_disparity_samples,
    scale_metrics,
)
from evvo.tools.train.checkpoints import (
    MetricsLog,
    finish_training,
    load_weights,
    load_yaml_model,
    read_checkpoint,
    read_resume_checkpoint,
    resume_from,
    save_checkpoint,
)
from evvo.tools.train.tracker import TrainDataConfig

log = logging.getLogger(__name__)
FORMAT = "evvo-disparity-1"
# Harris corners detected per training frame before ``corners_per_frame`` are picked from them:
# the count the committed weights were trained with (the pipeline's before it kept 96 at 1280 px)
TRAINING_CORNERS = 64
# the corners' quality level of the training configs that do not set one (the pipeline's
# default when the first weights were trained)
TRAINING_QUALITY_LEVEL = 0.01


class DisparityDataConfig(TrainDataConfig):
    """The tracker's data section, with side-by-side ``demo`` sequences by default."""

    preset: str = "demo"
    seeds: list[int] = Field(default_factory=lambda: list(range(150, 160)), min_length=1)
    rigs: None = Field(None, description="not used: disparity needs the side-by-side rig")
    tracks_per_frame: int = Field(12, gt=1)
    corners_per_frame: int = Field(
        0,
        ge=0,
        description="also up to this many Harris corners per frame (the pipeline's features, "
        "often on depth edges), GT disparity from the depth maps",
    )
    corner_quality_level: float | None = Field(
        TRAINING_QUALITY_LEVEL,
        gt=0,
        lt=1,
        description="the corners' Harris quality level (features.quality_level); null: the "
        "pipeline's default for the image's width",
    )


class TrainDisparityConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preset: DisparityPreset = DisparityPreset.cpu
    data: DisparityDataConfig = Field(default_factory=DisparityDataConfig)
    window_us: int = Field(20_000, gt=0, description="events before the frame, us")
    d_min: float = Field(
        0.0,
        description="smallest disparity of the strip, px; negative: the strip starts below "
        "zero disparity, so a far point's small disparity lies inside it, not at its edge (the "
        "checkpoint records it and the pipeline's strip starts there; tried at -4 on the demo "
        "network, not kept: docs/benchmarks.md)",
    )
    num_bins: int = Field(5, gt=0)
    peak_prior: bool = Field(
        False, description="the head refines the soft-argmax of the correlation (DisparityNet)"
    )
    shift_px: int = Field(
        8, ge=0, description="random shift of the strip along the axis, px (below the template)"
    )
    downsample: int = Field(
        1,
        ge=1,
        description="the rectified pair downsampled by this factor before the samples are cut, "
        "as the pipeline does (disparity.learned_downsample; 3 at M3ED's 1280 px): d_min, "
        "shift_px and the targets are in the downsampled image's pixels",
    )
    refine_centre_px: float | None = Field(
        None,
        description="cut samples for the refining pass (disparity.learned_refine): each strip "
        "starts where the GT disparity falls at this position of the network's range, "
        "+- refine_jitter_px, as the pass places the strip around the coarse answer (d_min 0; "
        "the strip starts at 0 at the earliest)",
    )
    refine_jitter_px: float = Field(
        6.0, ge=0, description="uniform jitter of the refining samples' strip start, px"
    )
    init_checkpoint: Path | None = Field(
        None, description="start from these weights (same preset and peak_prior)"
    )
    uncertainty: bool = Field(
        False, description="the network has the error-scale head (Laplace NLL, DisparityNet)"
    )
    train_only_uncertainty: bool = Field(
        False,
        description="train only the error-scale head on init_checkpoint's frozen weights",
    )
    relative_floor_px: float | None = Field(
        None,
        gt=0,
        description="the L1 term relative to the disparity: each sample's error weighted by "
        "1 / max(GT disparity, this), normalised to a mean weight of 1, so a small (far) "
        "disparity's error weighs as its depth error does; None: plain L1, px",
    )
    iterations: int = Field(3000, gt=0)
    batch_frames: int = Field(4, gt=0)
    lr: float = Field(1e-3, gt=0)
    seed: int = 0
    threads: int = Field(2, gt=0)
    device: Literal["cpu", "cuda"] = Field("cpu", description="where the network trains")
    checkpoint_every: int = Field(250, gt=0)
    log_every: int = Field(25, gt=0)

    @property
    def patch(self) -> int:
        """The preset's template side, px (the strip: twice that along the axis)."""
        return PRESETS[self.preset].patch

    @model_validator(mode="after")
    def _shift_inside_the_range(self) -> TrainDisparityConfig:
        if self.shift_px >= self.patch:
            raise ValueError(f"shift_px must be below the template side ({self.patch} px)")
        if not -(self.patch - 2) <= self.d_min:
            raise ValueError(f"d_min must be at least {-(self.patch - 2)} px (a strip holding 0)")
        return self

    @model_validator(mode="after")
    def _refine_inside_the_range(self) -> TrainDisparityConfig:
        c = self.refine_centre_px
        if c is not None and (self.d_min != 0 or not 0 <= c - self.refine_jitter_px):
            raise ValueError("refine_centre_px needs d_min 0 and refine_jitter_px <= it")
        if c is not None and self.downsample != 1:
            raise ValueError("refine_centre_px: the refining pass looks at full resolution")
        if c is not None and c + self.refine_jitter_px >= self.patch - 1:
            raise ValueError(
                f"refine_centre_px + refine_jitter_px must be below {self.patch - 1} px"
            )
        return self

    @model_validator(mode="after")
    def _head_only_needs_weights(self) -> TrainDisparityConfig:
        if self.train_only_uncertainty and not (self.uncertainty and self.init_checkpoint):
            raise ValueError("train_only_uncertainty needs uncertainty: true and init_checkpoint")
        return self


def load_train_config(path: Path) -> TrainDisparityConfig:
    return load_yaml_model(path, TrainDisparityConfig)


@dataclass
class DisparitySamples:
    """``template`` (M, 3, P, P) and ``strip`` (M, 2B, 2P + 2 shift, P) float16, ``target`` (M,) px,
    ``frame`` (M,) int: samples of one frame share an id (frame attention)."""

    template: np.ndarray
    strip: np.ndarray
    target: np.ndarray
    frame: np.ndarray

    @property
    def frames(self) -> np.ndarray:
        return np.unique(self.frame)


def build_samples(
    path: Path, cfg: TrainDisparityConfig, rng: np.random.Generator, frame_offset: int = 0
) -> DisparitySamples:
    """The samples of one simulated sequence (side-by-side rig)."""
    templates, strips, targets, frames = [], [], [], []
    with Sequence.open(path) as seq:
        rect = seq.rectification()
        frame_stream = seq.frames("ovc/left")
        events = seq.events("prophesee/left")
        by_time = gt_disparity_samples(
            TracksGroundTruth(seq.paths.tracks_gt, rect), frame_stream.ts_us
        )
        detect = EvvoConfig(
            features=FeatureConfig(
                max_features=TRAINING_CORNERS, quality_level=cfg.data.corner_quality_level
            )
        )
        corners = CornerDisparity(seq, rect, detect) if cfg.data.corners_per_frame else None
        f = cfg.downsample

        def in_range(d_px: np.ndarray) -> np.ndarray:  # full-resolution px
            if cfg.refine_centre_px is not None:  # the strip follows the disparity
                return d_px >= 0
            return (d_px / f >= cfg.d_min) & (d_px / f < cfg.d_min + cfg.patch - 1)

        for k, t in enumerate(sorted(by_time)):
            uv, d = by_time[t]
            keep = in_range(d)
            uv, d = uv[keep], d[keep]
            if t < cfg.window_us or len(d) < 2:
                continue
            pick = rng.permutation(len(d))[: cfg.data.tracks_per_frame]
            uv, d = uv[pick], d[pick]
            image = rect.frame.rectify_image(frame_stream.at(t).image)
            if corners is not None:
                uv_c, d_c = corners(image, t)
                keep = in_range(d_c)
                pick = rng.permutation(int(keep.sum()))[: cfg.data.corners_per_frame]
                uv = np.concatenate([uv, uv_c[keep][pick]])
                d = np.concatenate([d, d_c[keep][pick]])
            w = events.read(t - cfg.window_us, t)
            xy = downsampled(rect.event.rectify_events(w.x, w.y), f)
            uv, d = downsampled(uv, f), d / f
            d_min = strip_start(cfg, d, rng)
            template, strip = disparity_inputs(
                downsample_image(image, f),
                xy,
                w.t_us,
                w.p,
                t - cfg.window_us,
                t,
                uv,
                rect.axis,
                rect.disparity_sign,
                d_min,
                cfg.num_bins,
                cfg.shift_px,
                cfg.patch,
            )
            templates.append(template.astype(np.float16))
            strips.append(strip.astype(np.float16))
            targets.append((d if cfg.refine_centre_px is None else d - d_min).astype(np.float32))
            frames.append(np.full(len(d), frame_offset + k))
    if not targets:
        raise TrackingError(f"{path}: no GT disparity sample")
    return DisparitySamples(
        np.concatenate(templates),
        np.concatenate(strips),
        np.concatenate(targets),
        np.concatenate(frames),
    )


def strip_start(
    cfg: TrainDisparityConfig, d_px: np.ndarray, rng: np.random.Generator
) -> float | np.ndarray:
    """Where the samples' strips start (px of the image the network sees): ``d_min``, or for
    refining samples, per sample, ``d - refine_centre_px`` +- ``refine_jitter_px`` (uniform),
    at least 0, so that the GT disparity ``d_px`` (N,) falls near the centre the refining pass
    puts the coarse answer at (within ``refine_centre_px + refine_jitter_px`` of the start)."""
    if cfg.refine_centre_px is None:
        return cfg.d_min
    jitter = rng.uniform(-cfg.refine_jitter_px, cfg.refine_jitter_px, len(d_px))
    return np.maximum(0.0, d_px - cfg.refine_centre_px + jitter)


def build_datasets(
    cfg: TrainDisparityConfig,
    rng: np.random.Generator,
    progress: bool = False,
    ctx: DistContext | None = None,
) -> tuple[DisparitySamples, DisparitySamples | None]:
    """(training samples, held-out samples of the last seed); in a distributed run the
    training seeds are shared over the ranks and only rank 0 holds the held-out samples."""
    ctx = ctx or DistContext()
    n = len(cfg.data.seeds)
    mine = ctx.shard(list(range(n - 1)) or [0])
    indices = sorted(set(mine) | ({n - 1} if ctx.is_main else set()))
    parts = {}
    for i, path in zip(
        indices, cfg.data.simulated("disp", progress=progress, indices=indices), strict=True
    ):
        parts[i] = build_samples(path, cfg, rng, frame_offset=100_000 * i)
        log.info("disparity sequence %s: %d samples", path.name, len(parts[i].target))
    train = [parts[i] for i in mine]
    merged = DisparitySamples(
        *(
            np.concatenate([getattr(p, f) for p in train])
            for f in ("template", "strip", "target", "frame")
        )
    )
    return merged, parts.get(n - 1) if ctx.is_main else None


def _batch(
    samples: DisparitySamples, frames: np.ndarray, rng: np.random.Generator | None, margin: int
):
    """Template, strip cropped to 2P rows (P: the template side), target offset from the crop's
    d_min, groups, and each crop's offset ``k`` (the target plus ``k`` is the sample's own
    disparity from d_min).

    Training (``rng``): the crop starts ``k`` rows off centre (k in [-margin, margin], targets
    kept inside the range), so the disparity is not predictable from the position alone, and the
    patches are mirrored across the axis at random."""
    sel = np.flatnonzero(np.isin(samples.frame, frames))
    patch = samples.template.shape[-1]
    template = samples.template[sel].astype(np.float32)
    target = samples.target[sel].copy()
    k = np.zeros(len(sel), np.int64)
    if rng is not None and margin:
        lo = np.maximum(-margin, np.ceil(target - (patch - 1)).astype(np.int64))
        hi = np.minimum(margin, np.floor(target).astype(np.int64))
        k = np.where(hi >= lo, lo + (rng.random(len(sel)) * (hi - lo + 1)).astype(np.int64), 0)
    rows = margin + k[:, None] + np.arange(2 * patch)[None, :]
    strip = np.take_along_axis(samples.strip[sel], rows[:, None, :, None], axis=2).astype(
        np.float32
    )
    target = target - k
    if rng is not None and rng.random() < 0.5:
        # mirror across the epipolar axis (columns): the x coordinate channel changes sign
        template = template[..., ::-1].copy()
        strip = strip[..., ::-1].copy()
        template[:, 1] = -template[:, 1]
    groups = torch.from_numpy(np.unique(samples.frame[sel], return_inverse=True)[1])
    return (
        torch.from_numpy(template),
        torch.from_numpy(strip),
        torch.from_numpy(target.astype(np.float32)),
        groups,
        torch.from_numpy(k.astype(np.float32)),
    )


class _Loss(torch.nn.Module):
    """The training loss as a module (one ``DistributedDataParallel`` forward per iteration):
    (loss to minimise, L1 error px). The loss is the L1 error (with ``relative_floor_px``,
    each sample's weighted by ``1 / max(d, floor)`` for its own disparity ``d`` (not the
    crop's target), the weights normalised to mean 1: a relative error, as the depth's), plus
    the Laplace negative log-likelihood ``|e| / b + log b`` of the detached error with the
    ``uncertainty`` head (the NLL alone when only the head trains)."""

    def __init__(
        self,
        net: DisparityNet,
        d_min: float,
        head_only: bool = False,
        relative_floor_px: float | None = None,
    ):
        super().__init__()
        self.net = net
        self.d_min = d_min
        self.head_only = head_only
        self.relative_floor_px = relative_floor_px

    def forward(self, template, strip, target, groups, shift):
        device = next(self.net.parameters()).device
        template, strip, target = template.to(device), strip.to(device), target.to(device)
        out, scale = self.net.predict(template, strip, groups.to(device))
        error = (self.d_min + out - target).abs()
        l1 = fit = error.mean()
        if self.relative_floor_px is not None:  # by the sample's disparity, not the crop's
            disparity = self.d_min + target + shift.to(device)
            weight = 1.0 / disparity.clamp(min=self.relative_floor_px)
            fit = (weight / weight.mean() * error).mean()
        if scale is None:
            return fit, l1
        nll = (error.detach() / scale + torch.log(scale)).mean()
        return (nll if self.head_only else fit + nll), l1


def _init_weights(cfg: TrainDisparityConfig) -> DisparityNet:
    """The weights of ``init_checkpoint``, checked against the config: a fine-tuning run must
    keep the network's variant and its inputs (the strip's start may move, but not under a
    frozen network: train_only_uncertainty)."""
    ckpt = read_checkpoint(cfg.init_checkpoint, FORMAT, "disparity")
    trained = ckpt.get("config", {})
    wanted = {
        "preset": cfg.preset.value,
        "num_bins": cfg.num_bins,
        "peak_prior": cfg.peak_prior,
        "window_us": cfg.window_us,
        "d_min": cfg.d_min,
    }
    defaults = {"num_bins": 5, "peak_prior": False, "window_us": 20_000, "d_min": 0.0}
    for key, value in wanted.items():
        was = ckpt["preset"] if key == "preset" else trained.get(key, defaults[key])
        if key == "d_min" and was != value and not cfg.train_only_uncertainty:
            log.info("the strip moves from d_min %s to %s px: the network learns it", was, value)
            continue
        if was != value:
            raise ConfigError(
                f"init_checkpoint {cfg.init_checkpoint} was trained with {key}={was}, "
                f"the config says {value}"
            )
    if trained.get("uncertainty", False) and not cfg.uncertainty:
        raise ConfigError(
            f"init_checkpoint {cfg.init_checkpoint} has the uncertainty head; set uncertainty: true"
        )
    return load_disparity(cfg.init_checkpoint)


def train_disparity(
    cfg: TrainDisparityConfig,
    out_dir: Path,
    resume: Path | None = None,
    progress: bool = False,
    ctx: DistContext | None = None,
) -> dict:
    """Train; writes checkpoints, metrics.csv and summary.json into ``out_dir`` (rank 0 of a
    distributed run; every rank trains on its shard and the gradients are averaged)."""
    ctx = ctx or DistContext()
    device = training_device(cfg.device, ctx)  # before any work: a clear error
    # the same config (a variant of the same state-dict keys would load silently), before the data
    ckpt = None if resume is None else read_resume_checkpoint(resume, cfg, FORMAT, "disparity")
    init = _init_weights(cfg) if cfg.init_checkpoint is not None else None  # before the data
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, ctx.rank] if ctx.active else cfg.seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    train, held_out = build_datasets(cfg, rng, progress, ctx)
    frames = train.frames
    net = DisparityNet.from_preset(cfg.preset, cfg.num_bins, cfg.peak_prior, cfg.uncertainty)
    if init is not None:  # a new uncertainty head keeps its initialisation
        missing, _ = net.load_state_dict(init.state_dict(), strict=False)
        if any(not k.startswith("log_scale.") for k in missing):
            raise ConfigError(f"init_checkpoint {cfg.init_checkpoint}: missing weights {missing}")
    if ckpt is not None:
        load_weights(net, ckpt["model"], str(resume))
    if cfg.train_only_uncertainty:
        for name, param in net.named_parameters():
            param.requires_grad_(name.startswith("log_scale."))
    net = net.to(device)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=cfg.lr)
    first, elapsed = 0, 0.0
    if ckpt is not None:
        first, elapsed = resume_from(ckpt, resume, opt, rng)
        if ctx.rank:  # the checkpoint holds rank 0's stream: the others draw afresh
            rng = np.random.default_rng([cfg.seed, ctx.rank, first])
    model = ctx.wrap(_Loss(net, cfg.d_min, cfg.train_only_uncertainty, cfg.relative_floor_px))
    started = time.perf_counter() - elapsed  # a resumed run's times go on from its checkpoint's
    header = ["iteration", "loss", "l1_px", "wall_s"]
    resume_at = first if ckpt is not None else None
    with MetricsLog(out_dir / "metrics.csv", header, resume_at, ctx.is_main) as metrics:
        for it in range(first, cfg.iterations):
            if cfg.train_only_uncertainty:  # frozen batch-norm statistics but the head's
                net.eval()
                net.log_scale.train()
            else:
                net.train()
            chosen = rng.choice(frames, size=min(cfg.batch_frames, len(frames)), replace=False)
            loss, l1 = model(*_batch(train, chosen, rng, cfg.shift_px))
            opt.zero_grad()
            loss.backward()  # distributed: gradients averaged over the ranks here
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            if it % cfg.log_every == 0 or it == cfg.iterations - 1:
                loss_value, l1_value = ctx.mean(loss.item()), ctx.mean(l1.item())
                wall = f"{time.perf_counter() - started:.1f}"
                metrics.row([it, f"{loss_value:.4f}", f"{l1_value:.4f}", wall])
                log.info("it %d loss %.3f, L1 %.3f px", it, loss_value, l1_value)
            if ctx.is_main and ((it + 1) % cfg.checkpoint_every == 0 or it == cfg.iterations - 1):
                wall = time.perf_counter() - started
                save_checkpoint(out_dir / "last.pt", net, opt, cfg, it + 1, {}, rng, FORMAT, wall)
    num_samples = sum(ctx.gather(len(train.target)))
    return finish_training(
        ctx,
        net,
        cfg,
        out_dir,
        "disparity.pt",
        FORMAT,
        started,
        {"num_train_samples": num_samples},
        lambda: validate(net, held_out, cfg),
    )


@torch.no_grad()
def validate(net: DisparityNet, samples: DisparitySamples, cfg: TrainDisparityConfig) -> dict:
    """Disparity metrics on held-out samples, and for a constant (their median) reference;
    with the uncertainty head, how well its scale ranks the errors (:func:`scale_metrics`)."""
    net.eval()
    preds, scales = [], []
    for f in samples.frames:
        template, strip, _, groups, _ = _batch(samples, np.array([f]), None, cfg.shift_px)
        device = next(net.parameters()).device
        pred, scale = net.predict(template.to(device), strip.to(device), groups.to(device))
        preds.append(cfg.d_min + pred.cpu().numpy())
        if scale is not None:
            scales.append(scale.cpu().numpy())
    order = np.concatenate([np.flatnonzero(samples.frame == f) for f in samples.frames])
    pred = np.concatenate(preds).astype(np.float64)
    target = samples.target[order].astype(np.float64)
    constant = np.full_like(target, np.median(target))
    out = {
        **disparity_metrics(pred, target),
        "constant_median": disparity_metrics(constant, target),
    }
    if scales:
        out["uncertainty"] = scale_metrics(np.concatenate(scales), np.abs(pred - target))
    return out


def load_disparity(path: Path) -> DisparityNet:
    """A trained network from a checkpoint written by :func:`train_disparity`."""
    ckpt = read_checkpoint(path, FORMAT, "disparity")
    config = ckpt.get("config", {})
    net = DisparityNet.from_preset(
        ckpt["preset"],
        int(config.get("num_bins", 5)),
        bool(config.get("peak_prior", False)),
        bool(config.get("uncertainty", False)),
    )
    load_weights(net, ckpt["model"], str(path))
    net.trained_window_us = int(config.get("window_us", 20_000))
    net.trained_d_min = float(config.get("d_min", 0.0))
    net.trained_downsample = int(config.get("downsample", 1))
    centre = config.get("refine_centre_px")
    net.trained_refine_centre_px = None if centre is None else float(centre)
    return net.eval()
