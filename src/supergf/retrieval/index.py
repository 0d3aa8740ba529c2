"""The project's one adapter around faiss: nearest neighbours of global descriptors by inner product.

Descriptors are L2-normalised here, so inner product is cosine similarity and ranks like L2 distance.
Kinds: "flat" (exact: faiss's, or from BF16_FLAT_MIN vectors on a CPU with bf16 units a bf16 matmul
re-scored in fp32, `supergf.retrieval.bf16`), "pca" (exact search over a PCA projection, its
shortlist re-ranked exactly on the full vectors), "pca-ivf" (IVF over the PCA projection with
4-bit fast-scan codes, a shortlist of a few hundred re-ranked exactly), "ivf" (IVF-Flat: inverted
lists of full vectors), "ivf-pq" (IVF with product-quantised codes, its shortlist re-ranked
exactly), "hnsw" (graph), and "auto", the kind
`auto_kind` picks for the database size and the way queries arrive from the measurements of
benchmarks/retrieval.py (docs/benchmarks.md)."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np
import torch

from supergf.errors import SupergfError
from supergf.plugins import load_entry
from supergf.precision import has_bf16_units
from supergf.retrieval import INDEX_KINDS, PCA_IVF_PROBES, PCA_IVF_SHORTLIST
from supergf.retrieval.bf16 import Bf16FlatIndex

log = logging.getLogger(__name__)

# Below this share of the variance in its projection, "pca" starts to miss true nearest neighbours.
PCA_MIN_VARIANCE_KEPT = 0.8

# Measured on descriptors shaped like a shipped head's (benchmarks/retrieval.py, docs/benchmarks.md,
# 2026-12-25). flat answers exactly up to these sizes, "pca-ivf" above: a batch of queries up to
# 100k (there flat took 3.7 ms a query; at 1M "pca-ivf" kept 99.5 % of flat's first answers in 1.6 ms
# a query where the bf16 flat took 18.8 and "pca" 10.3), one query at a time up to 10k (at 20k
# "pca-ivf" kept every first answer in 9.8 ms a query where flat took 170 ms; at 1M 99.5 % in 3.5
# to 5.6 ms by the machine's load).
AUTO_FLAT_MAX = {"batch": 100_000, "single": 10_000}
# From this size, on a CPU with bf16 units, flat is the bf16 matmul: at 1M it took 0.37x faiss
# flat's time in a batch (86 against 231 ms on the loaded machine) and 0.76x for one query, at
# 100k a batch took as long as faiss flat's (17.2 against 16.4 ms).
BF16_FLAT_MIN = 1_000_000

ARRIVAL_WORDS = {"batch": "queries in a batch", "single": "one query at a time"}

# The kinds with inverted lists, and those searching a PCA projection.
IVF_KINDS = ("ivf", "ivf-pq", "pca-ivf")
PCA_KINDS = ("pca", "pca-ivf")

# Raised when a kind's faiss structure changes, so that an index saved before is rebuilt, not used.
KIND_LAYOUTS = {"pca-ivf": 2}  # 2: 4-bit fast-scan codes (1: 8-bit scalar codes)

# faiss trains 2**8 centroids per PQ sub-quantizer and fails on fewer training vectors.
PQ_MIN_TRAINING = 256


class SavedIndexError(SupergfError, RuntimeError):
    """A saved index that cannot be trusted: unreadable, failing its checksum, or of another database."""


def auto_kind(size: int, arrival: str = "batch") -> str:
    """The kind "auto" means for a database of `size` vectors searched by queries that come as
    `arrival`: "batch" (the retrieve stage) or "single" (`Localizer`, the service)."""
    if arrival not in AUTO_FLAT_MAX:
        raise ValueError(f"unknown query arrival {arrival!r}; choose one of {sorted(AUTO_FLAT_MAX)}")
    return "flat" if size <= AUTO_FLAT_MAX[arrival] else "pca-ivf"


def bf16_flat(size: int) -> bool:
    """Whether flat over `size` vectors is the bf16 matmul (`supergf.retrieval.bf16`)."""
    return size >= BF16_FLAT_MIN and has_bf16_units(torch.device("cpu"))


@dataclass(frozen=True)
class IndexSettings:
    """The build and search settings of the approximate kinds (each kind reads its own)."""

    hnsw_neighbours: int = 32
    hnsw_ef_construction: int = 80
    hnsw_ef_search: int = 128
    ivf_probes: int = 128
    refine_factor: int = 32
    pca_refine_factor: int = 8
    pca_ivf_probes: int = PCA_IVF_PROBES
    pca_ivf_shortlist: int = PCA_IVF_SHORTLIST

    def __post_init__(self) -> None:
        if self.pca_ivf_shortlist < 1:
            raise SupergfError(f"pca-ivf re-ranks at least 1 candidate, not {self.pca_ivf_shortlist}")
        if self.pca_ivf_probes < 1:
            raise SupergfError(f"pca-ivf searches at least 1 inverted list, not {self.pca_ivf_probes}; "
                               "fix retrieval.probes (--probes)")


DEFAULT_INDEX_SETTINGS = IndexSettings()


def auto_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """The index of kind `auto_kind(size)`."""
    return load_entry(INDEX_KINDS[auto_kind(size)])(dim, size, settings)


def flat_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index | Bf16FlatIndex:
    """Exact search: over a bf16 copy of the database (`supergf.retrieval.bf16`) from
    BF16_FLAT_MIN vectors on a CPU with bf16 units, faiss's fp32 IndexFlatIP otherwise."""
    if bf16_flat(size):
        return Bf16FlatIndex(dim, capacity=size)
    return faiss.IndexFlatIP(dim)


def pca_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """Exact L2 search over the `pca_dims(dim)` leading principal components, its shortlist of
    `pca_refine_factor` x k re-ranked exactly on the full vectors. For unit vectors L2 ranks like
    inner product; `DescriptorIndex.search` turns the distances back into similarities."""
    reduced = faiss.IndexPreTransform(faiss.PCAMatrix(dim, pca_dims(dim)), faiss.IndexFlatL2(pca_dims(dim)))
    index = faiss.IndexRefine(reduced, faiss.IndexFlatL2(dim))
    index.k_factor = settings.pca_refine_factor
    return index


def pca_ivf_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """IVF over the `pca_dims(dim)` leading principal components: `ivf_list_count(size)` inverted
    lists of 4-bit codes, one per dimension (a 16-level quantizer fitted to each, scanned by faiss's
    fast-scan SIMD table look-ups: 128 bytes a row for 1024-d descriptors), `pca_ivf_probes` lists
    searched by L2; the best `pca_ivf_shortlist` (at least k) re-ranked exactly on the full vectors
    (`DescriptorIndex.search`)."""
    reduced_dim, lists = pca_dims(dim), ivf_list_count(size)
    ivf = faiss.IndexIVFPQFastScan(faiss.IndexFlatL2(reduced_dim), reduced_dim, lists, reduced_dim, 4, faiss.METRIC_L2)
    return faiss.IndexRefine(faiss.IndexPreTransform(faiss.PCAMatrix(dim, reduced_dim), ivf), faiss.IndexFlatL2(dim))


def hnsw_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """An HNSW graph of `hnsw_neighbours` links per vector."""
    index = faiss.IndexHNSWFlat(dim, settings.hnsw_neighbours, faiss.METRIC_INNER_PRODUCT)
    index.hnsw.efConstruction = settings.hnsw_ef_construction
    index.hnsw.efSearch = settings.hnsw_ef_search
    return index


def ivf_flat_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """IVF-Flat: `ivf_list_count(size)` inverted lists of full vectors."""
    lists = ivf_list_count(size)
    index = faiss.IndexIVFFlat(faiss.IndexFlatIP(dim), dim, lists, faiss.METRIC_INNER_PRODUCT)
    index.nprobe = min(settings.ivf_probes, lists)
    return index


def ivf_pq_index(dim: int, size: int, settings: IndexSettings) -> faiss.Index:
    """IVF with 8-bit product-quantised codes (`pq_subquantizers(dim)` of them), its shortlist of
    `refine_factor` x k re-ranked exactly on the full vectors."""
    lists = ivf_list_count(size)
    ivf = faiss.IndexIVFPQ(faiss.IndexFlatIP(dim), dim, lists, pq_subquantizers(dim), 8, faiss.METRIC_INNER_PRODUCT)
    ivf.nprobe = min(settings.ivf_probes, lists)
    index = faiss.IndexRefineFlat(ivf)
    index.k_factor = settings.refine_factor
    return index


def l2_normalise(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, D) float32 rows of unit length; all-zero rows stay zero."""
    descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
    norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
    return descriptors / np.maximum(norms, 1e-12)


class DescriptorIndex:
    """A faiss inner-product index over L2-normalised descriptors of dimension `dim`.

    kind:  a key of supergf.retrieval.INDEX_KINDS; the IVF kinds need `train` on a sample before `add`.
    size:  the number of database vectors it will hold: sizes the IVF lists and resolves "auto".
    arrival: how queries will come for "auto": "batch" or "single" (`auto_kind`).
    settings: `IndexSettings`; ivf_probes are the lists searched per query (pca_ivf_probes those of
    pca-ivf, which re-ranks pca_ivf_shortlist candidates exactly), and ivf-pq re-ranks refine_factor
    times k candidates exactly.
    """

    def __init__(self, dim: int, *, kind: str = "flat", size: int = 0, settings: IndexSettings = IndexSettings(),
                 arrival: str = "batch"):
        if kind not in INDEX_KINDS:
            raise ValueError(f"unknown index kind {kind!r}; choose one of {sorted(INDEX_KINDS)}")
        self.dim = dim
        self.kind = auto_kind(size, arrival) if kind == "auto" else kind
        self._wrap(load_entry(INDEX_KINDS[self.kind])(dim, size, settings))
        self.use_search_settings(settings)

    @classmethod
    def load(cls, path: str | os.PathLike, kind: str, database: str) -> DescriptorIndex:
        """An index `save` wrote for `database`, with the search settings it was saved with; refuses
        (SavedIndexError) one whose bytes fail the checksum `save` recorded beside it, that was saved
        for another database, or that faiss cannot read."""
        path = Path(path)
        data = path.read_bytes()
        try:
            record = json.loads(_record_path(path).read_text())
        except (OSError, ValueError) as err:
            raise SavedIndexError(f"{path}: no readable checksum record ({err})") from err
        if record.get("sha256") != hashlib.sha256(data).hexdigest():
            raise SavedIndexError(f"{path}: fails its checksum, the file is damaged")
        if record.get("database") != database or record.get("kind") != kind:
            raise SavedIndexError(f"{path}: saved for another database or kind")
        if record.get("layout", 1) != KIND_LAYOUTS.get(kind, 1):
            raise SavedIndexError(f"{path}: an index {kind} of an older layout (supergf before its current codes)")
        self = cls.__new__(cls)
        self.kind = kind
        self.settings = DEFAULT_INDEX_SETTINGS
        try:
            self._wrap(faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8)))
        except RuntimeError as err:
            raise SavedIndexError(f"{path}: faiss cannot read it ({str(err).splitlines()[0]})") from err
        self.dim = int(self.index.d)
        return self

    def _wrap(self, index: faiss.Index) -> None:
        """Hold `index`, and its inverted lists as `ivf` (None for the kinds without)."""
        self.index = index
        self.ivf = faiss.extract_index_ivf(index) if self.kind in IVF_KINDS else None

    def use_search_settings(self, settings: IndexSettings) -> None:
        """Search pca-ivf's `pca_ivf_probes` lists and re-rank its `pca_ivf_shortlist` from now on (a
        saved index keeps the probes it was saved with until this is called)."""
        self.settings = settings
        if self.kind == "pca-ivf":
            self.ivf.nprobe = min(settings.pca_ivf_probes, self.ivf.nlist)

    def save(self, path: str | os.PathLike, database: str) -> Path:
        """Write the index to `path` and, beside it (`PATH.json`), the sha256 of its bytes and the
        identity of the `database` it indexes; each written to a temporary file and renamed."""
        path = Path(path)
        if self.kind == "flat":
            raise SupergfError(f"{path}: index flat has nothing to build and is not saved; rebuild it from the database")
        path.parent.mkdir(parents=True, exist_ok=True)
        data = faiss.serialize_index(self.index).tobytes()
        record = {"sha256": hashlib.sha256(data).hexdigest(), "database": database, "kind": self.kind,
                  "layout": KIND_LAYOUTS.get(self.kind, 1)}
        _write_atomic(path, data)
        _write_atomic(_record_path(path), json.dumps(record).encode())
        return path

    @property
    def needs_training(self) -> bool:
        return not self.index.is_trained

    @property
    def training_size(self) -> int:
        """How many sample vectors `train` should get (faiss warns below 39 per list or PQ centroid;
        the PCA's covariance is well estimated from 50 per dimension)."""
        pca = 50 * self.dim if self.kind in PCA_KINDS else 0
        if self.ivf is None:
            return pca
        return max(pca, 64 * self.ivf.nlist, 40 * 256 if self.kind == "ivf-pq" else 0)

    def train(self, sample: np.ndarray) -> None:
        """Fit the IVF coarse quantizer (and ivf-pq's codebooks) or the PCA on `sample` (M, D); a
        no-op for the other kinds."""
        if self.kind == "ivf-pq" and len(sample) < PQ_MIN_TRAINING:
            raise SupergfError(f"index ivf-pq trains {PQ_MIN_TRAINING} centroids per code and needs at least "
                               f"that many database images, not {len(sample)}; use --index flat (exact)")
        if self.needs_training:
            self.index.train(self._checked(sample))
            if self.kind in PCA_KINDS:
                self._check_variance_kept()

    def _check_variance_kept(self) -> None:
        reduced = faiss.downcast_index(self.index.base_index)
        pca = faiss.downcast_VectorTransform(reduced.chain.at(0))
        eigenvalues = faiss.vector_to_array(pca.eigenvalues)
        kept = float(eigenvalues[: pca.d_out].sum() / max(eigenvalues.sum(), 1e-12))
        if kept < PCA_MIN_VARIANCE_KEPT:
            log.warning("index %s: its %d of %d dimensions keep only %.0f %% of the descriptors' variance, so "
                        "some nearest neighbours will be missed; use --index flat (exact) for these descriptors",
                        self.kind, pca.d_out, self.dim, 100 * kept)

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
        params = self._search_parameters(k)
        with _one_faiss_thread() if len(queries) == 1 else nullcontext():
            if params is None:
                scores, ids = self.index.search(self._checked(queries), k)
            else:
                scores, ids = self.index.search(self._checked(queries), k, params=params)
        if self.index.metric_type == faiss.METRIC_L2:  # squared distances of unit vectors: 2 - 2 cos
            scores = np.where(ids >= 0, 1 - scores / 2, scores).astype(np.float32)
        return scores, ids

    def _search_parameters(self, k: int) -> faiss.SearchParameters | None:
        """pca-ivf's re-ranked shortlist: `pca_ivf_shortlist` candidates whatever k (a multiple of k
        would re-rank fewer for the Localizer's few neighbours), at least k."""
        if self.kind != "pca-ivf":
            return None
        return faiss.IndexRefineSearchParameters(k_factor=max(1.0, self.settings.pca_ivf_shortlist / k))

    def _checked(self, descriptors: np.ndarray) -> np.ndarray:
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptors must be (N, {self.dim}), got {descriptors.shape}")
        return l2_normalise(descriptors)


@contextmanager
def _one_faiss_thread() -> Iterator[None]:
    """faiss on one OpenMP thread (of the calling thread: libgomp keeps the setting per thread). One
    query gives a second thread little work, and on a loaded machine waiting for it to be scheduled
    made a search several times slower (docs/experiments.md, 2026-12-25)."""
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(threads)


def _record_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def ivf_list_count(size: int) -> int:
    """About sqrt(N) inverted lists (1000 at 1M), with at least 64 training vectors per list."""
    return max(1, min(round(math.sqrt(max(size, 1))), size // 64))


def pca_dims(dim: int) -> int:
    """A quarter of the dimensions (256 of 1024): on descriptors shaped like the shipped head's they
    hold 84 % of the variance, and an 8 k shortlist kept flat's first answer at 1M, where 4 k kept
    99.3 % (docs/benchmarks.md)."""
    return max(1, dim // 4)


def pq_subquantizers(dim: int) -> int:
    """Sub-vectors of about 8 dimensions (128 bytes a code for 1024-d), a divisor of dim; 16-d ones
    kept 84.7 % of flat's recall@1 at 100k where these kept 97.8 % (docs/benchmarks.md)."""
    return next(m for m in range(max(1, dim // 8), 0, -1) if dim % m == 0)
