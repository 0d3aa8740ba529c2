"""Retrieval at scale: faiss's fp32 flat (exact, the reference), the `flat` kind (exact; a bf16
matmul re-scored in fp32 where the CPU has bf16 units, `supergf.retrieval.bf16`), PCA-reduced
search re-ranked exactly, IVF over the PCA projection with 4-bit fast-scan codes re-ranked exactly
(`pca-ivf`), IVF-Flat, IVF-PQ re-ranked exactly, and HNSW on descriptors shaped like a shipped
head's; prints a table.

The database is the real database descriptors of the given global-descriptor files (`supergf
extract --global ...`; entries whose name contains "query" are the queries) plus generated ones up
to each size, drawn from a Gaussian mixture fitted to the real descriptors: PCA to --pca
dimensions, k-means into --components clusters, each a diagonal Gaussian there; outside them, each
remaining principal direction of the real descriptors with its own measured variance; then
L2-normalised. The queries are the real queries, so their nearest neighbours compete with a
million look-alikes. For each index: build time (training and adding), search time per query (all
queries as one batch, as the retrieve stage does, the median of --repeats batches; and --single queries one at a time, as
`Localizer` does), recall@1 against faiss flat's answer, and the growth of the process's resident memory. The fp32 and
bf16 matmul rates (2048^3) are printed at the start and the end: the machine may be shared.

Run: .venv/bin/python benchmarks/retrieval.py --real corridor_global.h5 town_global.h5 --sizes 100000
(with --cache DIR the generated rows are written there once and every build reads them back, so
the build times leave out generating them; with --saved DIR each index built and the reference's
answers are written there and a rerun reads them, timing only the searches.)
Without --real, the corridor of $SUPERGF_SHARED_DIR (default ../shared) is extracted first.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import os
import tempfile
import time
from pathlib import Path

import faiss
import h5py
import numpy as np
import torch

from matching import matmul_gflops
from supergf.retrieval.bf16 import Bf16FlatIndex
from supergf.retrieval.index import DescriptorIndex, IndexSettings, l2_normalise, pca_dims

CHUNK = 50_000


def corridor_descriptors(out_dir: str) -> list[str]:
    """Global descriptors of the shared corridor by supergf-sparse-xfeat, extracted into out_dir."""
    from supergf.features.extract import extract_features

    shared = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
    result = extract_features(shared / "data" / "corridor", Path(out_dir) / "feats.h5", frontend="xfeat",
                              global_preset="supergf-sparse-xfeat", global_out=Path(out_dir) / "global.h5",
                              progress=False)
    return [str(result.global_path)]


def read_real(paths: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(database, queries) descriptors of the files; an entry named *query* is a query."""
    db, queries = [], []
    for path in paths:
        with h5py.File(path) as f:
            def visit(name, obj):
                if isinstance(obj, h5py.Dataset) and name.endswith("/global_descriptor"):
                    (queries if "query" in name else db).append(obj[()].astype(np.float32))
            f.visititems(visit)
    return l2_normalise(np.stack(db)), l2_normalise(np.stack(queries))


class Mixture:
    """A diagonal Gaussian mixture in a PCA space of the real descriptors; outside it, Gaussian
    noise along the remaining principal directions with the real descriptors' variances."""

    def __init__(self, real: np.ndarray, dims: int, components: int, seed: int = 0):
        self.mean = real.mean(0)
        _, singular, vt = np.linalg.svd(real - self.mean, full_matrices=False)
        self.basis = vt[:dims]  # (p, D)
        self.residual_basis = vt[dims:]  # (r, D)
        self.residual_std = (singular[dims:] / np.sqrt(len(real))).astype(np.float32)  # (r,)
        z = (real - self.mean) @ self.basis.T
        kmeans = faiss.Kmeans(dims, components, niter=20, seed=seed, min_points_per_centroid=1)
        kmeans.train(np.ascontiguousarray(z, dtype=np.float32))
        labels = kmeans.index.search(np.ascontiguousarray(z, dtype=np.float32), 1)[1][:, 0]
        used = np.unique(labels)
        self.centres = np.stack([z[labels == c].mean(0) for c in used])
        self.spreads = np.stack([z[labels == c].std(0) if (labels == c).sum() > 1 else z.std(0) for c in used])
        self.weights = np.bincount(labels)[used] / len(labels)

    def sample(self, count: int, seed) -> np.ndarray:
        rng = np.random.default_rng(seed)
        comp = rng.choice(len(self.weights), count, p=self.weights)
        z = self.centres[comp] + self.spreads[comp] * rng.standard_normal((count, len(self.basis)), dtype=np.float32)
        residual = self.residual_std * rng.standard_normal((count, len(self.residual_std)), dtype=np.float32)
        return l2_normalise(self.mean + z @ self.basis + residual @ self.residual_basis)


def database_chunks(real_db: np.ndarray, mixture: Mixture, size: int):
    """The real database first, then generated rows up to `size`, CHUNK at a time, reproducibly."""
    yield real_db
    for start in range(len(real_db), size, CHUNK):
        yield mixture.sample(min(CHUNK, size - start), seed=[size, start])


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def timed_build(kind: str, size: int, chunks, saved: Path | None = None) -> tuple[DescriptorIndex, float, float]:
    """Build an index of `kind` for a database of `size` rows from `chunks`: seconds and memory. With
    `saved`, an index found there is loaded instead (its build time is NaN) and one built is saved."""
    gc.collect()
    before = rss_mb()
    if saved is not None and saved.exists():
        index = DescriptorIndex.load(saved, kind, saved.stem)
        return index, float("nan"), rss_mb() - before
    start = time.perf_counter()
    index = DescriptorIndex(chunks.dim, kind=kind, size=size)
    sample, stream = [], chunks.make()
    if index.needs_training:  # the real rows and the first generated chunks: an i.i.d. sample
        buffered = 0
        for chunk in stream:  # a database smaller than the training size is all sample
            sample.append(chunk)
            buffered += len(chunk)
            if buffered >= index.training_size:
                break
        index.train(np.concatenate(sample)[: index.training_size])
    for chunk in [*sample, *stream]:
        index.add(chunk)
    del sample
    gc.collect()
    seconds, memory = time.perf_counter() - start, rss_mb() - before
    if saved is not None:
        index.save(saved, saved.stem)
    return index, seconds, memory


def timed_search(index: DescriptorIndex, queries: np.ndarray, k: int, single: int,
                 repeats: int) -> tuple[np.ndarray, float, float]:
    """Ids of all queries searched as one batch, the median over `repeats` batches of the seconds
    per query, and the mean seconds of the first `single` queries searched one at a time."""
    index.search(queries[:8], k)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        _, ids = index.search(queries, k)
        times.append(time.perf_counter() - start)
    batched = float(np.median(times)) / len(queries)
    start = time.perf_counter()
    for query in queries[:single]:
        index.search(query[None], k)
    return ids, batched, (time.perf_counter() - start) / max(single, 1)


def machine_rates(when: str) -> str:
    return (f"matmul (2048^3) at {when}: fp32 {matmul_gflops():.0f} GFLOP/s, bf16 {matmul_gflops(dtype=torch.bfloat16):.0f}"
            f" GFLOP/s; load average {os.getloadavg()[0]:.1f}")


class Chunks:
    """The database rows of one size, CHUNK at a time; with a cache folder, generated once into
    `rows-SIZE-KEY.npy` there (KEY: the mixture's inputs) and read back by every build."""

    def __init__(self, real_db, mixture, size, cache: Path | None = None, key: str = ""):
        self.real_db, self.mixture, self.size, self.dim = real_db, mixture, size, real_db.shape[1]
        self.path = cache / f"rows-{size}-{key}.npy" if cache else None

    def make(self):
        if self.path is None:
            yield from database_chunks(self.real_db, self.mixture, self.size)
            return
        if not self.path.exists():
            self._write()
        rows = np.load(self.path, mmap_mode="r")
        for start in range(0, self.size, CHUNK):
            yield np.array(rows[start : start + CHUNK])

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp.npy")
        rows = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(self.size, self.dim))
        start = 0
        for chunk in database_chunks(self.real_db, self.mixture, self.size):
            rows[start : start + len(chunk)] = chunk
            start += len(chunk)
        rows.flush()
        os.replace(tmp, self.path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", nargs="+", help="global-descriptor HDF5 files (default: the shared corridor's)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000])
    kinds = ["flat", "pca", "pca-ivf", "ivf", "ivf-pq", "hnsw"]
    parser.add_argument("--kinds", nargs="+", default=kinds, choices=kinds,
                        help="indexes measured against faiss's fp32 flat, which always runs first as the reference")
    parser.add_argument("--top-k", type=int, default=20)
    parser.add_argument("--pca", type=int, default=64)
    parser.add_argument("--components", type=int, default=32)
    parser.add_argument("--ivf-probes", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--refine-factors", type=int, nargs="+", default=[4, 8], help="ivf-pq's shortlists")
    parser.add_argument("--pca-refine-factors", type=int, nargs="+", default=[2, 4, 8], help="pca's shortlists")
    parser.add_argument("--pca-ivf-probes", type=int, nargs="+", default=[128, 192, 256])
    parser.add_argument("--pca-ivf-shortlists", type=int, nargs="+", default=[160, 320, 640],
                        help="the candidates pca-ivf re-ranks exactly")
    parser.add_argument("--repeats", type=int, default=3, help="batched searches timed; the median is printed")
    parser.add_argument("--single", type=int, default=20, help="queries also searched one at a time")
    parser.add_argument("--hnsw-ef-search", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--cache", type=Path, help="folder for the generated rows, made once per size and reused "
                        "(1M x 1024 is 4 GB on disk); without it every build generates them again")
    parser.add_argument("--saved", type=Path, help="folder where each built index (but flat) and faiss flat's "
                        "answers are saved and read back by later runs, which then time only the searches "
                        "(build s: nan)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        real_db, queries = read_real(args.real or corridor_descriptors(tmp))
    mixture = Mixture(np.concatenate([real_db, queries]), args.pca, args.components)
    key = hashlib.sha256(real_db.tobytes() + queries.tobytes() + f"{args.pca} {args.components}".encode()).hexdigest()[:12]
    print(machine_rates("start"))
    print(f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads, dim {real_db.shape[1]}, "
          f"{len(queries)} real queries, {len(real_db)} real database rows, mixture of {len(mixture.weights)} "
          f"components in {args.pca}-d PCA, top-{args.top_k}")
    fake = mixture.sample(len(real_db), seed=1)
    print(f"median best cosine of a query: {np.median((queries @ real_db.T).max(1)):.3f} among the real database, "
          f"{np.median((queries @ fake.T).max(1)):.3f} among as many generated rows")
    header = (f"{'database':>10} {'index':<28} {'build s':>8} {'ms/query':>9} {'ms 1 query':>11} "
              f"{'recall@1 vs flat':>17} {'memory MB':>10}")
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        chunks = Chunks(real_db, mixture, size, args.cache, key)
        truth = reference_answers(chunks, queries, args, args.saved / f"answers-{size}-{key}-top{args.top_k}.npy"
                                  if args.saved else None)
        for kind in args.kinds:
            saved = args.saved / f"{kind}-{size}-{key}.faiss" if args.saved and kind != "flat" else None
            index, build, memory = timed_build(kind, size, chunks, saved)
            for label in sweep(index, args):
                found, batched, single = timed_search(index, queries, args.top_k, args.single, args.repeats)
                recall = np.mean(found[:, 0] == truth[:, 0])
                print(f"{size:>10} {label:<28} {build:>8.1f} {1e3 * batched:>9.2f} {1e3 * single:>11.2f} "
                      f"{100 * recall:>16.1f}% {memory:>10.0f}", flush=True)
            del index
    print(machine_rates("end"))


def reference_answers(chunks: Chunks, queries: np.ndarray, args, saved: Path | None) -> np.ndarray:
    """faiss fp32 flat's ids (Q, top_k), its row printed; with `saved`, answers found there are
    read instead (the row then says so) and answers found are written there."""
    if saved is not None and saved.exists():
        print(f"{chunks.size:>10} {'faiss flat fp32':<28} {'(answers read from --saved)':>47}", flush=True)
        return np.load(saved)
    flat, build, memory = timed_build("flat", 0, chunks)  # sized 0: faiss's fp32 flat on any CPU
    truth, batched, single = timed_search(flat, queries, args.top_k, args.single, args.repeats)
    print(f"{chunks.size:>10} {'faiss flat fp32':<28} {build:>8.1f} {1e3 * batched:>9.2f} {1e3 * single:>11.2f} "
          f"{'(reference)':>17} {memory:>10.0f}", flush=True)
    if saved is not None:
        saved.parent.mkdir(parents=True, exist_ok=True)
        np.save(saved, truth)
    return truth


def sweep(index: DescriptorIndex, args):
    """Set each search setting in turn; yields its label."""
    if index.kind == "flat":
        yield "flat (bf16 matmul, exact)" if isinstance(index.index, Bf16FlatIndex) else "flat (faiss)"
        return
    if index.kind == "pca":
        for factor in args.pca_refine_factors:
            index.index.k_factor = factor
            yield f"pca d={pca_dims(index.dim)} rerank x{factor}"
        return
    if index.kind == "pca-ivf":
        for probes in args.pca_ivf_probes:
            for shortlist in args.pca_ivf_shortlists:
                index.use_search_settings(IndexSettings(pca_ivf_probes=probes, pca_ivf_shortlist=shortlist))
                yield f"pca-ivf nprobe={probes} rerank {shortlist}"
        return
    if index.kind == "hnsw":
        for ef in args.hnsw_ef_search:
            index.index.hnsw.efSearch = ef
            yield f"hnsw M=32 efSearch={ef}"
        return
    for probes in args.ivf_probes:
        index.ivf.nprobe = probes
        if index.kind == "ivf":
            yield f"ivf nlist={index.ivf.nlist} nprobe={probes}"
            continue
        for factor in args.refine_factors:
            index.index.k_factor = factor
            yield f"ivf-pq nprobe={probes} rerank x{factor}"


if __name__ == "__main__":
    main()
