"""``evvo train tracker``: supervised training of the tracker network on simulated sequences.

Each iteration takes the tracks that start at one frame of one sequence, encodes their templates
once, then unrolls ``unroll`` steps: an SBT-Max patch around the current estimate of each track
(randomly rotated, scaled and shifted per step), one batched forward pass, the prediction mapped
back through the inverse augmentation, the estimate advanced. Loss: truncated L1 between the
predicted and true displacement (a step whose error exceeds the patch radius is ignored), mean
over the kept steps. The unroll length grows on a schedule; Adam. Checkpoints hold the weights,
the optimiser, the config and metrics; ``--resume`` continues from one.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    field_validator,
    model_validator,
)

from evvo.errors import TrackingError
from evvo.frontend.events import sbt_max_patches
from evvo.frontend.nets.tracker_net import PATCH, TrackerNet, TrackerPreset
from evvo.sequence.calib import invert_se3
from evvo.tools.distributed.ddp import DistContext, training_device
from evvo.tools.simulate.config import PRESETS, RigKind, build_config
from evvo.tools.simulate.run import cached_sequence
from evvo.tools.train.checkpoints import (
    MetricsLog,
    finish_training,
    load_weights,
    load_yaml_model,
    read_checkpoint,
    read_resume_checkpoint,
    resume_from,
    schedule_at,
)
from evvo.tools.train.checkpoints import save_checkpoint as _save
from evvo.tools.train.tracker_data import TrackSequence
from evvo.tools.train.triangulate import triangulate_dlt

log = logging.getLogger(__name__)
FORMAT = "evvo-tracker-1"


class TrainDataConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preset: str = Field("tiny", description=f"simulation preset: {', '.join(PRESETS)}")
    duration_s: float = Field(2.0, gt=0)
    seeds: list[int] = Field(default_factory=lambda: list(range(100, 112)), min_length=1)
    speeds: list[PositiveFloat] = Field(default_factory=lambda: [1.0, 2.0, 4.0], min_length=1)
    rigs: list[RigKind] | None = Field(
        None,
        description="rig geometry of each seed, taken in turn like the speeds "
        "(None: the trainer's default rig)",
    )
    near_objects: int = Field(
        0,
        ge=0,
        le=8,
        description="small objects centred 1-2.2 m ahead in every scene (large disparities)",
    )
    cache_dir: Path | None = None

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, value: str) -> str:
        if value not in PRESETS:
            raise ValueError(f"unknown simulation preset: choose from {', '.join(PRESETS)}")
        return value

    def simulated(
        self,
        prefix: str,
        rig: str | None = None,
        progress: bool = False,
        indices: list[int] | None = None,
    ) -> list[Path]:
        """Simulate (once, cached) every seed (or those at ``indices``), the speeds and rigs
        (``rig`` when ``rigs`` is not set) taken in turn; the data files."""
        paths = []
        for i, seed in enumerate(self.seeds):
            if indices is not None and i not in indices:
                continue
            speed = self.speeds[i % len(self.speeds)]
            name = f"{prefix}_s{seed}_v{speed:g}"
            if self.rigs:
                rig = self.rigs[i % len(self.rigs)].value
                name += "" if rig == RigKind.aligned.value else f"_{rig}"
            sim = build_config(
                self.preset,
                name=name,
                seed=seed,
                duration_s=self.duration_s,
                speed=speed,
                rig=rig,
                near_objects=self.near_objects,
            )
            paths.append(cached_sequence(sim, self.cache_dir, progress))
        return paths


class TrainTrackerConfig(BaseModel):
    """Everything a training run depends on (saved in every checkpoint)."""

    model_config = ConfigDict(extra="forbid")
    preset: TrackerPreset = TrackerPreset.cpu
    data: TrainDataConfig = Field(default_factory=TrainDataConfig)
    step_us: int = Field(10_000, gt=0, description="event window per step, us")
    iterations: int = Field(3000, gt=0)
    batch_tracks: int = Field(32, gt=0, description="tracks per iteration (one start frame)")
    unroll_schedule: list[tuple[NonNegativeInt, PositiveInt]] = Field(
        default_factory=lambda: [(0, 4), (1500, 8), (2500, 12)],
        min_length=1,
        description="(from iteration, unroll steps)",
    )
    lr: float = Field(1e-3, gt=0)
    rotation_deg: float = Field(15.0, ge=0)
    scale: float = Field(0.1, ge=0)
    translation_px: float = Field(3.0, ge=0)
    frame_every_steps: int | None = Field(
        None,
        gt=0,
        description="frames within the unroll, as the hybrid tracker meets them: after every N "
        "steps the estimate moves to the GT position plus Gaussian noise of frame_noise_px "
        "(KLT's answer) and the next patch is cut there (plus the step's augmentation shift), "
        "the recurrent state kept (None: off; validation runs without them)",
    )
    frame_noise_px: float = Field(0.3, ge=0, description="sigma of that KLT answer, px per axis")
    supervision: Literal["tracks", "pose"] = Field(
        "tracks", description="GT tracks, or pose supervision (DLT + reprojection, fine-tuning)"
    )
    init_checkpoint: Path | None = Field(None, description="start from these weights")
    seed: int = 0
    threads: int = Field(2, gt=0)
    device: Literal["cpu", "cuda"] = Field(
        "cpu", description="where the network trains (patches are built on the CPU)"
    )
    checkpoint_every: int = Field(250, gt=0)
    log_every: int = Field(25, gt=0)

    def unroll_at(self, iteration: int) -> int:
        return schedule_at(self.unroll_schedule, iteration)

    @model_validator(mode="after")
    def _pose_supervision_is_consistent(self) -> TrainTrackerConfig:
        if self.supervision == "pose" and any(r != RigKind.aligned for r in self.data.rigs or []):
            raise ValueError("pose supervision needs aligned-rig sequences (data.rigs: [aligned])")
        if self.supervision == "pose" and self.frame_every_steps is not None:
            raise ValueError("frame_every_steps moves the tracks to their GT: not with pose")
        return self


def load_train_config(path: Path) -> TrainTrackerConfig:
    return load_yaml_model(path, TrainTrackerConfig)


def build_sequences(
    cfg: TrainTrackerConfig, progress: bool = False, indices: list[int] | None = None
) -> list[TrackSequence]:
    """Simulate (once, cached) and load the training sequences: every seed (or those at
    ``indices``), the speeds in turn."""
    max_steps = max(steps for _, steps in cfg.unroll_schedule)
    sequences = []
    for path in cfg.data.simulated("train", rig="aligned", progress=progress, indices=indices):
        seq = TrackSequence(path, cfg.step_us, max_steps)
        if seq.starts:
            sequences.append(seq)
        log.info("training sequence %s: %d tracks", path.name, seq.num_tracks)
    if not sequences:
        raise TrackingError("no training tracks: the simulated sequences are too short")
    return sequences


def _augment(rng: np.random.Generator, n: int, cfg: TrainTrackerConfig) -> tuple[np.ndarray, ...]:
    """Per track: A (n, 2, 2) = scale * rotation, and a shift (n, 2) px."""
    theta = np.deg2rad(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg, n))
    s = 1 + rng.uniform(-cfg.scale, cfg.scale, n)
    A = (
        np.stack(
            [
                np.stack([np.cos(theta), -np.sin(theta)], -1),
                np.stack([np.sin(theta), np.cos(theta)], -1),
            ],
            1,
        )
        * s[:, None, None]
    )
    shift = rng.uniform(-cfg.translation_px, cfg.translation_px, (n, 2))
    return A, shift


def _unroll(
    net: TrackerNet,
    seq: TrackSequence,
    start_index: int,
    track_ids: np.ndarray,
    steps: int,
    cfg: TrainTrackerConfig,
    rng: np.random.Generator | None,
):
    """Run the network on its own predictions; yields (step j, patch centres (K, 2), predicted
    displacement (K, 2) tensor in the image frame) and advances the estimate after each (to
    the GT plus noise after every ``cfg.frame_every_steps``: a frame's KLT answer; no noise
    when ``rng`` is None)."""
    start = seq.starts[start_index]
    device = next(net.parameters()).device
    templates = torch.from_numpy(start.templates[track_ids][:, None]).to(device)
    template = net.encode_template(templates)
    estimate = start.gt_uv[track_ids][:, 0].astype(np.float64).copy()
    state = None
    for j in range(1, steps + 1):
        t0 = start.t_us + (j - 1) * seq.step_us
        x, y, t, p = seq.window(t0, t0 + seq.step_us)
        n = len(estimate)
        if rng is not None:
            A, shift = _augment(rng, n, cfg)
        else:
            A, shift = np.tile(np.eye(2), (n, 1, 1)), np.zeros((n, 2))
        centre = estimate + shift
        # Events of each track mapped into its augmented patch frame: c + A (e - c).
        patches = np.empty((n, 10, PATCH, PATCH), np.float32)
        ev = np.column_stack([x, y]).astype(np.float64)
        for k in range(n):  # per track: its own transform (events near it only)
            near = np.all(np.abs(ev - centre[k]) < PATCH, axis=1)
            moved = centre[k] + (ev[near] - centre[k]) @ A[k].T
            patches[k] = sbt_max_patches(
                moved[:, 0],
                moved[:, 1],
                t[near],
                p[near],
                t0,
                t0 + seq.step_us,
                centre[k : k + 1],
            )[0]
        pred_aug, state = net(template, torch.from_numpy(patches).to(device), state)
        A_inv = torch.from_numpy(np.linalg.inv(A)).float().to(device)
        pred = torch.einsum("nij,nj->ni", A_inv, pred_aug)  # back to the image frame
        yield j, centre, pred
        estimate = centre + pred.detach().cpu().numpy()
        if cfg.frame_every_steps and j % cfg.frame_every_steps == 0:
            estimate = start.gt_uv[track_ids, j].astype(np.float64)
            if rng is not None:
                estimate += rng.normal(0.0, cfg.frame_noise_px, estimate.shape)


def _truncated_l1(pred: torch.Tensor, target: np.ndarray) -> torch.Tensor:
    """Mean L1 over the tracks whose error is under the patch radius (lost steps do not teach)."""
    err = (pred - torch.from_numpy(target.astype(np.float32)).to(pred.device)).abs().sum(dim=1)
    keep = (err.detach() < PATCH // 2).float()
    return (err * keep).sum() / keep.sum().clamp(min=1)


def _endpoint_stats(err_px: np.ndarray) -> dict:
    """Median error at the end of an unroll and the share of tracks within 3 px."""
    return {"endpoint_px": float(np.median(err_px)), "tracked": float(np.mean(err_px < 3.0))}


def unroll_loss(
    net: TrackerNet,
    seq: TrackSequence,
    start_index: int,
    track_ids: np.ndarray,
    steps: int,
    cfg: TrainTrackerConfig,
    rng: np.random.Generator | None,
) -> tuple[torch.Tensor, dict]:
    """Truncated L1 loss against the GT tracks; ``rng=None`` disables augmentation."""
    gt = seq.starts[start_index].gt_uv[track_ids]  # (K, S + 1, 2)
    losses, errors = [], []
    for j, centre, pred in _unroll(net, seq, start_index, track_ids, steps, cfg, rng):
        losses.append(_truncated_l1(pred, gt[:, j] - centre))
        errors.append(np.linalg.norm(centre + pred.detach().cpu().numpy() - gt[:, j], axis=1))
    return torch.stack(losses).mean(), _endpoint_stats(errors[-1])


def pose_supervised_loss(
    net: TrackerNet,
    seq: TrackSequence,
    start_index: int,
    track_ids: np.ndarray,
    steps: int,
    cfg: TrainTrackerConfig,
    rng: np.random.Generator | None,
) -> tuple[torch.Tensor, dict]:
    """The paper's fine-tuning loss, without GT tracks: each predicted track is triangulated
    (DLT) from the GT camera poses, reprojected into every pose, and the predictions are pulled
    towards the reprojections (truncated L1)."""
    if seq.pose_gt is None:
        raise TrackingError("pose supervision needs pose ground truth")
    if not seq.aligned:
        raise TrackingError("pose supervision needs aligned-rig sequences (data.rigs: [aligned])")
    start = seq.starts[start_index]
    times = start.t_us + seq.step_us * np.arange(steps + 1)
    poses = seq.pose_gt.interpolate(times)  # (S + 1, 4, 4) T_world_cam
    centres, preds = [], []
    for _, centre, pred in _unroll(net, seq, start_index, track_ids, steps, cfg, rng):
        centres.append(centre)
        preds.append(pred)
    positions = [start.gt_uv[track_ids][:, 0]] + [
        c + p.detach().cpu().numpy() for c, p in zip(centres, preds, strict=True)
    ]
    track_uv = np.stack(positions, axis=1)  # (K, S + 1, 2) predicted, start included
    targets = np.empty_like(track_uv)
    T_cam_world = invert_se3(poses)
    for k in range(len(track_uv)):
        point = triangulate_dlt(seq.calib.unproject(track_uv[k]), poses)
        targets[k] = seq.calib.project(T_cam_world[:, :3, :3] @ point + T_cam_world[:, :3, 3])
    losses = [
        _truncated_l1(pred, targets[:, j + 1] - centre)
        for j, (centre, pred) in enumerate(zip(centres, preds, strict=True))
    ]
    reproj = np.linalg.norm(track_uv[:, 1:] - targets[:, 1:], axis=2)
    return torch.stack(losses).mean(), _endpoint_stats(reproj[:, -1])


class _UnrollLoss(torch.nn.Module):
    """The training loss as a module, so ``DistributedDataParallel`` sees one forward per
    iteration (the unroll calls the network several times)."""

    def __init__(self, net: TrackerNet, cfg: TrainTrackerConfig):
        super().__init__()
        self.net = net
        self.cfg = cfg
        self.loss_fn = pose_supervised_loss if cfg.supervision == "pose" else unroll_loss

    def forward(self, seq, start_index, track_ids, steps, rng):
        return self.loss_fn(self.net, seq, start_index, track_ids, steps, self.cfg, rng)


def _datasets(
    cfg: TrainTrackerConfig, ctx: DistContext, progress: bool
) -> tuple[list[TrackSequence], TrackSequence | None]:
    """(this rank's training sequences, the held-out one on rank 0): the last seed is held
    out, the others shared over the ranks."""
    if not ctx.active:
        sequences = build_sequences(cfg, progress)
        return sequences[:-1] or sequences, sequences[-1]
    n = len(cfg.data.seeds)
    train = build_sequences(cfg, progress, ctx.shard(list(range(n - 1)) or [0]))
    return train, _held_out(cfg, progress) if ctx.is_main else None


def _held_out(cfg: TrainTrackerConfig, progress: bool) -> TrackSequence:
    """The sequence of the last seed, the one validation uses."""
    return build_sequences(cfg, progress, [len(cfg.data.seeds) - 1])[0]


def train_tracker(
    cfg: TrainTrackerConfig,
    out_dir: Path,
    resume: Path | None = None,
    progress: bool = False,
    ctx: DistContext | None = None,
) -> dict:
    """Train; writes checkpoints, metrics.csv and summary.json into ``out_dir`` (rank 0 of a
    distributed run; every rank trains on its shard and the gradients are averaged)."""
    ctx = ctx or DistContext()
    device = training_device(cfg.device, ctx)  # before any work: a clear error
    ckpt = None if resume is None else read_resume_checkpoint(resume, cfg, FORMAT, "tracker")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, ctx.rank] if ctx.active else cfg.seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    net = TrackerNet.from_preset(cfg.preset)
    if cfg.init_checkpoint is not None:  # before the data: a bad file fails at once
        init = load_tracker(cfg.init_checkpoint).state_dict()
        load_weights(net, init, f"init_checkpoint {cfg.init_checkpoint}")
    if ckpt is not None:  # the same: weights of another network fail here
        load_weights(net, ckpt["model"], str(resume))
    train_set, held_out = _datasets(cfg, ctx, progress)
    net = net.to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    first, elapsed = 0, 0.0
    if ckpt is not None:
        first, elapsed = resume_from(ckpt, resume, opt, rng)
        if ctx.rank:  # the checkpoint holds rank 0's stream: the others draw afresh
            rng = np.random.default_rng([cfg.seed, ctx.rank, first])
    model = ctx.wrap(_UnrollLoss(net, cfg))
    started = time.perf_counter() - elapsed  # a resumed run's times go on from its checkpoint's
    header = ["iteration", "unroll", "loss", "endpoint_px", "tracked", "wall_s"]
    resume_at = first if ckpt is not None else None
    with MetricsLog(out_dir / "metrics.csv", header, resume_at, ctx.is_main) as metrics:
        for it in range(first, cfg.iterations):
            net.train()
            steps = cfg.unroll_at(it)
            # BatchNorm needs two samples per batch in training mode: skip lone tracks
            choices = [
                (seq, i)
                for seq in train_set
                for i, s in enumerate(seq.starts)
                if s.gt_uv.shape[1] > steps and len(s.gt_uv) > 1
            ]
            if not choices:
                raise TrackingError(f"no start frame with two tracks of {steps} steps")
            seq, si = choices[int(rng.integers(len(choices)))]
            n = len(seq.starts[si].gt_uv)
            ids = rng.choice(n, size=min(n, cfg.batch_tracks), replace=False)
            loss, info = model(seq, si, ids, steps, rng)
            opt.zero_grad()
            loss.backward()  # distributed: gradients averaged over the ranks here
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            if it % cfg.log_every == 0 or it == cfg.iterations - 1:
                loss_value = ctx.mean(loss.item())
                endpoint, tracked = ctx.mean(info["endpoint_px"]), ctx.mean(info["tracked"])
                metrics.row(
                    [
                        it,
                        steps,
                        f"{loss_value:.4f}",
                        f"{endpoint:.3f}",
                        f"{tracked:.3f}",
                        f"{time.perf_counter() - started:.1f}",
                    ]
                )
                log.info(
                    "it %d unroll %d loss %.3f endpoint %.2f px", it, steps, loss_value, endpoint
                )
            if ctx.is_main and ((it + 1) % cfg.checkpoint_every == 0 or it == cfg.iterations - 1):
                wall = time.perf_counter() - started
                save_checkpoint(out_dir / "last.pt", net, opt, cfg, it + 1, {}, rng, wall)
    num_tracks = sum(ctx.gather(sum(s.num_tracks for s in train_set)))
    return finish_training(
        ctx,
        net,
        cfg,
        out_dir,
        "tracker.pt",
        FORMAT,
        started,
        {"num_train_tracks": num_tracks},
        lambda: validate(net, held_out, cfg),
    )


@torch.no_grad()
def validate(net: TrackerNet, seq: TrackSequence, cfg: TrainTrackerConfig) -> dict:
    """Endpoint error after the longest unroll on a held-out sequence, against zero motion;
    without frames in the unroll (``frame_every_steps``), so that every config measures the
    same thing."""
    net.eval()
    steps = max(s for _, s in cfg.unroll_schedule)
    plain = cfg.model_copy(update={"frame_every_steps": None})
    errs, zero = [], []
    for si, start in enumerate(seq.starts):
        ids = np.arange(len(start.gt_uv))
        _, info = unroll_loss(net, seq, si, ids, steps, plain, None)
        errs.append(info["endpoint_px"])
        zero.append(
            float(np.median(np.linalg.norm(start.gt_uv[:, steps] - start.gt_uv[:, 0], axis=1)))
        )
    return {
        "steps": steps,
        "median_endpoint_px": float(np.median(errs)),
        "zero_motion_median_endpoint_px": float(np.median(zero)),
    }


def validate_weights(cfg: TrainTrackerConfig, weights: Path, progress: bool = False) -> dict:
    """:func:`validate` of the network in ``weights`` on the held-out (last) sequence of
    ``cfg``, without training: how another file (committed weights, a checkpoint of another
    run) does on this run's validation."""
    torch.set_num_threads(cfg.threads)
    net = load_tracker(weights)  # before the simulation: a bad file fails at once
    return {"weights": str(weights), **validate(net, _held_out(cfg, progress), cfg)}


def save_checkpoint(
    path: Path,
    net,
    opt,
    cfg: TrainTrackerConfig,
    iteration: int,
    metrics: dict,
    rng: np.random.Generator | None = None,
    wall_s: float | None = None,
):
    _save(path, net, opt, cfg, iteration, metrics, rng, FORMAT, wall_s)


def load_tracker(path: Path) -> TrackerNet:
    """A trained network from a checkpoint written by :func:`train_tracker`."""
    ckpt = read_checkpoint(path, FORMAT, "tracker")
    net = TrackerNet.from_preset(ckpt["preset"])
    load_weights(net, ckpt["model"], str(path))
    net.trained_step_us = int(ckpt.get("config", {}).get("step_us", 10_000))
    return net.eval()
