"""Exact inner-product search with one bf16 matmul per block of queries (bf16 units where the CPU
has them), its shortlist re-scored in fp32.

It stands in for faiss's IndexFlatIP behind `DescriptorIndex` (the same `add`, `search`, `ntotal`,
`d`, `is_trained`, `metric_type`). Each database row is stored as two bf16 rows, `high` (the row
rounded to bf16) and `low` (what that rounding lost, rounded again): the matmul reads only `high`,
half the bytes of an fp32 scan, and the re-scoring reads `high + low`, the row to about 2**-16 of
its largest value, as exact as fp32's own products. The matmul's scores are within SCORE_ERROR of
the re-scored ones (the query and the row rounded to bf16, the sum kept in fp32, the score rounded
to bf16), so when the k-th re-scored similarity beats the shortlist's last matmul score by more
than that, no row outside the shortlist can be among the k best; where it does not, the shortlist
doubles until it does.
"""

from __future__ import annotations

import faiss
import numpy as np
import torch

# Each block of queries makes a (block, N) bf16 score matrix of at most this many bytes.
SCORE_BLOCK_BYTES = 256 * 2**20

# Bound on |matmul score - re-scored score| for unit rows: rounding to bf16 (8 significant bits)
# moves each value by at most 2**-8 of itself, so the rounded query, the dropped `low` and the
# rounded score each move a similarity of at most 1 by at most 2**-8.
SCORE_ERROR = 3 * 2**-8


def shortlist(k: int, size: int) -> int:
    """The matmul's answers re-scored in fp32 first for a top k: 4 k, at least 64, at most the database."""
    return min(size, max(4 * k, 64))


class Bf16FlatIndex:
    """A growing database of unit rows of dimension `dim`, searched exactly by inner product."""

    metric_type = faiss.METRIC_INNER_PRODUCT
    is_trained = True

    def __init__(self, dim: int, capacity: int = 0) -> None:
        self.d = dim
        self.ntotal = 0
        self._high = torch.empty((capacity, dim), dtype=torch.bfloat16)
        self._low = torch.empty((capacity, dim), dtype=torch.bfloat16)

    def add(self, descriptors: np.ndarray) -> None:
        end = self.ntotal + len(descriptors)
        if end > len(self._high):  # grow by doubling: appending chunks stays linear in the total
            capacity = max(end, 2 * len(self._high))
            self._high, self._low = (_grown(rows, self.ntotal, capacity) for rows in (self._high, self._low))
        rows = torch.from_numpy(descriptors)
        high = rows.bfloat16()
        self._high[self.ntotal : end] = high
        self._low[self.ntotal : end] = rows - high.float()
        self.ntotal = end

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Similarities (Q, k) float32, best first, and ids (Q, k) int64, -1 past the database."""
        scores = np.full((len(queries), k), -np.inf, np.float32)
        ids = np.full((len(queries), k), -1, np.int64)
        found = min(k, self.ntotal)
        if found == 0:
            return scores, ids
        block = max(1, SCORE_BLOCK_BYTES // (2 * self.ntotal))
        for start in range(0, len(queries), block):
            q = torch.from_numpy(queries[start : start + block])
            best_scores, best_ids = self._search_block(q, found)
            scores[start : start + len(q), :found] = best_scores.numpy()
            ids[start : start + len(q), :found] = best_ids.numpy()
        return scores, ids

    def _search_block(self, q: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        rough = q.bfloat16() @ self._high[: self.ntotal].T  # (B, N)
        size = shortlist(k, self.ntotal)
        while True:
            candidates = rough.topk(size, dim=1)  # (B, S), sorted
            rows = self._high[candidates.indices].float() + self._low[candidates.indices].float()  # (B, S, D)
            best = torch.einsum("bsd,bd->bs", rows, q).topk(k, dim=1)
            if size == self.ntotal or bool((best.values[:, -1] > candidates.values[:, -1].float() + SCORE_ERROR).all()):
                return best.values, candidates.indices.gather(1, best.indices)
            size = min(self.ntotal, 2 * size)


def _grown(rows: torch.Tensor, used: int, capacity: int) -> torch.Tensor:
    grown = torch.empty((capacity, rows.shape[1]), dtype=rows.dtype)
    grown[:used] = rows[:used]
    return grown
