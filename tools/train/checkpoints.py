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

# The config keys a resume may change: how long the run goes on, how often it logs and saves,
# where and on how many threads it runs, where the simulated sequences are cached (their
# contents are keyed by their settings). Every other key defines what the run trains: the
# optimiser state a resume restores (its learning rate among it) and the config the new
# checkpoints record are those of the checkpoint's run.
RESUMABLE_KEYS = (
    "iterations",
    "checkpoint_every",
    "log_every",
    "threads",
    "device",
    "data.cache_dir",
)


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
    wall_s: float | None = None,
) -> None:
    """Weights, optimiser, config, metrics, the RNG states (so a resume continues the same
    sampling stream) and the training time so far, s (so a resumed run's wall time covers the
    whole run); ``fmt`` tells the kinds of network apart."""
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
            "wall_s": wall_s,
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
    ``started_s``, a ``time.perf_counter()`` reading, validation included (a resumed run's
    ``started_s`` is set back by its checkpoint's ``wall_s``); parameters; the data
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


def _flat(config: dict, prefix: str = "") -> dict:
    """``{"data.seeds": [...], ...}``: the nested keys of a config dict, dotted."""
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_changes(saved: dict, cfg: BaseModel) -> list[tuple[str, object, object]]:
    """``(key, checkpoint's value, cfg's value)`` for the keys, other than
    :data:`RESUMABLE_KEYS`, where a checkpoint's config and ``cfg`` differ; keys the checkpoint
    lacks (written before they existed) count at their defaults."""
    kind = type(cfg)
    try:
        was = _flat(json.loads(kind.model_validate(saved).model_dump_json()))
    except ValidationError:  # a config of an older version: its keys over the defaults
        was = {**_flat(json.loads(kind().model_dump_json())), **_flat(saved)}
    now = _flat(json.loads(cfg.model_dump_json()))
    return [
        (key, was.get(key), now.get(key))
        for key in sorted(set(was) | set(now))
        if key not in RESUMABLE_KEYS and was.get(key) != now.get(key)
    ]


def read_resume_checkpoint(path: Path, cfg: BaseModel, fmt: str, what: str) -> dict:
    """The checkpoint ``--resume`` continues from, checked against the config before any work:
    one with the optimiser state (not a run's final weights), trained with the same config
    but :data:`RESUMABLE_KEYS`, at an iteration the config's ``iterations`` reaches."""
    ckpt = read_checkpoint(path, fmt, what)
    if ckpt.get("optimizer") is None:
        raise ConfigError(
            f"{path}: final weights without the optimiser state --resume needs; resume from the "
            f"run's last.pt, or start a new run from these weights (init_checkpoint: {path})"
        )
    changes = config_changes(ckpt.get("config") or {}, cfg)
    if changes:
        listed = ", ".join(f"{key}={was} (the config says {now})" for key, was, now in changes)
        raise ConfigError(
            f"{path} was trained with {listed}; a resume may change only "
            f"{', '.join(RESUMABLE_KEYS)} (to train on with other settings, start a new run "
            f"from its weights: init_checkpoint: {path})"
        )
    iteration = int(ckpt["iteration"])
    if iteration > cfg.iterations:
        raise ConfigError(
            f"{path} is at iteration {iteration}, past the config's iterations: "
            f"{cfg.iterations}; set iterations to at least {iteration}"
        )
    return ckpt


def load_weights(net: torch.nn.Module, state: dict, source: str) -> None:
    """``net.load_state_dict(state)``; weights of another preset or architecture are a
    one-line :class:`ConfigError` naming ``source`` (the file) instead of torch's report."""
    try:
        net.load_state_dict(state)
    except RuntimeError as err:
        own = net.state_dict()
        missing = [k for k in own if k not in state]
        unexpected = [k for k in state if k not in own]
        shaped = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
        parts = [
            f"{len(keys)} tensors {label} (e.g. {keys[0]})"
            for keys, label in (
                (missing, "missing"),
                (unexpected, "unexpected"),
                (shaped, "of another shape"),
            )
            if keys
        ]
        detail = ", ".join(parts) if parts else str(err).strip().splitlines()[0]
        raise ConfigError(
            f"{source}: its weights do not fit this network (another preset or architecture): "
            f"{detail}"
        ) from None


def resume_from(ckpt: dict, path: Path, opt, rng: np.random.Generator) -> tuple[int, float]:
    """Load the optimiser and RNG states of a checkpoint from :func:`read_resume_checkpoint`
    (its weights: :func:`load_weights`, before the data); returns (the iteration to continue
    from, the training time it had taken, s)."""
    try:
        opt.load_state_dict(ckpt["optimizer"])
    except (ValueError, KeyError) as err:
        raise ConfigError(
            f"{path}: its optimiser state does not fit this network's parameters "
            f"({str(err).strip().splitlines()[0]})"
        ) from None
    if ckpt.get("rng") is not None:
        rng.bit_generator.state = ckpt["rng"]
        torch.set_rng_state(ckpt["torch_rng"])
    return int(ckpt["iteration"]), float(ckpt.get("wall_s") or 0.0)


class MetricsLog:
    """``metrics.csv``: a new file, or, resuming at iteration ``resume_at``, the file's rows of
    the iterations before it, appended to (the rows a run wrote after its checkpoint are
    dropped: the resumed run writes them again); ``enabled=False`` (ranks other than 0 of a
    distributed run) writes nothing."""

    def __init__(self, path: Path, header: list[str], resume_at: int | None, enabled: bool = True):
        self._file = None
        if not enabled:
            return
        kept = _rows_before(path, resume_at) if resume_at is not None else None
        self._file = path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerows(kept or [header])
        self._file.flush()

    def row(self, values: list) -> None:
        if self._file is not None:
            self._writer.writerow(values)
            self._file.flush()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()


def _rows_before(path: Path, iteration: int) -> list[list[str]] | None:
    """The header and the rows of the iterations before ``iteration`` of a metrics CSV;
    ``None`` when there is no such file."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        return None
    if not rows:
        return None

    def before(row: list[str]) -> bool:
        try:
            return int(row[0]) < iteration
        except (IndexError, ValueError):
            return False

    return [rows[0], *(row for row in rows[1:] if before(row))]


def schedule_at(schedule: list[tuple[int, int]], iteration: int) -> int:
    """The value of a ``[(from iteration, value), ...]`` schedule at ``iteration``."""
    value = schedule[0][1]
    for start, v in schedule:
        if iteration >= start:
            value = v
    return value
