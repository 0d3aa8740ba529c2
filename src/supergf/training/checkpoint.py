"""Training checkpoints as safetensors: model weights, AdamW state, the mining cache, and the
resolved config and counters as JSON metadata. A resumed run continues bit for bit."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from supergf.errors import SupergfError
from supergf.training.config import TrainConfig

MODEL = "model."
OPTIM = "optim."
EXTRA = "extra."


class CheckpointError(SupergfError, RuntimeError):
    pass


@dataclass
class TrainState:
    """Counters that a resume needs besides tensors."""

    step: int = 0
    skipped_steps: int = 0  # non-finite losses, never applied


def save_checkpoint(
    path: Path,
    *,
    config: TrainConfig,
    state: TrainState,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    extra: dict[str, torch.Tensor],
) -> Path:
    """Write atomically (temporary file, then rename)."""
    tensors = {MODEL + k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    optim_state = optimizer.state_dict()
    for index, values in optim_state["state"].items():
        for key, value in values.items():
            tensors[f"{OPTIM}{index}.{key}"] = torch.as_tensor(value).cpu().contiguous()
    tensors.update({EXTRA + k: v.cpu().contiguous() for k, v in extra.items()})
    metadata = {
        "config": config.to_json(),
        "state": json.dumps(state.__dict__),
        "param_groups": json.dumps(optim_state["param_groups"]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> tuple[TrainState, dict[str, torch.Tensor]]:
    """Restore `model` and `optimizer` from `path`; returns the counters and the extra tensors."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:
        raise CheckpointError(f"{path} is not a readable checkpoint ({err}); delete it or resume from another") from err
    if "state" not in metadata:
        raise CheckpointError(f"{path} is a safetensors file but not a supergf training checkpoint")
    model.load_state_dict({k[len(MODEL):]: v for k, v in tensors.items() if k.startswith(MODEL)}, strict=True)
    per_param: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith(OPTIM):
            index, name = key[len(OPTIM):].split(".", 1)
            per_param.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": per_param, "param_groups": json.loads(metadata["param_groups"])})
    extra = {k[len(EXTRA):]: v for k, v in tensors.items() if k.startswith(EXTRA)}
    return TrainState(**json.loads(metadata["state"])), extra


# Keys a resumed run may change without changing what it computes.
RESUMABLE_CHANGES = {"out_dir", "cache_dir", "threads", "device"}


def check_resumable(path: Path, config: TrainConfig) -> None:
    """Refuse to resume `path` under a config that would compute something else."""
    with safe_open(str(path), framework="pt") as f:
        stored = json.loads((f.metadata() or {})["config"])
    current = json.loads(config.to_json())
    changed = sorted(k for k in set(stored) | set(current) if k not in RESUMABLE_CHANGES and stored.get(k) != current.get(k))
    if changed:
        raise CheckpointError(
            f"{path} was trained with other settings ({', '.join(f'{k}: {stored.get(k)!r} -> {current.get(k)!r}' for k in changed)}); "
            "resume with the same config, or start a new out_dir"
        )
