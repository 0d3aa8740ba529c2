"""The arithmetic precision of the networks: "fp32", "bf16", or "auto" (bf16 where the hardware
has bf16 units: a CPU with AVX512-BF16 or AMX, or a GPU; fp32 elsewhere). bf16 runs everywhere;
without bf16 units it is only slower."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from supergf.errors import SupergfError

PRECISIONS = ("auto", "fp32", "bf16")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class PrecisionError(SupergfError, ValueError):
    pass


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise PrecisionError(f"unknown precision {precision!r}; choose one of {PRECISIONS} (--precision)")
    return precision


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """"fp32" or "bf16": `precision` itself, or for "auto" what `device` computes fastest."""
    if check_precision(precision) != "auto":
        return precision
    return "bf16" if has_bf16_units(torch.device(device)) else "fp32"


def has_bf16_units(device: torch.device) -> bool:
    """Whether `device` multiplies bf16 matrices in hardware (a CPU's AVX512-BF16 or AMX, or a GPU)."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    return torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, keys: int | None = None) -> torch.Tensor:
    """softmax(q k^T / sqrt(d_head)) v (..., M, d_head) of q (..., M, d_head), k and v (..., N, d_head),
    over the first `keys` keys (None: all; the others are padding): torch's fused kernel in fp32
    (never padded), explicit matmuls in bf16, where on CPU the fused kernel is no faster than in
    fp32 and the explicit form 2-3x faster than it. Under autocast (training) the fused kernel
    runs too: it keeps the similarities in fp32 up to the softmax, and the explicit form's bf16
    similarities moved a bf16 training run's losses by 0.1 from fp32's (tests/test_training.py)."""
    if q.dtype == torch.float32 or torch.is_autocast_enabled(q.device.type):
        return F.scaled_dot_product_attention(q, k, v)
    sim = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)
    if keys is not None:
        sim[..., keys:] = -torch.inf
    return torch.softmax(sim, -1) @ v
