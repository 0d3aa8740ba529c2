"""LightGlue's forward pass, rewritten for CPU inference over the weights of a kornia LightGlue module.

The network and its outputs are kornia's; the arithmetic is arranged to cost less:
- each image's own part (input projection, rotary encoding, the first layer's self-attention) is
  computed once by `prepare` and reused in every pair the image takes part in;
- pairs run in batches (`match_batch`; `match` is a batch of one): each side's rows of all the
  pairs packed one after the other, so that the projections, feed-forward networks and layer
  norms run once per layer over every pair (one op where there were as many as pairs: a pair's
  ops cost about 9 ms of dispatch at 64 keypoints), and attention pair by pair over its own rows
  (no padding to the longest pair);
- the query and key channels of every self-attention are reordered so that each rotary pair
  (2i, 2i+1) becomes (i, i + d/2): q.k is unchanged and the rotation needs no interleaving copies;
- in fp32, attention runs torch's fused kernel on contiguous (1, H, N, d_head) tensors (a
  bidirectional softmax over one similarity matrix measured twice as slow on CPU: it materialises
  the matrix);
- in bf16 (`precision="bf16"`), the transformer's weights are converted once, when the net is
  built, and attention is explicit matmuls and a softmax: torch's fused kernel gains nothing in
  bf16 on CPU, the explicit form runs 2-3x faster than it (one similarity matrix for both
  directions of the cross-attention was no faster; with one exponential for both, 3 % faster: the
  product with the transposed matrix costs most of what it saves). oneDNN builds a kernel for every new matrix shape
  (about 1 ms each), so in bf16 each image's rows are padded to a multiple of `BF16_ROWS` and the
  padded keys masked out: the shapes repeat from pair to pair. The mask and the scale are applied
  by the similarity's own matmul (`baddbmm`; a `masked_fill` over the matrix cost as much as the
  matmul). The residual stream between the blocks stays fp32 (each block's matmuls read a bf16
  copy), the final assignment and the pruning's matchability run in fp32 on the fp32 weights:
  they decide the matches;
- the final assignment keeps the row and column maxima of the double softmax instead of building
  the whole (M+1, N+1) log-assignment matrix.
Adaptive depth (early stopping) and width (point pruning) follow kornia's rules and thresholds,
pair by pair within a batch.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from kornia.feature import LightGlue as KorniaLightGlue

from supergf.precision import DTYPES

BF16_ROWS = 64  # bf16 rows are padded to a multiple of this (fp32 rows never are)


@dataclass(frozen=True)
class GlueImage:
    """One image's keypoints after the network's per-image part; rows beyond `size` are padding (bf16)."""

    desc: torch.Tensor  # (N', d) float32 descriptors after the first layer's self-attention, N' >= N
    cos: torch.Tensor  # (N', 1, d_head / 2) rotary encoding in the net's dtype, shared by the heads
    sin: torch.Tensor
    size: int  # N, the keypoints


@dataclass(frozen=True)
class _SelfBlock:
    qkv: torch.nn.Linear  # rows: q, k (rotary-paired channel order), v
    out: torch.nn.Linear
    ffn: torch.nn.Sequential
    heads: int


@dataclass(frozen=True)
class _Side:
    """One image of each pair of a batch, the pairs' rows packed one after the other: pair b's in
    rows bounds[b]:bounds[b + 1], its points first, then padding (bf16)."""

    desc: torch.Tensor  # (R, d) float32
    cos: torch.Tensor  # (R, 1, d_head / 2)
    sin: torch.Tensor
    bounds: list[int]  # B + 1 row offsets
    index: list[torch.Tensor]  # per pair: the image's keypoint index of each of its points

    def rows(self, b: int) -> slice:
        return slice(self.bounds[b], self.bounds[b + 1])

    def points(self, b: int) -> torch.Tensor:
        """(n_b, d) pair b's points' descriptors."""
        return self.desc[self.bounds[b] : self.bounds[b] + len(self.index[b])]

    def key_bias(self, b: int, dtype: torch.dtype) -> torch.Tensor | None:
        """(1, 1, N'_b) 0 at pair b's points, -inf at its padding; None without padding."""
        rows, keys = self.bounds[b + 1] - self.bounds[b], len(self.index[b])
        if keys == rows:
            return None
        return torch.zeros(1, 1, rows, dtype=dtype, device=self.desc.device).index_fill_(
            2, torch.arange(keys, rows, device=self.desc.device), -torch.inf)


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
        cos, sin = (self._pad(x.to(self.dtype))[:, None] for x in (angles.cos(), angles.sin()))
        desc = self.body.input_proj(self._pad(descriptors.to(self.dtype))).float()
        n = len(descriptors)
        side = _Side(desc, cos, sin, [0, len(desc)], [torch.arange(n, device=desc.device)])
        return GlueImage(self._self_attention(0, side).desc, cos, sin, n)

    @torch.inference_mode()
    def match(self, image0: GlueImage, image1: GlueImage) -> tuple[torch.Tensor, torch.Tensor]:
        """matches0 (N0,) int64 (-1 = unmatched) and matching_scores0 (N0,) float32, as kornia's."""
        return self.match_batch([(image0, image1)])[0]

    @torch.inference_mode()
    def match_batch(self, pairs: list[tuple[GlueImage, GlueImage]]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """`match` of each pair, the pairs through the layers together: the projections and
        feed-forward networks run once over every pair's rows, attention pair by pair. A pair
        leaves the batch where its own forward ends (early stopping, or pruning that empties a
        side: no match)."""
        results = [_unmatched(image0.size, image0.desc.device) for image0, _ in pairs]
        live = [b for b, (image0, image1) in enumerate(pairs) if image0.size and image1.size]
        if not live:
            return results
        side0, side1 = (_pack([pairs[b][k] for b in live]) for k in (0, 1))
        for i in range(self.layers):
            if i > 0:
                side0, side1 = self._self_attention(i, side0), self._self_attention(i, side1)
            side0, side1 = self._cross_attention(i, side0, side1)
            if i == self.layers - 1:
                break
            kept0, kept1, confident = self._adapt(i, side0, side1, [pairs[b][0].size + pairs[b][1].size for b in live])
            for row in confident:
                results[live[row]] = self._assign(i, side0, side1, row, pairs[live[row]][0].size)
            rows = [row for row in range(len(live)) if row not in confident and len(kept0[row]) and len(kept1[row])]
            if not rows:
                return results
            side0, side1 = self._take(side0, rows, kept0), self._take(side1, rows, kept1)
            live = [live[row] for row in rows]
        for row, b in enumerate(live):
            results[b] = self._assign(i, side0, side1, row, pairs[b][0].size)
        return results

    def _self_attention(self, i: int, side: _Side) -> _Side:
        block = self.self_blocks[i]
        x = side.desc.to(self.dtype)
        q, k, v = block.qkv(x).view(len(x), 3, block.heads, x.shape[1] // block.heads).unbind(1)  # (R, H, d_head)
        q, k = _rotate(q, side.cos, side.sin), _rotate(k, side.cos, side.sin)
        context = torch.cat([_attend(q[side.rows(b)], k[side.rows(b)], v[side.rows(b)], side.key_bias(b, self.dtype))
                             for b in range(len(side.index))])
        return replace(side, desc=side.desc + block.ffn(torch.cat([x, block.out(context)], -1)))

    def _cross_attention(self, i: int, side0: _Side, side1: _Side) -> tuple[_Side, _Side]:
        block = self.body.transformers[i].cross_attn
        x0, x1 = side0.desc.to(self.dtype), side1.desc.to(self.dtype)
        qk0, qk1 = (self._heads(block.to_qk(x)) for x in (x0, x1))
        v0, v1 = (self._heads(block.to_v(x)) for x in (x0, x1))
        pairs = range(len(side0.index))
        rows0, rows1 = [side0.rows(b) for b in pairs], [side1.rows(b) for b in pairs]
        m0 = torch.cat([_attend(qk0[r0], qk1[r1], v1[r1], side1.key_bias(b, self.dtype)) for b, r0, r1 in zip(pairs, rows0, rows1)])
        m1 = torch.cat([_attend(qk1[r1], qk0[r0], v0[r0], side0.key_bias(b, self.dtype)) for b, r0, r1 in zip(pairs, rows0, rows1)])
        m0, m1 = block.to_out(m0), block.to_out(m1)
        return (replace(side0, desc=side0.desc + block.ffn(torch.cat([x0, m0], -1))),
                replace(side1, desc=side1.desc + block.ffn(torch.cat([x1, m1], -1))))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(R, d) -> (R, H, d_head)."""
        return x.view(len(x), self.heads, x.shape[1] // self.heads)

    def _pad(self, x: torch.Tensor) -> torch.Tensor:
        """x with zero rows appended to a multiple of the net's row count."""
        extra = -x.shape[0] % self.rows
        return F.pad(x, [0, 0] * (x.dim() - 1) + [0, extra]) if extra else x

    def _adapt(self, i: int, side0: _Side, side1: _Side, points: list[int]):
        """After layer i: the points each pair of the batch keeps on each side (positions among its
        points; all without pruning) and the pairs (rows) confident enough to stop here (early
        stopping; `points` their keypoints)."""
        tokens0 = tokens1 = None
        confident = set()
        if self.depth_confidence > 0:
            tokens0, tokens1 = (self.body.token_confidence[i].token(side.desc.to(self.dtype)).squeeze(-1)
                                for side in (side0, side1))
            confident = {row for row in range(len(points)) if self._confident(
                i, tokens0[side0.rows(row)][: len(side0.index[row])], tokens1[side1.rows(row)][: len(side1.index[row])],
                points[row])}
        return self._prune(i, side0, tokens0), self._prune(i, side1, tokens1), confident

    def _confident(self, i: int, token0: torch.Tensor, token1: torch.Tensor, points: int) -> bool:
        unconfident = (token0 < self.thresholds[i]).sum() + (token1 < self.thresholds[i]).sum()
        return 1.0 - float(unconfident) / points > self.depth_confidence

    def _prune(self, i: int, side: _Side, tokens: torch.Tensor | None) -> list[torch.Tensor]:
        """The positions each pair keeps among its points: those the layer finds matchable (kornia's
        rule: low confidence is never pruned); all of them without pruning."""
        if self.width_confidence <= 0:
            return [torch.arange(len(index), device=side.desc.device) for index in side.index]
        keep = self.model.log_assignment[i].get_matchability(side.desc) > 1 - self.width_confidence
        if tokens is not None:
            keep |= tokens <= self.thresholds[i]
        return [keep[side.rows(b)][: len(index)].nonzero().squeeze(-1) for b, index in enumerate(side.index)]

    def _take(self, side: _Side, rows: list[int], kept: list[torch.Tensor]) -> _Side:
        """The pairs `rows` of `side`, each with the points `kept` (positions among its points),
        packed again; unchanged when that is all of them."""
        if len(rows) == len(side.index) and all(len(k) == len(index) for k, index in zip(kept, side.index)):
            return side
        # a pair's padding rows repeat its first row: finite, and masked out as keys
        starts = [side.bounds[row] for row in rows]
        gather = torch.cat([F.pad(start + kept[row], [0, -len(kept[row]) % self.rows], value=start)
                            for start, row in zip(starts, rows)])
        bounds = [0]
        for row in rows:
            bounds.append(bounds[-1] + len(kept[row]) + -len(kept[row]) % self.rows)
        return _Side(side.desc[gather], side.cos[gather], side.sin[gather], bounds,
                     [side.index[row][kept[row]] for row in rows])

    def _assign(self, i: int, side0: _Side, side1: _Side, row: int, n0: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The final assignment of pair `row` after layer i: matches0 and scores0 of its n0 keypoints."""
        index0, index1 = side0.index[row], side1.index[row]
        matches0, scores0 = _unmatched(n0, side0.desc.device)
        desc0, desc1 = side0.points(row), side1.points(row)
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


def _pack(images: list[GlueImage]) -> _Side:
    bounds = [0]
    for image in images:
        bounds.append(bounds[-1] + len(image.desc))
    device = images[0].desc.device
    return _Side(*(torch.cat([getattr(image, name) for image in images]) for name in ("desc", "cos", "sin")), bounds,
                 [torch.arange(image.size, device=device) for image in images])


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


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """softmax(q k^T / sqrt(d_head) + bias) v as (M, H * d_head) of one pair's q (M, H, d_head), k and v
    (N, H, d_head); bias (1, 1, N) -inf at the padded keys, None without padding: torch's fused kernel
    in fp32 (never padded), explicit matmuls in bf16 (where the fused kernel is no faster than in
    fp32), the scale and the padding's bias applied by the first matmul."""
    q, k, v = (x.transpose(0, 1).contiguous() for x in (q, k, v))  # (H, N, d_head)
    if q.dtype == torch.float32:
        context = F.scaled_dot_product_attention(q[None], k[None], v[None])[0]
    else:
        scale = q.shape[-1] ** -0.5
        sim = torch.baddbmm(bias if bias is not None else q.new_zeros(1, 1, 1), q, k.transpose(1, 2),
                            beta=0.0 if bias is None else 1.0, alpha=scale)
        context = torch.softmax(sim, -1) @ v
    return context.transpose(0, 1).reshape(q.shape[1], q.shape[0] * q.shape[2])


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotary encoding of x (N, H, d_head) in paired order: channel i turns with channel i + d_head/2."""
    x1, x2 = x.chunk(2, -1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1)


def _unmatched(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """No match for any of n points."""
    return torch.full((n,), -1, dtype=torch.long, device=device), torch.zeros(n, device=device)
