"""Retrieval speed: faiss flat (exact) vs HNSW on random 1024-d float32 descriptors; prints a table.

For each database size: build time, search time per query (queries searched as one batch, as the
retrieve stage does) and HNSW's recall@1 against the exact answer. The database is generated a
chunk at a time and streamed into each index, so the raw array never exists beside the index.
Queries are database vectors plus noise (cosine ~0.7 to their source), so each has a clear
nearest neighbour; the loss is measured against flat's answer, not against the source vector.

Run: .venv/bin/python benchmarks/retrieval.py [--sizes 100000 1000000] [--queries 200]
"""

from __future__ import annotations

import argparse
import time

import faiss
import numpy as np

from supergf.retrieval.index import DescriptorIndex

CHUNK = 50_000


def database_chunks(size: int, dim: int, seed: int):
    """The database, CHUNK rows at a time, each chunk reproducible from (seed, chunk index)."""
    for start in range(0, size, CHUNK):
        rows = min(CHUNK, size - start)
        yield np.random.default_rng([seed, start]).standard_normal((rows, dim), dtype=np.float32)


def make_queries(size: int, dim: int, count: int, seed: int, noise: float) -> np.ndarray:
    """`count` database rows, each plus Gaussian noise of `noise` times its norm."""
    rng = np.random.default_rng(seed + 1)
    picks = np.sort(rng.choice(size, count, replace=False))
    rows = []
    for start, chunk in zip(range(0, size, CHUNK), database_chunks(size, dim, seed)):
        inside = picks[(picks >= start) & (picks < start + len(chunk))] - start
        rows.append(chunk[inside])
    source = np.concatenate(rows)
    return source + noise * rng.standard_normal(source.shape, dtype=np.float32)


def timed_build(kind: str, size: int, dim: int, seed: int, **options) -> tuple[DescriptorIndex, float]:
    index = DescriptorIndex(dim, kind=kind, size=size, **options)
    start = time.perf_counter()
    for chunk in database_chunks(size, dim, seed):
        index.add(chunk)
    return index, time.perf_counter() - start


def timed_search(index: DescriptorIndex, queries: np.ndarray, k: int) -> tuple[np.ndarray, float]:
    start = time.perf_counter()
    _, ids = index.search(queries, k)
    return ids, (time.perf_counter() - start) / len(queries)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--dim", type=int, default=1024)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--top-k", type=int, default=20)
    # defaults: the adapter's, so the table shows what `supergf retrieve --index hnsw` does
    parser.add_argument("--hnsw-neighbours", type=int, default=32)
    parser.add_argument("--hnsw-ef-construction", type=int, default=80)
    parser.add_argument("--hnsw-ef-search", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--noise", type=float, default=1.0)
    args = parser.parse_args()

    print(f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads, dim {args.dim}, "
          f"{args.queries} queries, top-{args.top_k}, HNSW M={args.hnsw_neighbours} "
          f"efConstruction={args.hnsw_ef_construction}")
    header = f"{'database':>10} {'index':<18} {'build s':>9} {'ms/query':>9} {'recall@1 vs flat':>17}"
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        queries = make_queries(size, args.dim, args.queries, seed=size, noise=args.noise)
        flat, build = timed_build("flat", size, args.dim, seed=size)
        truth, per_query = timed_search(flat, queries, args.top_k)
        print(f"{size:>10} {'flat':<18} {build:>9.1f} {1e3 * per_query:>9.2f} {'(exact)':>17}", flush=True)
        del flat
        hnsw, build = timed_build(
            "hnsw", size, args.dim, seed=size,
            hnsw_neighbours=args.hnsw_neighbours, hnsw_ef_construction=args.hnsw_ef_construction,
        )
        for ef in args.hnsw_ef_search:
            hnsw.index.hnsw.efSearch = ef
            found, per_query = timed_search(hnsw, queries, args.top_k)
            recall = np.mean(found[:, 0] == truth[:, 0])
            print(f"{size:>10} {'hnsw efSearch=' + str(ef):<18} {build:>9.1f} {1e3 * per_query:>9.2f} "
                  f"{100 * recall:>16.1f}%", flush=True)
        del hnsw


if __name__ == "__main__":
    main()
