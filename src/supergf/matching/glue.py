"""LightGlue's forward pass, rewritten for CPU inference over the weights of a kornia LightGlue module.

The network and its outputs are kornia's; the arithmetic is arranged to cost less:
- each image's own part (input projection, rotary encoding, the first layer's self-attention) is
  computed once by `prepare` and reused in every pair the image takes part in;
- the query and key channels of every self-attention are reordered so that each rotary pair
  (2i, 2i+1) becomes (i, i + d/2): q.k is unchanged and the rotation needs no interleaving copies;
- in fp32, attention runs torch's fused kernel on contiguous (1, H, N, d_head) tensors (a
  bidirectional softmax over one similarity matrix measured twice as slow on CPU: it materialises
  the matrix);
- in bf16 (`precision="bf16"`), the transformer's weights are converted once, when the net is
  built, and attention is explicit matmuls and a softmax: torch's fused kernel gains nothing in
  bf16 on CPU, the explicit form runs 2-3x faster than it (one similarity matrix for both
  directions of the cross-attention was no faster: the column softmax costs what the matmul
  saves). oneDNN builds a kernel for every new matrix shape (about 1 ms each), so in bf16 each
  image's rows are padded with zeros to a multiple of `BF16_ROWS` and the padded keys masked out
  of every softmax: the shapes repeat from pair to pair. The final assignment and the pruning's
  matchability run in fp32 on the fp32 weights: they decide the matches;
- the final assignment keeps the row and column maxima of the double softmax instead of building
  the whole (M+1, N+1) log-assignment matrix.
Adaptive depth (early stopping) and width (point pruning) follow kornia's rules and thresholds.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.feature import LightGlue as KorniaLightGlue

from supergf.precision import DTYPES, attention

BF16_ROWS = 64  # bf16 rows are padded to a multiple of this (fp32 rows never are)


@dataclass(frozen=True)
class GlueImage:
    """One image's keypoints after the network's per-image part, in the net's dtype; rows beyond
    `size` are padding (bf16)."""

    desc: torch.Tensor  # (N', d) descriptors after the first layer's self-attention, N' >= N
    cos: torch.Tensor  # (1, 1, N', d_head / 2) rotary encoding, shared by the heads
    sin: torch.Tensor
    size: int  # N, the keypoints


@dataclass(frozen=True)
class _SelfBlock:
    qkv: torch.nn.Linear  # rows: q, k (rotary-paired channel order), v
    out: torch.nn.Linear
    ffn: torch.nn.Sequential
    heads: int


class GlueNet:
    """The layers of a kornia LightGlue module, run by `prepare` and `match`: shared, not copied, in
    fp32; in bf16 a bf16 copy of the transformer (input projection, layers, token confidence)."""

    def __init__(self, model: KorniaLightGlue, precision: str = "fp32") -> None:
        conf = model.conf
        if conf.add_scale_ori or conf.add_laf:
            raise ValueError("GlueNet runs keypoint-only LightGlue models (no scale, orientation or LAF inputs)")
        self.model = model
        self.precision = precision
        self.dtype = DTYPES[precision]
        self.body = _transformer(model, self.dtype)
        self.rows = 1 if precision == "fp32" else BF16_ROWS
        self.heads = int(conf.num_heads)
        self.layers = len(model.transformers)
        self.depth_confidence = float(conf.depth_confidence)
        self.width_confidence = float(conf.width_confidence)
        self.filter_threshold = float(conf.filter_threshold)
        self.thresholds = [float(t) for t in model.confidence_thresholds]
        self.self_blocks = [_self_block(layer.self_attn, self.heads) for layer in self.body.transformers]

    @torch.inference_mode()
    def prepare(self, keypoints: torch.Tensor, descriptors: torch.Tensor, size: tuple[int, int]) -> GlueImage:
        """keypoints (N, 2) pixels inside the image of size (W, H), descriptors (N, D) float32."""
        w, h = size
        normalised = (keypoints - keypoints.new_tensor([w / 2, h / 2])) / (max(w, h) / 2)
        angles = self.model.posenc.Wr(normalised)  # (N, d_head / 2), one angle per rotary pair
        cos, sin = (self._pad(x.to(self.dtype), 0)[None, None] for x in (angles.cos(), angles.sin()))
        desc = self.body.input_proj(self._pad(descriptors.to(self.dtype), 0))
        n = len(descriptors)
        return GlueImage(self._self_attention(0, desc, cos, sin, n), cos, sin, n)

    @torch.inference_mode()
    def match(self, image0: GlueImage, image1: GlueImage) -> tuple[torch.Tensor, torch.Tensor]:
        """matches0 (N0,) int64 (-1 = unmatched) and matching_scores0 (N0,) float32, as kornia's."""
        n0, n1 = image0.size, image1.size
        desc0, desc1 = image0.desc, image1.desc
        if n0 == 0 or n1 == 0:
            return _unmatched(desc0[:n0])
        enc0, enc1 = (image0.cos, image0.sin), (image1.cos, image1.sin)
        index0, index1 = torch.arange(n0, device=desc0.device), torch.arange(n1, device=desc0.device)
        for i in range(self.layers):
            if i > 0:
                desc0 = self._self_attention(i, desc0, *enc0, len(index0))
                desc1 = self._self_attention(i, desc1, *enc1, len(index1))
            desc0, desc1 = self._cross_attention(i, desc0, desc1, len(index0), len(index1))
            if i == self.layers - 1:
                break
            token0 = token1 = None
            if self.depth_confidence > 0:
                token0, token1 = self._token_confidence(i, desc0, index0), self._token_confidence(i, desc1, index1)
                if self._confident(i, token0, token1, n0 + n1):
                    break
            if self.width_confidence > 0:
                desc0, enc0, index0 = self._prune(i, desc0, enc0, index0, token0)
                desc1, enc1, index1 = self._prune(i, desc1, enc1, index1, token1)
        return self._assign(i, desc0, desc1, index0, index1, n0)

    def _self_attention(self, i: int, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, n: int) -> torch.Tensor:
        """x (N', d) of which the first n rows are keypoints -> (N', d)."""
        block = self.self_blocks[i]
        rows, d = x.shape
        q, k, v = block.qkv(x).view(1, rows, 3, block.heads, d // block.heads).permute(2, 0, 3, 1, 4)
        context = attention(_rotate(q, cos, sin), _rotate(k, cos, sin), v.contiguous(), n)
        return x + block.ffn(torch.cat([x, block.out(_flat(context))], -1))

    def _cross_attention(self, i: int, x0: torch.Tensor, x1: torch.Tensor, n0: int, n1: int
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """x0 (N0', d), x1 (N1', d), of which the first n0 and n1 rows are keypoints -> the same shapes."""
        block = self.body.transformers[i].cross_attn
        qk0, qk1 = (self._heads(block.to_qk(x)) for x in (x0, x1))
        v0, v1 = (self._heads(block.to_v(x)) for x in (x0, x1))
        m0 = block.to_out(_flat(attention(qk0, qk1, v1, n1)))
        m1 = block.to_out(_flat(attention(qk1, qk0, v0, n0)))
        return x0 + block.ffn(torch.cat([x0, m0], -1)), x1 + block.ffn(torch.cat([x1, m1], -1))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(N, d) -> (1, H, N, d_head), contiguous: the layout of torch's fused CPU attention kernel."""
        return x.view(1, x.shape[0], self.heads, -1).transpose(1, 2).contiguous()

    def _pad(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        """x with zeros appended along `dim` to a multiple of the net's row count."""
        extra = -x.shape[dim] % self.rows
        return F.pad(x, [0, 0] * (x.dim() - 1 - dim) + [0, extra]) if extra else x

    def _token_confidence(self, i: int, desc: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return self.body.token_confidence[i].token(desc[: len(index)]).squeeze(-1)

    def _confident(self, i: int, token0: torch.Tensor, token1: torch.Tensor, points: int) -> bool:
        unconfident = (token0 < self.thresholds[i]).sum() + (token1 < self.thresholds[i]).sum()
        return 1.0 - float(unconfident) / points > self.depth_confidence

    def _prune(self, i, desc, enc, index, token):
        """Drop the points the layer finds unmatchable (kornia's rule: low confidence is never pruned)."""
        matchability = self.model.log_assignment[i].get_matchability(desc[: len(index)].float())
        keep = matchability > 1 - self.width_confidence
        if token is not None:
            keep |= token <= self.thresholds[i]
        kept = keep.nonzero().squeeze(-1)
        if len(kept) == len(index):
            return desc, enc, index
        return self._pad(desc[kept], 0), tuple(self._pad(x[:, :, kept], 2) for x in enc), index[kept]

    def _assign(self, i, desc0, desc1, index0, index1, n0) -> tuple[torch.Tensor, torch.Tensor]:
        matches0, scores0 = _unmatched(desc0.new_empty(n0, 0))
        if len(index0) == 0 or len(index1) == 0:  # pruning left one side without points
            return matches0, scores0
        desc0, desc1 = desc0[: len(index0)].float(), desc1[: len(index1)].float()
        head = self.model.log_assignment[i]
        scale = desc0.shape[-1] ** -0.25
        sim = (head.final_proj(desc0) * scale) @ (head.final_proj(desc1) * scale).T
        z0, z1 = head.matchability(desc0), head.matchability(desc1)
        scores = F.log_softmax(sim, 1) + F.log_softmax(sim, 0) + F.logsigmoid(z0) + F.logsigmoid(z1).T
        best0, best1 = scores.max(1), scores.max(0)
        mutual = best1.indices[best0.indices] == torch.arange(len(index0), device=desc0.device)
        score = torch.where(mutual, best0.values.exp(), 0.0)
        valid = mutual & (score > self.filter_threshold)
        matches0[index0] = torch.where(valid, index1[best0.indices], -1)
        scores0[index0] = score
        return matches0, scores0


def _self_block(block, heads: int) -> _SelfBlock:
    """kornia's self-attention block with its fused projection reordered to [q | k | v], each
    head-major, and q and k in rotary-paired order (even channels of each head, then odd)."""
    d = block.Wqkv.in_features
    head_dim = d // heads
    # kornia's output channel of (head h, channel j, role r) is h * 3 * head_dim + 3 * j + r
    paired = torch.cat([torch.arange(0, head_dim, 2), torch.arange(1, head_dim, 2)])
    rows = []
    for role, order in ((0, paired), (1, paired), (2, torch.arange(head_dim))):
        rows += [h * 3 * head_dim + 3 * order + role for h in range(heads)]
    rows = torch.cat(rows)
    qkv = torch.nn.Linear(d, 3 * d, dtype=block.Wqkv.weight.dtype)
    with torch.no_grad():
        qkv.weight.copy_(block.Wqkv.weight[rows])
        qkv.bias.copy_(block.Wqkv.bias[rows])
    return _SelfBlock(qkv.eval(), block.out_proj, block.ffn, heads)


def _transformer(model: KorniaLightGlue, dtype: torch.dtype) -> torch.nn.Module:
    """The modules of `model` that `prepare` and the layers run: the model itself in fp32, else a
    copy of them converted to `dtype` once."""
    if dtype == torch.float32:
        return model
    parts = {name: getattr(model, name) for name in ("input_proj", "transformers", "token_confidence")}
    return torch.nn.ModuleDict(copy.deepcopy(parts)).to(dtype).eval()


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotary encoding of x (1, H, N, d_head) in paired order: channel i turns with channel i + d_head/2."""
    x1, x2 = x.chunk(2, -1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1)


def _flat(x: torch.Tensor) -> torch.Tensor:
    """(1, H, N, d_head) -> (N, H * d_head)."""
    return x[0].transpose(0, 1).reshape(x.shape[2], x.shape[1] * x.shape[3])


def _unmatched(desc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """No match for any of the N points of desc (N, ...)."""
    n = desc.shape[0]
    return torch.full((n,), -1, dtype=torch.long, device=desc.device), torch.zeros(n, device=desc.device)
