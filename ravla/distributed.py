"""torch.distributed for the training stages: ``torchrun --nproc-per-node N -m ravla compose SPEC``.

torchrun sets ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK``; :func:`init` joins the process group
(NCCL on GPUs, gloo on the CPU). The training loop wraps each stage's model in
DistributedDataParallel and gives every process its :class:`Shard` of the spec's batch: the
global batch stays ``batch_size``, split across the processes, and a run of N processes follows
the single-process run:

* every process draws the same global batch ids and the same random numbers for the whole batch
  (flow times, noise, random contexts), then keeps its own rows (:meth:`Shard.take`);
* losses are computed over the global batch: sums over rows go through :meth:`Shard.sum`, an
  all-reduce that gradients flow back through, and a batch-wide loss (InfoNCE's negatives) sees
  every process's rows through :meth:`Shard.gather`.

So the loss each process computes is the single-process loss of the whole batch, its gradient
(after DDP's average) the single-process gradient, up to float rounding.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from ravla.errors import RavlaError

log = logging.getLogger(__name__)


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_main() -> bool:
    return rank() == 0


def init(device: torch.device) -> bool:
    """Join the process group torchrun describes; False (and nothing done) outside torchrun."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    backend = "nccl" if device.type == "cuda" else "gloo"
    # long stages (collect, evaluate) run on rank 0 while the others wait at a barrier
    dist.init_process_group(backend, timeout=timedelta(hours=6))
    log.info("torch.distributed: rank %d of %d (%s)", rank(), world_size(), backend)
    return True


def local_device(device: torch.device) -> torch.device:
    """Under torchrun each process takes its own GPU (``LOCAL_RANK``) of a ``cuda`` device."""
    if device.type == "cuda" and world_size() > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return device


def close() -> None:
    """Leave the process group (at the end of a torchrun command)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if world_size() > 1:
        dist.barrier()


def broadcast(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank (a picklable value)."""
    if world_size() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


class _AllReduceSum(torch.autograd.Function):
    """Sum over processes; the gradient of each process's input is the sum of every process's
    gradient of the output (every process holds the same loss, so DDP's average restores it)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> torch.Tensor:
        g = g.clone()
        dist.all_reduce(g)
        return g


@dataclass(frozen=True)
class Shard:
    """This process's rows ``[lo, hi)`` of a global batch of ``total`` rows, split over ``world``."""

    lo: int
    hi: int
    total: int
    world: int = 1
    rank: int = 0

    @staticmethod
    def of(total: int, world: int | None = None, rank_: int | None = None) -> Shard:
        world = world_size() if world is None else world
        r = rank() if rank_ is None else rank_
        if total < world:
            raise RavlaError(
                f"a batch of {total} cannot be split over {world} processes; use batch_size >= "
                f"{world} or fewer processes",
                where="batch_size",
            )
        bounds = np.linspace(0, total, world + 1).round().astype(int)
        return Shard(int(bounds[r]), int(bounds[r + 1]), total, world, r)

    def take(self, x: Any) -> Any:
        """This process's rows of ``x`` (global batch first); ``x`` itself in one process."""
        return x if self.world == 1 else x[self.lo : self.hi]

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        """The sum of ``x`` over processes (gradients flow back); ``x`` itself in one process."""
        return x if self.world == 1 else _AllReduceSum.apply(x)

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """Every process's rows (hi − lo, ...) in rank order (total, ...); gradients flow back."""
        if self.world == 1:
            return x
        # each process places its rows in zeros of the global size: their sum is the gather
        pad = torch.cat([x.new_zeros((self.lo, *x.shape[1:])), x, x.new_zeros((self.total - self.hi, *x.shape[1:]))])
        return _AllReduceSum.apply(pad)

    def sub(self, total: int) -> Shard:
        """The same split for a batch of ``total`` rows (a step that keeps part of its batch)."""
        return Shard.of(total, self.world, self.rank)
