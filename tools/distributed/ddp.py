"""Data-parallel training with torch.distributed: one process per rank, gradients averaged.

Two ways to start: ``evvo train ... --ddp N`` spawns N processes on this machine
(:func:`launch`; they meet in a temporary file store), or ``torchrun`` starts the command on
each node and sets ``RANK``/``WORLD_SIZE``/``MASTER_ADDR``/``MASTER_PORT``
(:func:`context_from_env`). The
process-group backend is gloo on the CPU and nccl when training on CUDA (one GPU per rank,
``cuda:LOCAL_RANK``).

The trainers use :class:`DistContext` to shard the simulated training sequences over the ranks
(``torch.utils.data.DistributedSampler`` over sequence indices), wrap their loss in
``DistributedDataParallel``, and let rank 0 alone write checkpoints and metrics.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from evvo.errors import ConfigError, DistributedError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistContext:
    """This process's place in the group; ``world_size`` 1 is plain single-process training."""

    rank: int = 0
    world_size: int = 1
    backend: str = "gloo"
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, indices: list[int]) -> list[int]:
        """This rank's share of ``indices`` (every rank gets the same count; with too few
        items some are repeated, as ``DistributedSampler`` pads)."""
        if not self.active:
            return list(indices)
        sampler = torch.utils.data.distributed.DistributedSampler(
            list(indices), num_replicas=self.world_size, rank=self.rank, shuffle=False
        )
        return [indices[i] for i in sampler]

    @property
    def device(self) -> torch.device:
        """Where this rank's collectives (and, on CUDA, its training) run."""
        if self.backend == "nccl":
            return torch.device("cuda", self.local_rank)
        return torch.device("cpu")

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """``DistributedDataParallel(module)`` in a group (rank 0's weights broadcast now)."""
        if not self.active:
            return module
        ids = [self.local_rank] if self.backend == "nccl" else None
        return torch.nn.parallel.DistributedDataParallel(module, device_ids=ids)

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (every rank must call it)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return float(t.item()) / self.world_size

    def gather(self, value: Any) -> list[Any]:
        """``value`` of every rank, in rank order (every rank must call it)."""
        if not self.active:
            return [value]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, value)
        return out

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-1 of the parameters' bytes: equal on all ranks when they are in sync. (Buffers such
    as BatchNorm statistics are not averaged: DDP copies rank 0's at each forward, and rank 0's
    are the ones saved.)"""
    h = hashlib.sha1()
    for name, p in sorted(module.named_parameters()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def ddp_summary(ctx: DistContext, digests: list[str]) -> dict:
    """What a distributed run records in its summary: the group, and whether every rank ended
    with the same weights (it must: the gradients are averaged)."""
    return {
        "world_size": ctx.world_size,
        "backend": ctx.backend,
        "weights_sha1": digests,
        "ranks_in_sync": len(set(digests)) == 1,
    }


def env_world_size() -> int:
    """The group size ``torchrun`` (or :func:`launch`) set in the environment; 1 outside one."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def context_from_env(device: str = "cpu") -> DistContext:
    """The context ``torchrun`` (or :func:`launch`) set up, gloo for ``device`` cpu and nccl
    for cuda; a single process otherwise."""
    world = env_world_size()
    if world <= 1:
        return DistContext()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    backend = "nccl" if device == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        init = os.environ.get(INIT_ENV, "env://")  # launch() sets a file store; torchrun env://
        dist.init_process_group(
            backend, init_method=init, rank=rank, world_size=world, timeout=COLLECTIVE_TIMEOUT
        )
    return DistContext(rank, world, dist.get_backend(), local_rank)


def training_device(requested: str, ctx: DistContext) -> torch.device:
    """``cpu``, or this rank's GPU for ``cuda`` (a clear error when torch sees none)."""
    if requested == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("training device 'cuda' requested, but torch sees no CUDA GPU")
    return torch.device("cuda", ctx.local_rank if ctx.active else 0)


# ranks simulate their shards (rank 0 the held-out seed too) before the first collective
COLLECTIVE_TIMEOUT = datetime.timedelta(hours=2)


def finish(ctx: DistContext, ok: bool = True) -> None:
    """Leave the group: after a barrier when this rank succeeded; at once when it failed, so
    that it exits and the launcher (``mp.spawn``, torchrun) stops the other ranks instead of
    leaving them waiting in a collective."""
    if ctx.active and dist.is_initialized():
        if ok:
            dist.barrier()
        dist.destroy_process_group()


INIT_ENV = "EVVO_DIST_INIT"


def _worker(rank: int, world: int, store: str, fn: Callable[..., Any], args: tuple) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world))
    os.environ[INIT_ENV] = store
    try:
        fn(*args)
    except BaseException as err:
        record_error(rank, err)
        raise
    # the work is done and written: skip the interpreter's teardown, where the destructors of
    # native thread pools (gloo, OpenMP, OpenCV) occasionally aborted a finished rank
    # ("terminate called without an active exception", once in CI)
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(0)


def record_error(rank: int, err: BaseException) -> None:
    """Note this rank's error beside :func:`launch`'s file store (once, the first): the first
    rank to fail is the cause, the others then fail in their collectives."""
    store = os.environ.get(INIT_ENV, "")
    if not store.startswith("file://"):
        return
    path = Path(store.removeprefix("file://")).parent / f"error.{rank}"
    if path.exists():
        return
    lines = [line for line in str(err).strip().splitlines() if line.strip()]
    message = f"{type(err).__name__}: {lines[-1] if lines else ''}".rstrip(": ")
    path.write_text(json.dumps([time.time(), rank, message]))


@contextlib.contextmanager
def joined(device: str = "cpu"):
    """This process's :class:`DistContext` for the duration of a ``with`` block; on an error
    the rank records it and leaves the group at once (see :func:`finish`)."""
    ctx = context_from_env(device)
    try:
        yield ctx
    except BaseException as err:
        record_error(ctx.rank, err)
        finish(ctx, ok=False)
        raise
    finish(ctx)


def _first_error(folder: Path) -> str | None:
    errors = []
    for path in folder.glob("error.*"):
        try:
            errors.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    if not errors:
        return None
    _, rank, message = min(errors)
    return f"rank {rank} failed: {message}"


def launch(fn: Callable[..., Any], world_size: int, *args: Any) -> None:
    """Run ``fn(*args)`` in ``world_size`` processes on this machine, ranks 0..N-1; each
    calls :func:`context_from_env` to join the group. Raises if a rank failed."""
    import torch.multiprocessing as mp

    if world_size < 1:
        raise ConfigError(f"--ddp {world_size}: must be at least 1")
    # the ranks meet in a file store: with env:// rank 0 would host the TCP store, and a rank
    # still leaving the group when rank 0 exits could abort (seen in CI)
    with tempfile.TemporaryDirectory(prefix="evvo-ddp-") as tmp:
        store = f"file://{Path(tmp) / 'store'}"
        try:
            mp.spawn(_worker, args=(world_size, store, fn, args), nprocs=world_size, join=True)
        except mp.ProcessRaisedException as err:
            first = _first_error(Path(tmp)) or str(err).strip().splitlines()[-1]
            raise DistributedError(f"distributed training: {first}") from None
        except mp.ProcessExitedException as err:
            first = _first_error(Path(tmp))
            raise DistributedError(f"distributed training: {first or err}") from None
