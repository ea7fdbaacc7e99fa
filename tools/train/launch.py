"""Start a training command in one process, in N local data-parallel processes (``--ddp N``),
or as one rank of a ``torchrun`` group (``WORLD_SIZE`` set in the environment)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import torch
from pydantic import BaseModel

from evvo.errors import ConfigError
from evvo.tools.distributed.ddp import env_world_size, joined, launch
from evvo.tools.train.checkpoints import read_resume_checkpoint


def trainer(module: str):
    """``(load_train_config, train_<module>)`` of ``evvo.tools.train.<module>``."""
    mod = importlib.import_module(f"evvo.tools.train.{module}")
    return mod.load_train_config, getattr(mod, f"train_{module}")


def trainer_format(module: str) -> str:
    return importlib.import_module(f"evvo.tools.train.{module}").FORMAT


def _rank_main(module: str, cfg: BaseModel, out: Path, resume: Path | None) -> None:
    with joined(cfg.device) as ctx:
        trainer(module)[1](cfg, out, resume, False, ctx)


def run_training(
    module: str,
    cfg: BaseModel,
    out: Path,
    resume: Path | None = None,
    progress: bool = False,
    ddp: int | None = None,
) -> dict | None:
    """Train ``module`` (tracker | disparity); returns rank 0's summary (``None`` on the other
    ranks of a ``torchrun`` group). With ``ddp`` N > 1 the N ranks share this machine's
    ``cfg.threads`` CPU threads."""
    in_torchrun = env_world_size() > 1
    if ddp is not None and ddp < 1:
        raise ConfigError(f"--ddp {ddp}: must be at least 1")
    if ddp is not None and ddp > 1:
        if in_torchrun:
            raise ConfigError("--ddp N starts its own processes: do not combine it with torchrun")
        if resume is not None:  # a bad file: the single-process error and exit code, now
            read_resume_checkpoint(resume, cfg, trainer_format(module), module)
        if cfg.device == "cuda" and ddp > torch.cuda.device_count():
            raise ConfigError(
                f"--ddp {ddp} with device cuda needs {ddp} GPUs; torch sees "
                f"{torch.cuda.device_count()}"
            )
        per_rank = cfg.model_copy(update={"threads": max(1, cfg.threads // ddp)})
        launch(_rank_main, ddp, module, per_rank, Path(out), resume)
        return json.loads((Path(out) / "summary.json").read_text())
    train = trainer(module)[1]
    if in_torchrun:
        with joined(cfg.device) as ctx:
            summary = train(cfg, Path(out), resume, False, ctx)
        return summary if ctx.is_main else None
    return train(cfg, Path(out), resume, progress)
