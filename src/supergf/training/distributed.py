"""torchrun support: one process per rank, over nccl when the ranks train on CUDA devices and
gloo on CPUs; a no-op when run alone."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from supergf.training.config import ConfigError


def resolve_device(name: str) -> torch.device:
    """The device a rank trains on: "auto" is this rank's CUDA device when there is one, else the CPU.

    Under torchrun each rank takes the GPU of its LOCAL_RANK.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"device={name!r}, but this torch sees no CUDA device; train with device=cpu (or auto)")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))


def init_from_env(device: torch.device) -> tuple[int, int]:
    """(rank, world size), initialising the process group when torchrun started us."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), world


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def any_true(flag: bool, world: int, device: torch.device) -> bool:
    """True on every rank when `flag` is true on any rank."""
    if world == 1:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)


def gather_rows(local: torch.Tensor, indices: torch.Tensor, total: int, world: int) -> torch.Tensor:
    """Assemble a (total, D) tensor, on local's device, from each rank's rows `local` at `indices`."""
    out = torch.zeros(total, local.shape[1], dtype=local.dtype, device=local.device)
    out[indices.to(local.device)] = local
    if world > 1:
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()
