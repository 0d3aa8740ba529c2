"""The project's one adapter around faiss: nearest neighbours of global descriptors by inner product.

Descriptors are L2-normalised here, so inner product is cosine similarity and ranks like L2 distance.
"""

from __future__ import annotations

import math

import faiss
import numpy as np

INDEX_KINDS = ("flat", "hnsw", "ivf")


def l2_normalise(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, D) float32 rows of unit length; all-zero rows stay zero."""
    descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
    norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
    return descriptors / np.maximum(norms, 1e-12)


class DescriptorIndex:
    """A faiss inner-product index over L2-normalised descriptors of dimension `dim`.

    kind:  "flat" (exact), "hnsw" (graph, approximate, no training) or "ivf" (inverted lists,
           approximate; `train` it on a sample before `add`).
    size:  the number of database vectors it will hold, used to size the IVF lists.
    """

    def __init__(
        self,
        dim: int,
        *,
        kind: str = "flat",
        size: int = 0,
        hnsw_neighbours: int = 32,
        hnsw_ef_construction: int = 80,
        hnsw_ef_search: int = 128,
        ivf_probes: int = 16,
    ):
        if kind not in INDEX_KINDS:
            raise ValueError(f"unknown index kind {kind!r}; choose one of {INDEX_KINDS}")
        self.dim = dim
        self.kind = kind
        if kind == "flat":
            self.index = faiss.IndexFlatIP(dim)
        elif kind == "hnsw":
            self.index = faiss.IndexHNSWFlat(dim, hnsw_neighbours, faiss.METRIC_INNER_PRODUCT)
            self.index.hnsw.efConstruction = hnsw_ef_construction
            self.index.hnsw.efSearch = hnsw_ef_search
        else:
            self.quantizer = faiss.IndexFlatIP(dim)
            self.index = faiss.IndexIVFFlat(self.quantizer, dim, ivf_list_count(size), faiss.METRIC_INNER_PRODUCT)
            self.index.nprobe = min(ivf_probes, self.index.nlist)

    @property
    def needs_training(self) -> bool:
        return not self.index.is_trained

    @property
    def training_size(self) -> int:
        """How many sample vectors `train` should get (faiss warns below 39 per list)."""
        return 64 * self.index.nlist if self.kind == "ivf" else 0

    def train(self, sample: np.ndarray) -> None:
        """Fit the IVF coarse quantizer on `sample` (M, D); a no-op for flat and HNSW."""
        if self.needs_training:
            self.index.train(self._checked(sample))

    def add(self, descriptors: np.ndarray) -> None:
        """Append (M, D) database descriptors; their ids continue from the current size."""
        self.index.add(self._checked(descriptors))

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k most similar database vectors of each query (Q, D).

        Returns similarities (Q, k) float32, best first, and database ids (Q, k) int64, -1 where
        the index has fewer than k answers for a query.
        """
        if k <= 0 or len(queries) == 0:
            return np.zeros((len(queries), max(k, 0)), np.float32), np.full((len(queries), max(k, 0)), -1, np.int64)
        return self.index.search(self._checked(queries), k)

    def _checked(self, descriptors: np.ndarray) -> np.ndarray:
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptors must be (N, {self.dim}), got {descriptors.shape}")
        return l2_normalise(descriptors)


def ivf_list_count(size: int) -> int:
    """About 4 sqrt(N) inverted lists, with at least 64 training vectors per list."""
    return max(1, min(int(4 * math.sqrt(max(size, 1))), size // 64))
