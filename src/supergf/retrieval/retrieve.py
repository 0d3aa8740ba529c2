"""The retrieve stage: global descriptors of queries and database -> hloc pairs file, best first.

Memory stays bounded for any database size: database descriptors stream into the faiss index in
chunks, and queries are searched a chunk at a time, so no (queries x database) matrix is built.
An approximate index is saved beside the database file (`DB.index/KIND-KEY.faiss`, KEY a hash of
the names and descriptor checksums) with the sha256 of its bytes and that key beside it
(`KIND-KEY.faiss.json`), and reloaded while those are unchanged; a saved index failing either
check, or one faiss cannot read, is rebuilt with a warning.
"""

from __future__ import annotations

import hashlib
import logging
import os
import random
from pathlib import Path
from typing import Iterator

import numpy as np

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader
from supergf.io.images import list_images
from supergf.io.text import write_pairs
from supergf.retrieval import PCA_IVF_PROBES
from supergf.retrieval.index import (ARRIVAL_WORDS, DEFAULT_INDEX_SETTINGS, PCA_KINDS, DescriptorIndex, IndexSettings,
                                     SavedIndexError, auto_kind, pca_dims)

log = logging.getLogger(__name__)

DESCRIPTOR_KEY = "global_descriptor"


class RetrievalError(SupergfError, ValueError):
    pass


def retrieve(
    query_path: str | os.PathLike,
    db_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    top_k: int = 20,
    index: str = "auto",
    query_list: str | os.PathLike | None = None,
    db_list: str | os.PathLike | None = None,
    chunk_size: int = 4096,
    probes: int = PCA_IVF_PROBES,
) -> Path:
    """Write the `top_k` most similar database images of each query to `out_path` (hloc pairs).

    query_path, db_path: global-descriptor HDF5 files (a group per image with `global_descriptor` (D,)).
    query_list, db_list: optional files naming the images to use, one per line (default: all).
    index: a key of supergf.retrieval.INDEX_KINDS; "auto" picks by the database size for a batch of queries.
    probes: the inverted lists index "pca-ivf" searches per query.
    When query_path and db_path are the same file, an image is never paired with itself.
    """
    check_top_k(top_k)
    settings = IndexSettings(pca_ivf_probes=probes)
    if chunk_size < 1:
        raise RetrievalError(f"--chunk-size must be at least 1, got {chunk_size}")
    with H5Reader(query_path) as queries, H5Reader(db_path) as database:
        query_names = _names(queries, query_list)
        db_names = _names(database, db_list)
        _check_dims(queries, query_names, database, db_names)
        _check_same_producer(queries, database)
        db_index = database_index(database, db_names, kind=index, arrival="batch", settings=settings,
                                  chunk_size=chunk_size)
        same_file = Path(query_path).resolve() == Path(db_path).resolve()
        db_position = {name: i for i, name in enumerate(db_names)} if same_file else {}
        pairs: list[tuple[str, str]] = []
        for start in range(0, len(query_names), chunk_size):
            chunk = query_names[start : start + chunk_size]
            self_ids = np.array([db_position.get(name, -1) for name in chunk], dtype=np.int64)
            ranked = search_excluding(db_index, _read(queries, chunk), top_k, self_ids)
            pairs.extend((q, db_names[i]) for q, row in zip(chunk, ranked) for i in row if i >= 0)
    if not pairs:
        raise RetrievalError(f"{db_path}: holds no image but the queries themselves; give a database of other images")
    return write_pairs(out_path, pairs)


def check_top_k(top_k: int) -> None:
    if not top_k >= 1:
        raise RetrievalError(f"top_k must be at least 1, got {top_k}; fix --top-k")


def search_excluding(index: DescriptorIndex, queries: np.ndarray, k: int, exclude: np.ndarray) -> np.ndarray:
    """Database ids (Q, k) of the k best matches of each query, best first, -1 past the end.

    exclude: (Q,) the id each query must not get (its own entry when querying a database with
    itself), -1 for none. k: at least 1 (`check_top_k`).
    """
    check_top_k(k)
    extra = int((exclude >= 0).any())
    _, ids = index.search(queries, min(k + extra, len(index)))
    valid = (ids >= 0) & (ids != exclude[:, None])
    # a stable sort moves the excluded and missing answers to the end and keeps the rank of the rest
    order = np.argsort(~valid, axis=1, kind="stable")
    ids = np.where(valid, ids, -1)
    ranked = np.take_along_axis(ids, order, axis=1)[:, :k]
    return np.pad(ranked, ((0, 0), (0, k - ranked.shape[1])), constant_values=-1)


def database_index(
    database: H5Reader, names: list[str], *, kind: str = "auto", arrival: str = "batch",
    settings: IndexSettings = DEFAULT_INDEX_SETTINGS, chunk_size: int = 4096
) -> DescriptorIndex:
    """`build_index`, or the saved index of these names and descriptors when there is one ("flat"
    has nothing to build and is not saved); logs which kind it picked and where it came from.
    arrival: how the queries will come, "batch" (the retrieve stage) or "single" (`Localizer`),
    for "auto" (`auto_kind`). settings: the index's (a saved one takes their search settings)."""
    picked = auto_kind(len(names), arrival) if kind == "auto" else kind
    how = f"index {picked}" + (f" (auto for {len(names)} database images, {ARRIVAL_WORDS[arrival]})"
                               if kind == "auto" else "")
    if picked == "flat":
        log.info("%s", how)
        return build_index(database, names, kind=picked, settings=settings, chunk_size=chunk_size)
    path = saved_index_path(database, names, picked)
    if path.exists():
        try:
            index = DescriptorIndex.load(path, picked, path.stem)
        except SavedIndexError as err:
            log.warning("%s; rebuilding it", err)
        else:
            index.use_search_settings(settings)
            log.info("%s, loaded from %s", how, path)
            return index
    index = build_index(database, names, kind=picked, settings=settings, chunk_size=chunk_size)
    for stale in path.parent.glob(f"{picked}-*.faiss*"):  # of descriptors since changed, or damaged
        stale.unlink()
    log.info("%s, built and saved to %s", how, index.save(path, path.stem))
    return index


def saved_index_path(database: H5Reader, names: list[str], kind: str) -> Path:
    """DB.index/KIND-KEY.faiss; KEY hashes the names and their descriptors' checksums (or bytes)."""
    digest = hashlib.sha256()
    for name in names:
        checksum = database.checksum(name, DESCRIPTOR_KEY)
        digest.update(name.encode() + b"\0" + (str(checksum).encode() if checksum is not None
                                               else database.get(name, DESCRIPTOR_KEY).tobytes()) + b"\0")
    return database.path.with_name(database.path.name + ".index") / f"{kind}-{digest.hexdigest()[:16]}.faiss"


def build_index(
    database: H5Reader, names: list[str], *, kind: str = "flat", settings: IndexSettings = DEFAULT_INDEX_SETTINGS,
    chunk_size: int = 4096
) -> DescriptorIndex:
    """A faiss index over the descriptors of `names`, streamed from `database` a chunk at a time."""
    dim = _dim(database, names[0])
    index = DescriptorIndex(dim, kind=kind, size=len(names), settings=settings)
    if index.kind in PCA_KINDS and len(names) <= pca_dims(dim):
        raise RetrievalError(
            f"{database.path}: index {index.kind} fits {pca_dims(dim)} principal directions and needs more database images "
            f"than that, not {len(names)}; use --index flat (exact), which is as fast at this size"
        )
    if index.needs_training:
        # a random sample: database files are often ordered by place, and the quantizer must cover them all
        sample = sorted(random.Random(0).sample(range(len(names)), min(index.training_size, len(names))))
        index.train(_read(database, [names[i] for i in sample]))
    for chunk in _chunks(names, chunk_size):
        index.add(_read(database, chunk))
    return index


def _names(reader: H5Reader, image_list: str | os.PathLike | None) -> list[str]:
    """The images to use, each with a global descriptor; refuses a file or list that gives none."""
    if image_list is None:
        names = [name for name in reader.names() if DESCRIPTOR_KEY in reader.keys(name)]
        if not names:
            raise RetrievalError(
                f"{reader.path}: no global descriptors (a local-features or empty file?); give the --global-out "
                "file of `supergf extract --global ...`"
            )
        return names
    names = list_images(".", image_list)
    if not names:
        raise RetrievalError(f"{image_list}: names no images; list one image name per line")
    missing = [name for name in names if DESCRIPTOR_KEY not in reader.keys(name)]
    if missing:
        raise RetrievalError(
            f"{reader.path}: no global descriptor for {len(missing)} image(s) of {image_list}, e.g. {missing[0]!r}; "
            "extract them, or fix the list"
        )
    return names


def _dim(reader: H5Reader, name: str) -> int:
    return int(reader.shape(name, DESCRIPTOR_KEY)[-1])


def _check_dims(queries: H5Reader, query_names: list[str], database: H5Reader, db_names: list[str]) -> None:
    dq, dd = _dim(queries, query_names[0]), _dim(database, db_names[0])
    if dq != dd:
        raise RetrievalError(
            f"global descriptors differ in size: {queries.path} has {dq}-d, {database.path} has {dd}-d; "
            "extract both with the same --global preset"
        )


def _check_same_producer(queries: H5Reader, database: H5Reader) -> None:
    """Descriptors are comparable only when one head made both files with the same passes."""
    if queries.producer != database.producer:
        raise RetrievalError(
            f"global descriptors made differently: {queries.path} by {queries.producer or 'an unrecorded producer'}, "
            f"{database.path} by {database.producer or 'an unrecorded producer'}; extract both with the same --global "
            "preset and settings"
        )


def _read(reader: H5Reader, names: list[str]) -> np.ndarray:
    """(len(names), D) float32 descriptors."""
    rows = [reader.get(name, DESCRIPTOR_KEY).reshape(-1) for name in names]
    if len({row.shape for row in rows}) > 1:
        raise RetrievalError(f"{reader.path}: global descriptors of different sizes; re-extract the file")
    return np.stack(rows).astype(np.float32)


def _chunks(names: list[str], size: int) -> Iterator[list[str]]:
    for start in range(0, len(names), size):
        yield names[start : start + size]
