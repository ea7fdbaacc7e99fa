"""What the training commands share: YAML configs, checkpoints, resume, the metrics CSV and the
summary a run ends with."""

from __future__ import annotations

import csv
import json
import pickle
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ValidationError

from evvo.config import format_validation_error
from evvo.errors import ConfigError
from evvo.frontend.nets.tracker_net import count_parameters
from evvo.tools.distributed.ddp import ddp_summary, weights_digest

M = TypeVar("M", bound=BaseModel)


def load_yaml_model(path: Path, model: type[M]) -> M:
    """A training config from YAML; errors name the file and the key."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError:
        raise ConfigError(f"{path}: invalid YAML") from None
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, str(path))) from None


def save_checkpoint(
    path: Path,
    net,
    opt,
    cfg: BaseModel,
    iteration: int,
    metrics: dict,
    rng: np.random.Generator | None,
    fmt: str,
) -> None:
    """Weights, optimiser, config, metrics and the RNG states (so a resume continues the same
    sampling stream); ``fmt`` tells the kinds of network apart."""
    torch.save(
        {
            "rng": None if rng is None else rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "model": net.state_dict(),
            "optimizer": None if opt is None else opt.state_dict(),
            "preset": cfg.preset.value,
            "iteration": iteration,
            "config": json.loads(cfg.model_dump_json()),
            "metrics": metrics,
            "format": fmt,
        },
        path,
    )


def finish_training(
    ctx,
    net,
    cfg: BaseModel,
    out_dir: Path,
    weights_name: str,
    fmt: str,
    started_s: float,
    counts: dict,
    validate: Callable[[], dict],
) -> dict:
    """What both trainers end with: the summary (iterations; wall time in s since
    ``started_s``, a ``time.perf_counter()`` reading, validation included; parameters; the data
    ``counts``, already gathered over the ranks; validation on rank 0; the config; on a
    distributed run, whether the ranks ended in sync), written by rank 0 with the final weights
    ``out_dir / weights_name`` and ``summary.json``. Every rank calls it."""
    digests = ctx.gather(weights_digest(net))
    validation = validate() if ctx.is_main else None  # inside the wall time, as before
    summary = {
        "iterations": cfg.iterations,
        "wall_s": time.perf_counter() - started_s,
        "parameters": count_parameters(net),
        **counts,
        "validation": validation,
        "config": json.loads(cfg.model_dump_json()),
    }
    if ctx.active:
        summary["ddp"] = ddp_summary(ctx, digests)
    if ctx.is_main:
        save_checkpoint(out_dir / weights_name, net, None, cfg, cfg.iterations, summary, None, fmt)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def read_checkpoint(path: Path, fmt: str, what: str) -> dict:
    """A checkpoint dict of format ``fmt``; one-line errors for missing or foreign files."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise ConfigError(f"{path}: checkpoint not found") from None
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as err:
        raise ConfigError(f"{path}: not a readable checkpoint ({err})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise ConfigError(f"{path}: not an evvo {what} checkpoint")
    return ckpt


def resume_from(path: Path, net, opt, rng: np.random.Generator, fmt: str, what: str) -> int:
    """Load weights, optimiser and RNG states; returns the iteration to continue from."""
    ckpt = read_checkpoint(path, fmt, what)
    net.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    if ckpt.get("rng") is not None:
        rng.bit_generator.state = ckpt["rng"]
        torch.set_rng_state(ckpt["torch_rng"])
    return int(ckpt["iteration"])


class MetricsLog:
    """``metrics.csv``: a new file, or appended to when resuming; ``enabled=False`` (ranks
    other than 0 of a distributed run) writes nothing."""

    def __init__(self, path: Path, header: list[str], resume: bool, enabled: bool = True):
        self._file = None
        if not enabled:
            return
        append = resume and path.exists()
        self._file = path.open("a" if append else "w", newline="")
        self._writer = csv.writer(self._file)
        if not append:
            self._writer.writerow(header)

    def row(self, values: list) -> None:
        if self._file is not None:
            self._writer.writerow(values)
            self._file.flush()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()


def schedule_at(schedule: list[tuple[int, int]], iteration: int) -> int:
    """The value of a ``[(from iteration, value), ...]`` schedule at ``iteration``."""
    value = schedule[0][1]
    for start, v in schedule:
        if iteration >= start:
            value = v
    return value
