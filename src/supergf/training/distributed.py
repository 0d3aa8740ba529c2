"""torchrun support: one process per rank over gloo; a no-op when run alone.

The trainer keeps its tensors on the CPU (it has no GPU path yet, docs/training.md), so the
backend is gloo on every host: nccl would refuse CPU tensors on a machine that has CUDA."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def init_from_env() -> tuple[int, int]:
    """(rank, world size), initialising the process group when torchrun started us."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="gloo")
    return dist.get_rank(), world


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def any_true(flag: bool, world: int) -> bool:
    """True on every rank when `flag` is true on any rank."""
    if world == 1:
        return flag
    value = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)


def gather_rows(local: torch.Tensor, indices: torch.Tensor, total: int, world: int) -> torch.Tensor:
    """Assemble a (total, D) tensor from each rank's rows `local` at `indices`."""
    if world == 1:
        out = torch.empty(total, local.shape[1], dtype=local.dtype)
        out[indices] = local
        return out
    out = torch.zeros(total, local.shape[1], dtype=local.dtype)
    out[indices] = local
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()
