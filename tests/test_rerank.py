"""Two-stage retrieval: homography-inlier re-ranking of retrieved candidates."""

from __future__ import annotations

import numpy as np
import pytest

from supergf.io.h5 import H5Writer
from supergf.io.text import read_pairs, write_pairs
from supergf.matching.match import match_features
from supergf.localization.rerank import RerankError, rerank

HOMOGRAPHY = np.array([[0.9, -0.1, 30.0], [0.08, 0.95, -12.0], [1e-4, 5e-5, 1.0]])


def features(keypoints: np.ndarray, descriptors: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "keypoints": keypoints.astype(np.float32),
        "descriptors": descriptors.T.astype(np.float32),
        "scores": np.ones(len(keypoints), np.float32),
        "image_size": np.array([640, 480]),
    }


def warp(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    projected = np.c_[points, np.ones(len(points))] @ H.T
    return projected[:, :2] / projected[:, 2:]


@pytest.fixture
def scene(tmp_path, rng):
    """A query, its true match `db/true.jpg` (a homography warp sharing 150 descriptors) ranked 3rd by
    retrieval, and four unrelated database images whose descriptors are random."""
    count, dim = 300, 64
    query_points = rng.uniform([0, 0], [640, 480], size=(count, 2))
    query_desc = rng.normal(size=(count, dim))
    true_points = warp(query_points, HOMOGRAPHY) + rng.normal(scale=0.5, size=(count, 2))
    true_desc = np.where(np.arange(count)[:, None] < 150, query_desc, rng.normal(size=(count, dim)))
    images = {"q/query.jpg": features(query_points, query_desc), "db/true.jpg": features(true_points, true_desc)}
    for i in range(4):
        images[f"db/other{i}.jpg"] = features(rng.uniform([0, 0], [640, 480], (count, 2)), rng.normal(size=(count, dim)))
    with H5Writer(tmp_path / "features.h5") as writer:
        for name, datasets in images.items():
            writer.add(name, datasets)
    retrieved = ["db/other0.jpg", "db/other1.jpg", "db/true.jpg", "db/other2.jpg", "db/other3.jpg"]
    write_pairs(tmp_path / "pairs.txt", [("q/query.jpg", name) for name in retrieved])
    match_features(tmp_path / "pairs.txt", tmp_path / "features.h5", tmp_path / "matches.h5", progress=False)
    return tmp_path, retrieved


def run(root, top: int, pairs: str = "pairs.txt") -> list[str]:
    out = rerank(root / pairs, root / "features.h5", root / "matches.h5", root / "reranked.txt", top=top)
    return [candidate for _, candidate in read_pairs(out)]


def test_true_match_ranked_third_moves_to_first(scene):
    root, retrieved = scene
    reranked = run(root, top=100)
    assert reranked[0] == "db/true.jpg"
    assert sorted(reranked) == sorted(retrieved)


def test_candidates_beyond_top_keep_their_order(scene):
    root, retrieved = scene
    reranked = run(root, top=3)
    assert reranked[0] == "db/true.jpg"
    assert set(reranked[:3]) == set(retrieved[:3])
    assert reranked[3:] == retrieved[3:]


def test_top_one_changes_nothing(scene):
    root, retrieved = scene
    assert run(root, top=1) == retrieved


def test_ties_keep_retrieval_order(tmp_path, rng):
    """Images without keypoints have no inliers: all tie, so the retrieval order stays."""
    empty = features(np.zeros((0, 2)), np.zeros((0, 32)))
    names = [f"db/{i}.jpg" for i in range(4)]
    with H5Writer(tmp_path / "features.h5") as writer:
        for name in ["query.jpg", *names]:
            writer.add(name, empty)
    write_pairs(tmp_path / "pairs.txt", [("query.jpg", n) for n in names])
    match_features(tmp_path / "pairs.txt", tmp_path / "features.h5", tmp_path / "matches.h5", progress=False)
    assert run(tmp_path, top=100) == names


def test_pairs_matched_in_reverse_order_are_used(scene):
    root, retrieved = scene
    write_pairs(root / "reversed.txt", [(name, "q/query.jpg") for name in retrieved])
    match_features(root / "reversed.txt", root / "features.h5", root / "reversed.h5", progress=False)
    out = rerank(root / "pairs.txt", root / "features.h5", root / "reversed.h5", root / "r.txt", top=100)
    assert read_pairs(out)[0] == ("q/query.jpg", "db/true.jpg")


def test_missing_matches_name_the_file_and_the_fix(scene):
    root, _ = scene
    write_pairs(root / "more.txt", [("q/query.jpg", "db/true.jpg"), ("q/query.jpg", "q/query.jpg")])
    with pytest.raises(RerankError, match="matches.h5.*supergf match"):
        run(root, top=100, pairs="more.txt")


def test_cli_match_then_rerank(scene):
    from supergf.cli.main import main

    root, _ = scene
    common = ["--pairs", str(root / "pairs.txt"), "--features", str(root / "features.h5")]
    assert main(["match", *common, "--matcher", "nn-ratio", "--out", str(root / "cli.h5")]) == 0
    assert main(["rerank", *common, "--matches", str(root / "cli.h5"), "--top", "100", "--out", str(root / "cli.txt")]) == 0
    assert read_pairs(root / "cli.txt")[0] == ("q/query.jpg", "db/true.jpg")


@pytest.mark.parametrize("options", [{"max_error_px": -1.0}, {"max_error_px": float("nan")}, {"top": 0}])
def test_rerank_refuses_settings_that_cannot_be_right(scene, options):
    from supergf.errors import SupergfError

    root, _ = scene
    with pytest.raises(SupergfError, match="positive finite --max-error and --top of at least 1"):
        rerank(root / "pairs.txt", root / "features.h5", root / "matches.h5", root / "out.txt", **options)
