"""Data-parallel training with torch.distributed: one process per rank, gradients averaged.

Two ways to start: ``evvo train ... --ddp N`` spawns N processes on this machine
(:func:`launch`, a free local port), or ``torchrun`` starts the command on each node and sets
``RANK``/``WORLD_SIZE``/``MASTER_ADDR``/``MASTER_PORT`` (:func:`context_from_env`). The
process-group backend is gloo on the CPU (the training commands run on the CPU).

The trainers use :class:`DistContext` to shard the simulated training sequences over the ranks
(``torch.utils.data.DistributedSampler`` over sequence indices), wrap their loss in
``DistributedDataParallel``, and let rank 0 alone write checkpoints and metrics.
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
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

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """``DistributedDataParallel(module)`` in a group (rank 0's weights broadcast now)."""
        if not self.active:
            return module
        return torch.nn.parallel.DistributedDataParallel(module)

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (every rank must call it)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64)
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


def context_from_env() -> DistContext:
    """The context ``torchrun`` (or :func:`launch`) set up; a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank = int(os.environ["RANK"])
    if not dist.is_initialized():
        dist.init_process_group(
            "gloo", init_method="env://", rank=rank, world_size=world, timeout=COLLECTIVE_TIMEOUT
        )
    return DistContext(rank=rank, world_size=world, backend=dist.get_backend())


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, fn: Callable[..., Any], args: tuple) -> None:
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    fn(*args)


def launch(fn: Callable[..., Any], world_size: int, *args: Any) -> None:
    """Run ``fn(*args)`` in ``world_size`` processes on this machine, ranks 0..N-1; each
    calls :func:`context_from_env` to join the group. Raises if a rank failed."""
    import torch.multiprocessing as mp

    if world_size < 1:
        raise ConfigError(f"--ddp {world_size}: must be at least 1")
    try:
        mp.spawn(_worker, args=(world_size, _free_port(), fn, args), nprocs=world_size, join=True)
    except mp.ProcessRaisedException as err:
        lines = [line for line in str(err).strip().splitlines() if line.strip()]
        raise DistributedError(f"a training rank failed: {lines[-1] if lines else err}") from None
    except mp.ProcessExitedException as err:
        raise DistributedError(f"a training rank died: {err}") from None
