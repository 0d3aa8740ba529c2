"""The project's one adapter around faiss: nearest neighbours of global descriptors by inner product.

Descriptors are L2-normalised here, so inner product is cosine similarity and ranks like L2 distance.
Kinds: "flat" (exact), "ivf" (IVF-Flat: inverted lists of full vectors), "ivf-pq" (IVF with
product-quantised codes, its shortlist re-ranked exactly on the full vectors), "hnsw" (graph), and
"auto", the kind `auto_kind` picks for the database size from the measurements of
benchmarks/retrieval.py (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import faiss
import numpy as np

INDEX_KINDS = ("auto", "flat", "ivf", "ivf-pq", "hnsw")
# On descriptors shaped like a shipped head's (benchmarks/retrieval.py, docs/benchmarks.md) no
# approximate index kept 99 % of flat's recall@1 at 1M: IVF-PQ re-ranked came closest (98.5 % in
# 40 % of flat's time with 128 probes; 95.9 % in 26 % with 64), IVF-Flat reached 96.8 % in 77 %.
# So "auto" is exact search up to the largest size measured (1M: 11 ms per query on the quiet
# 2-core machine), and IVF-PQ re-ranked beyond it.
AUTO_FLAT_MAX = 1_000_000


def auto_kind(size: int) -> str:
    """The kind "auto" means for a database of `size` vectors."""
    return "flat" if size <= AUTO_FLAT_MAX else "ivf-pq"


def l2_normalise(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, D) float32 rows of unit length; all-zero rows stay zero."""
    descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
    norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
    return descriptors / np.maximum(norms, 1e-12)


class DescriptorIndex:
    """A faiss inner-product index over L2-normalised descriptors of dimension `dim`.

    kind:  one of INDEX_KINDS; the IVF kinds need `train` on a sample before `add`.
    size:  the number of database vectors it will hold: sizes the IVF lists and resolves "auto".
    ivf_probes: lists searched per query; refine_factor: ivf-pq re-ranks this many times k
    candidates exactly.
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
        ivf_probes: int = 64,
        refine_factor: int = 32,
    ):
        if kind not in INDEX_KINDS:
            raise ValueError(f"unknown index kind {kind!r}; choose one of {INDEX_KINDS}")
        self.dim = dim
        self.kind = auto_kind(size) if kind == "auto" else kind
        if self.kind == "flat":
            self.index = faiss.IndexFlatIP(dim)
        elif self.kind == "hnsw":
            self.index = faiss.IndexHNSWFlat(dim, hnsw_neighbours, faiss.METRIC_INNER_PRODUCT)
            self.index.hnsw.efConstruction = hnsw_ef_construction
            self.index.hnsw.efSearch = hnsw_ef_search
        else:
            self.quantizer = faiss.IndexFlatIP(dim)
            lists = ivf_list_count(size)
            if self.kind == "ivf":
                self.index = faiss.IndexIVFFlat(self.quantizer, dim, lists, faiss.METRIC_INNER_PRODUCT)
                self.ivf = self.index
            else:
                self.ivf = faiss.IndexIVFPQ(self.quantizer, dim, lists, pq_subquantizers(dim), 8,
                                            faiss.METRIC_INNER_PRODUCT)
                self.index = faiss.IndexRefineFlat(self.ivf)
                self.index.k_factor = refine_factor
            self.ivf.nprobe = min(ivf_probes, lists)

    @classmethod
    def load(cls, path: str | os.PathLike, kind: str) -> DescriptorIndex:
        """An index `save` wrote, with the search settings it was saved with."""
        self = cls.__new__(cls)
        self.index = faiss.read_index(str(path))
        self.dim, self.kind = int(self.index.d), kind
        if kind in ("ivf", "ivf-pq"):
            self.ivf = faiss.extract_index_ivf(self.index)
        return self

    def save(self, path: str | os.PathLike) -> Path:
        """Write the index to `path` atomically (a temporary file renamed over it)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        faiss.write_index(self.index, str(tmp))
        os.replace(tmp, path)
        return path

    @property
    def needs_training(self) -> bool:
        return not self.index.is_trained

    @property
    def training_size(self) -> int:
        """How many sample vectors `train` should get (faiss warns below 39 per list or PQ centroid)."""
        if self.kind not in ("ivf", "ivf-pq"):
            return 0
        return max(64 * self.ivf.nlist, 40 * 256 if self.kind == "ivf-pq" else 0)

    def train(self, sample: np.ndarray) -> None:
        """Fit the IVF coarse quantizer (and ivf-pq's codebooks) on `sample` (M, D); a no-op otherwise."""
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
    """About sqrt(N) inverted lists (1000 at 1M), with at least 64 training vectors per list."""
    return max(1, min(round(math.sqrt(max(size, 1))), size // 64))


def pq_subquantizers(dim: int) -> int:
    """Sub-vectors of about 8 dimensions (128 bytes a code for 1024-d), a divisor of dim; 16-d ones
    kept 84.7 % of flat's recall@1 at 100k where these kept 97.8 % (docs/benchmarks.md)."""
    return next(m for m in range(max(1, dim // 8), 0, -1) if dim % m == 0)
