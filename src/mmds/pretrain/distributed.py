"""Data parallelism through ``torchrun`` (``torch.distributed``; gloo on CPU, NCCL on CUDA).

Under ``torchrun --nproc-per-node N [--nnodes M ...] -m mmds.cli.app pretrain ...`` every process
trains a replica on its own batches (``batch_size / world`` each, so the global batch is the one
asked for): the same initial weights (broadcast from rank 0), gradients averaged by all-reduce
after every backward pass, identical optimiser steps, so replicas stay equal (checked at the end).
Queues of negatives get the keys of every rank (all-gather), as in MoCo. Rank 0 writes all
outputs; checkpoints hold every rank's RNG and data position. Without ``torchrun`` (no
``WORLD_SIZE``) everything is a no-op on one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def device(self, requested: torch.device) -> torch.device:
        if self.active and requested.type == "cuda":
            return torch.device("cuda", self.local_rank)
        return requested

    def broadcast_parameters(self, module: torch.nn.Module) -> None:
        if self.active:
            for t in list(module.parameters()) + list(module.buffers()):
                dist.broadcast(t.data, src=0)

    def average_gradients(self, params: list[torch.Tensor]) -> None:
        if not self.active:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if grads:
            flat = torch.cat([g.reshape(-1) for g in grads])
            dist.all_reduce(flat)
            flat /= self.world
            offset = 0
            for g in grads:
                g.copy_(flat[offset:offset + g.numel()].view_as(g))
                offset += g.numel()

    def all_finite(self, value: float) -> bool:
        ok = torch.tensor([1.0 if torch.isfinite(torch.tensor(value)) else 0.0])
        if self.active:
            dist.all_reduce(ok, op=dist.ReduceOp.MIN)
        return bool(ok.item() == 1.0)

    def gather_cat(self, x: torch.Tensor) -> torch.Tensor:
        if not self.active:
            return x
        parts = [torch.empty_like(x) for _ in range(self.world)]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts)

    def gather_objects(self, obj) -> list:
        if not self.active:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def in_sync(self, module: torch.nn.Module) -> bool:
        """True when every replica holds the same parameters."""
        if not self.active:
            return True
        s = torch.stack([p.detach().double().sum() for p in module.parameters()]).cpu()
        return all(torch.equal(s, o) for o in self.gather_objects(s))

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def close(self) -> None:
        if self.active and dist.is_initialized():
            dist.destroy_process_group()


def init_distributed(device: torch.device) -> Dist:
    """Join the process group that ``torchrun`` describes in the environment (if any)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    d = Dist(rank=int(os.environ["RANK"]), world=world, local_rank=int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(d.local_rank)
        dist.init_process_group(backend=backend)
    return d
