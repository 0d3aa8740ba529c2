"""The rerank stage: the paper's two-stage retrieval (section 4.1, "Experiment Settings for VPR").

For each query, the first `top` retrieved candidates are verified geometrically: a homography is
fitted by RANSAC to their local-feature matches, and they are re-ranked by the number of inliers
(ties keep the retrieval order). Candidates beyond `top` follow in their original order.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader
from supergf.io.hloc import has_keypoints, match_indices, read_keypoints, stored_pair
from supergf.io.text import read_pairs, write_pairs
from supergf.localization.colmap import estimate_homography


class RerankError(SupergfError, ValueError):
    pass


def rerank(
    pairs_path: str | os.PathLike,
    features_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    top: int = 100,
    features_db_path: str | os.PathLike | None = None,
    max_error_px: float = 4.0,
    progress: bool = True,
) -> Path:
    """Write the pairs of `pairs_path` re-ranked per query by homography inliers to `out_path`.

    pairs_path: retrieval pairs `query db`, best first per query (as `supergf retrieve` writes).
    features_path / features_db_path: hloc local features of the queries / database images.
    matches_path: hloc matches of (at least) each query's first `top` pairs.
    max_error_px: RANSAC inlier threshold, in pixels of the images the keypoints refer to.
    """
    if not 0 < max_error_px < float("inf") or top < 1:
        raise SupergfError(f"rerank needs a positive finite --max-error and --top of at least 1, got {max_error_px} "
                           f"and {top}; fix them")
    ranked = _group_by_query(read_pairs(pairs_path))
    db_features = features_db_path if features_db_path is not None else features_path
    with H5Reader(features_path) as queries, H5Reader(db_features) as database, H5Reader(matches_path) as matches:
        out: list[tuple[str, str]] = []
        for query, candidates in tqdm(ranked.items(), desc="rerank", unit="query", disable=not progress):
            head, tail = candidates[:top], candidates[top:]
            query_keypoints = _keypoints(queries, query)
            inliers = np.array(
                [homography_inliers(query, query_keypoints, c, database, matches, max_error_px) for c in head]
            )
            order = np.argsort(-inliers, kind="stable")
            out.extend((query, head[i]) for i in order)
            out.extend((query, c) for c in tail)
    return write_pairs(out_path, out)


def homography_inliers(
    query: str,
    query_keypoints: np.ndarray,
    candidate: str,
    database: H5Reader,
    matches: H5Reader,
    max_error_px: float,
) -> int:
    """Number of the pair's matches consistent with one homography (0 below 4 matches)."""
    points_query, points_candidate = matched_points(
        query, query_keypoints, candidate, _keypoints(database, candidate), matches
    )
    _, inlier_mask = estimate_homography(points_query, points_candidate, max_error_px=max_error_px)
    return int(inlier_mask.sum())


def matched_points(
    query: str, keypoints_query: np.ndarray, candidate: str, keypoints_candidate: np.ndarray, matches: H5Reader
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) query keypoints and (M, 2) candidate keypoints of the pair's matches.

    keypoints_query (Nq, 2), keypoints_candidate (Nc, 2): all keypoints of the two images.
    The match stage stores a pair once, in either order, so both keys are looked up.
    """
    found = stored_pair(matches, query, candidate)
    if found is None:
        raise RerankError(
            f"{matches.path}: no matches for pair ({query}, {candidate}); "
            "run `supergf match` on the same pairs file first"
        )
    key, swapped = found
    matches0 = matches.get(key, "matches0")
    first, second = (keypoints_candidate, keypoints_query) if swapped else (keypoints_query, keypoints_candidate)
    if len(matches0) != len(first):
        raise RerankError(
            f"{matches.path}: pair ({query}, {candidate}) has {len(matches0)} matches0 entries for {len(first)} "
            "keypoints; the matches were made from other features: rerun `supergf match`"
        )
    indices = match_indices(matches0)
    points_first, points_second = first[indices[:, 0]], second[indices[:, 1]]
    return (points_second, points_first) if swapped else (points_first, points_second)


def _keypoints(reader: H5Reader, name: str) -> np.ndarray:
    if not has_keypoints(reader, name):
        raise RerankError(f"{reader.path}: no local features for {name!r}; extract that image first")
    return read_keypoints(reader, name)


def _group_by_query(pairs: list[tuple[str, str]]) -> dict[str, list[str]]:
    """{query: candidates in file order}; queries in order of first appearance."""
    grouped: dict[str, list[str]] = defaultdict(list)
    for query, candidate in pairs:
        grouped[query].append(candidate)
    return dict(grouped)
