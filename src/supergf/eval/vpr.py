"""Place-recognition evaluation (paper section 5): Recall@N of single-pass and two-stage retrieval.

A query counts as recalled at N when one of its first N retrieved database images is a positive
(within the format's distance threshold of the query, or in its ground-truth list); a query with no
positive is a miss, and recall.txt says how many there are.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from supergf.data.readers import FORMAT_ALIASES, VPRDataset, open_dataset
from supergf.errors import SupergfError
from supergf.io.h5 import list_entries
from supergf.features.extract import ExtractSettings
from supergf.io.images import write_image_list
from supergf.io.text import read_pairs
from supergf.matching.match import MatchSettings
from supergf.pipeline.config import RetrievalSettings, RunConfig

KS = (1, 5, 10, 20)
# readers whose database and query folders can be named (as --database / --queries)
FOLDER_OPTIONS = {
    "vpr-folder": ("database_folder", "queries_folder"),
    "nordland": ("database_folder", "query_folder"),
}
# eval-vpr's settings: the stage functions' own (the local features from the head's pass, nn-mutual
# re-ranking, which matches any frontend's features) and exact search, so that recall measures the
# descriptors alone
VPR_CONFIG = RunConfig(extract=ExtractSettings(), match=MatchSettings(), retrieval=RetrievalSettings(index="flat"))


class VPREvalError(SupergfError, ValueError):
    pass


def recall_at_k(
    ranked_db_indices: np.ndarray, positives: Sequence[np.ndarray], ks: Sequence[int] = KS
) -> dict[int, float]:
    """Recall@k in percent for each k.

    ranked_db_indices: (Q, K) int database indices per query, best first, -1 for no candidate.
    positives: Q arrays of the database indices that are correct for each query.
    A query without any positive is a miss at every k, as VPR-methods-evaluation counts it (it stays
    in the denominator); k larger than K counts the K candidates there are.
    """
    ranked = np.asarray(ranked_db_indices, dtype=np.int64).reshape(len(positives), -1)
    has_positive = np.array([len(p) > 0 for p in positives], dtype=bool)
    if not has_positive.any():
        raise ValueError("no query has a positive: recall is undefined")
    counts = np.array([len(p) for p in positives])
    # one code per (query, database index) pair, so a single isin tests every candidate at once
    width = int(max(ranked.max(initial=-1), max((int(np.max(p)) for p in positives if len(p)), default=0))) + 1
    positive_codes = np.repeat(np.arange(len(positives)), counts) * width + np.concatenate(
        [np.asarray(p, dtype=np.int64) for p in positives]
    )
    candidate_codes = np.arange(len(ranked))[:, None] * width + ranked
    hits = np.isin(candidate_codes, positive_codes) & (ranked >= 0)
    first_hit = np.where(hits.any(axis=1), hits.argmax(axis=1), np.iinfo(np.int64).max)
    return {int(k): float(100.0 * np.mean(first_hit < k)) for k in ks}


def conditions(dataset: VPRDataset) -> dict[str, np.ndarray]:
    """Query indices of each condition (the queries' `condition` flag, as a rendered town's carry),
    in the order they appear; {} when a query has none."""
    labels = [q.flags.get("condition") for q in dataset.queries]
    if None in labels:
        return {}
    labels = np.array(labels)
    return {c: np.flatnonzero(labels == c) for c in dict.fromkeys(labels)}


def recall_by_condition(dataset: VPRDataset, ranked: np.ndarray, positives: Sequence[np.ndarray],
                        ks: Sequence[int] = KS) -> dict[str, dict[int, float]]:
    """`recall_at_k` of each condition's queries (`conditions`); ranked (Q, K) as recall_at_k's."""
    return {c: recall_at_k(ranked[idx], [positives[i] for i in idx], ks) for c, idx in conditions(dataset).items()}


def ranked_indices(pairs: list[tuple[str, str]], query_names: list[str], db_names: list[str], width: int) -> np.ndarray:
    """(Q, width) database indices of each query's pairs in file order, -1 padded."""
    db_index = {name: i for i, name in enumerate(db_names)}
    rows: dict[str, list[int]] = {name: [] for name in query_names}
    for query, candidate in pairs:
        rows[query].append(db_index[candidate])
    ranked = np.full((len(query_names), width), -1, dtype=np.int64)
    for i, name in enumerate(query_names):
        found = rows[name][:width]
        ranked[i, : len(found)] = found
    return ranked


def load_dataset(
    *,
    dataset: str | os.PathLike | None = None,
    database: str | os.PathLike | None = None,
    queries: str | os.PathLike | None = None,
    format: str | None = None,
    reader_options: dict | None = None,
) -> VPRDataset:
    """A dataset from its root (`dataset`), or, for the folder formats, from its two image folders."""
    format = FORMAT_ALIASES.get(format, format)
    options = dict(reader_options or {})
    if dataset is not None:
        return open_dataset(dataset, format, **options)
    if database is None or queries is None:
        raise VPREvalError("give --dataset ROOT, or both --database DIR and --queries DIR")
    format = format or "vpr-folder"
    if format not in FOLDER_OPTIONS:
        raise VPREvalError(
            f"the {format} format is read from its root: pass --dataset ROOT instead of --database/--queries"
        )
    database, queries = Path(database).resolve(), Path(queries).resolve()
    root = Path(os.path.commonpath([database, queries]))
    if root in (database, queries):
        raise VPREvalError(f"{database} and {queries} must be two separate folders (neither inside the other)")
    database_key, queries_key = FOLDER_OPTIONS[format]
    options[database_key], options[queries_key] = str(database.relative_to(root)), str(queries.relative_to(root))
    return open_dataset(root, format, **options)


def evaluate_vpr(
    dataset: VPRDataset,
    out_dir: str | os.PathLike,
    config: RunConfig = VPR_CONFIG,
    *,
    positive_dist: float | None = None,
    rerank_top: int | None = None,
    ks: Sequence[int] = KS,
) -> Path:
    """Extract, retrieve (and, with `rerank_top`, match and re-rank), then write Recall@ks.

    config: the run's settings (`RunConfig`; default `VPR_CONFIG`): the `extract` section names
    the global preset (`global_preset`, `global_weights`: a .safetensors file for it, default its
    own trained weights) and the passes (by default the preset's resolution, the local features
    read in the head's pass; a preset with several scales adds a pass at each multiple of it, see
    `extract_features`), whose frontend is the preset's; `match` the re-ranking's matcher;
    `retrieval.index` the index kind. Each query's max(ks, rerank_top) nearest are retrieved.
    Writes into out_dir: features.h5, global.h5, pairs.txt (and matches-<matcher>.h5,
    reranked-<matcher>.txt), recall.txt (the table), recall.json, whose path is returned, and
    run.json (the settings). A rerun reuses finished work; one with other extract settings is
    refused, naming the keys.
    """
    from supergf.features.extract import extract_features
    from supergf.pipeline.run import Run
    from supergf.pipeline.steps import retrieve_pairs, two_stage

    if not config.extract.global_preset:
        raise VPREvalError("no global preset to evaluate: give --global PRESET (`supergf models` lists them)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    query_names, db_names = [q.name for q in dataset.queries], [d.name for d in dataset.database]
    if not query_names or not db_names:
        raise VPREvalError(f"{dataset.root}: {len(query_names)} queries and {len(db_names)} database images")
    positives = dataset.all_positives(dist=positive_dist)
    extract = config.extract.with_preset_frontend()
    depth = max(max(ks), rerank_top or 0)
    retrieval = config.retrieval.with_overrides(top_k=depth)
    features, global_path = out_dir / "features.h5", out_dir / "global.h5"
    run = Run.open(out_dir)
    run = run.recorded([extract, retrieval], {"features": features, run.global_of(features): global_path})
    seconds: dict[str, float] = {}

    start = time.perf_counter()
    extract_features(dataset.image_dir, features, extract, global_out=global_path,
                     image_list=write_image_list(out_dir / "images.txt", query_names + db_names))
    seconds["extract"] = time.perf_counter() - start

    # an image without a global descriptor (no keypoint for a sparse head, unreadable) is never
    # retrieved; as a query it counts as a miss
    described = set(list_entries(global_path))
    described_queries = [n for n in query_names if n in described]
    described_db = [n for n in db_names if n in described]
    start = time.perf_counter()
    pairs_path = retrieve_pairs(global_path, global_path, out_dir / "pairs.txt", query_names=described_queries,
                                db_names=described_db, top_k=depth, index=retrieval.index)
    seconds["retrieve"] = time.perf_counter() - start
    ranked = {"single-pass": ranked_indices(read_pairs(pairs_path), query_names, db_names, depth)}
    matcher = config.match.matcher
    if rerank_top:
        # each matcher has its own matches file, so a second matcher joins the folder's run
        run.recorded([config.match], {}, refuse_changes=False)
        start = time.perf_counter()
        reranked = read_pairs(two_stage(pairs_path, features, out_dir / f"matches-{matcher}.h5",
                                        out_dir / f"reranked-{matcher}.txt", top=rerank_top,
                                        match_settings=config.match))
        seconds["match+rerank"] = time.perf_counter() - start
        ranked["two-stage"] = ranked_indices(reranked, query_names, db_names, depth)
    results = {name: recall_at_k(rows, positives, ks) for name, rows in ranked.items()}
    info = {
        "preset": extract.global_preset,
        "global_weights": extract.global_weights,
        "matcher": matcher if rerank_top else None,
        "rerank_top": rerank_top,
        "positive_dist": positive_dist,
        "without_global_descriptor": {"queries": len(query_names) - len(described_queries),
                                      "database": len(db_names) - len(described_db)},
        "seconds": seconds,
    }
    if conditions(dataset):  # e.g. a rendered town's dusk and night queries
        info["by_condition"] = {name: {c: _keyed(recalls) for c, recalls in recall_by_condition(
            dataset, rows, positives, ks).items()} for name, rows in ranked.items()}
    return _write_results(out_dir, results, dataset=dataset, positives=positives, info=info)


def format_table(results: dict[str, dict[int, float]]) -> str:
    """A plain-text table: one row per method, one column per k."""
    ks = sorted({k for recalls in results.values() for k in recalls})
    header = f"{'retrieval':<12}" + "".join(f"{'R@' + str(k):>8}" for k in ks)
    rows = [f"{name:<12}" + "".join(f"{recalls[k]:>8.1f}" for k in ks) for name, recalls in results.items()]
    return "\n".join([header, *rows]) + "\n"


def _write_results(
    out_dir: Path, results: dict[str, dict[int, float]], *, dataset: VPRDataset, positives: list, info: dict
) -> Path:
    unreachable = sum(len(p) == 0 for p in positives)
    note = (f"{unreachable} of {len(positives)} queries have no positive database image: counted as misses\n"
            if unreachable else "")
    (out_dir / "recall.txt").write_text(format_table(results) + note)
    record = {
        "dataset": {
            "format": dataset.format,
            "root": str(dataset.root),
            "queries": len(dataset.queries),
            "database": len(dataset.database),
            "queries_with_positives": sum(len(p) > 0 for p in positives),
        },
        **info,
        "recall": {name: _keyed(recalls) for name, recalls in results.items()},
    }
    path = out_dir / "recall.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def _keyed(recalls: dict[int, float]) -> dict[str, float]:
    return {f"R@{k}": value for k, value in recalls.items()}
