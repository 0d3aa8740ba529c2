"""The ViT encoder stack shared by both SuperGF variants (eq. 6) and its output MLP."""

from __future__ import annotations

import torch
from torch import nn

from supergf.precision import attention


class MultiHeadSelfAttention(nn.Module):
    def __init__(self, *, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be a multiple of heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, T, dim) -> (B, T, dim)."""
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, t, d))


class EncoderLayer(nn.Module):
    """One pre-norm ViT encoder layer: x + MSA(LN(x)), then + MLP(LN(.))."""

    def __init__(self, *, dim: int, heads: int, mlp_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attention = MultiHeadSelfAttention(dim=dim, heads=heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.GELU(), nn.Linear(mlp_dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attention(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class SkipEncoder(nn.Module):
    """`depth` encoder layers with the extra skip of eq. 6, then LayerNorm and the output MLP.

    T_n = T_{n-1} + Theta_n(T_{n-1}); T_out = MLP(LN(T_depth)). The skip sits around each whole
    layer, on top of the layer's own residuals, as the paper writes it.
    """

    def __init__(self, *, dim: int, depth: int, heads: int, mlp_dim: int, out_dim: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(dim=dim, heads=heads, mlp_dim=mlp_dim) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Sequential(nn.Linear(dim, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, T, dim) -> T_out (B, T, out_dim), in the dtype of the encoder's weights."""
        tokens = tokens.to(self.norm.weight.dtype)
        for layer in self.layers:
            tokens = tokens + layer(tokens)
        return self.head(self.norm(tokens))
