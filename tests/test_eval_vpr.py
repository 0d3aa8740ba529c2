"""VPR evaluation: the Recall@N computation on its own, dataset loading, and the whole flow on real images."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from supergf.data.readers.base import Item, VPRDataset
from supergf.eval.vpr import (VPREvalError, conditions, format_table, load_dataset, ranked_indices, recall_at_k,
                             recall_by_condition)


def test_recall_at_k_counts_the_first_positive():
    ranked = np.array([[3, 1, 2], [0, 1, 2], [2, 0, 1], [1, 2, 0]])
    positives = [np.array([1]), np.array([0, 2]), np.array([1]), np.array([5])]
    recalls = recall_at_k(ranked, positives, ks=(1, 2, 3))
    # query 0 hits at rank 2, query 1 at rank 1, query 2 at rank 3, query 3 never
    assert recalls == {1: 25.0, 2: 50.0, 3: 75.0}


def test_recall_at_k_beyond_the_candidates_and_with_padding():
    ranked = np.array([[4, -1, -1], [-1, -1, -1]])
    positives = [np.array([0]), np.array([0])]
    assert recall_at_k(ranked, positives, ks=(1, 20)) == {1: 0.0, 20: 0.0}
    assert recall_at_k(np.array([[1, 0, -1]]), [np.array([0])], ks=(1, 2, 20)) == {1: 0.0, 2: 100.0, 20: 100.0}


def test_queries_without_positives_count_as_misses():
    """As VPR-methods-evaluation counts them: in the denominator, never recalled."""
    ranked = np.array([[0, 1], [0, 1], [1, 0]])
    positives = [np.array([0]), np.zeros(0, dtype=np.int64), np.array([0])]
    assert recall_at_k(ranked, positives, ks=(1, 2)) == pytest.approx({1: 100 / 3, 2: 200 / 3})
    with pytest.raises(ValueError, match="no query has a positive"):
        recall_at_k(ranked, [np.zeros(0, dtype=np.int64)] * 3, ks=(1,))


def test_ranked_indices_from_pairs():
    pairs = [("q1", "b"), ("q1", "a"), ("q0", "c")]
    ranked = ranked_indices(pairs, ["q0", "q1", "q2"], ["a", "b", "c"], width=2)
    assert ranked.tolist() == [[2, -1], [1, 0], [-1, -1]]


def _queries(*flags: dict) -> VPRDataset:
    return VPRDataset(root=Path("town"), format="synthetic", image_dir=Path("town/images"), database=[], ground_truth=None,
                      queries=[Item(name=f"q{i}", path=Path(f"q{i}.png"), flags=f) for i, f in enumerate(flags)])


def test_recall_by_condition_splits_the_queries_by_their_condition_flag():
    dataset = _queries({"condition": "dusk"}, {"condition": "night"}, {"condition": "dusk"}, {"condition": "night"})
    assert {c: idx.tolist() for c, idx in conditions(dataset).items()} == {"dusk": [0, 2], "night": [1, 3]}
    ranked = np.array([[0, 1], [1, 0], [1, 0], [1, 1]])
    positives = [np.array([0])] * 4
    # dusk: q0 at rank 1, q2 at rank 2; night: q1 at rank 2, q3 never
    assert recall_by_condition(dataset, ranked, positives, ks=(1, 2)) == {"dusk": {1: 50.0, 2: 100.0},
                                                                          "night": {1: 0.0, 2: 50.0}}


def test_queries_without_a_condition_have_no_split():
    assert conditions(_queries({"condition": "dusk"}, {})) == {}
    assert recall_by_condition(_queries({}, {}), np.array([[0], [0]]), [np.array([0])] * 2) == {}


def test_format_table():
    table = format_table({"single-pass": {1: 50.0, 5: 75.0}, "two-stage": {1: 62.5, 5: 75.0}})
    assert table.splitlines() == [
        "retrieval        R@1     R@5",
        "single-pass     50.0    75.0",
        "two-stage       62.5    75.0",
    ]


def vpr_folder_from_corridor(corridor_dir, root, count: int):
    """The first `count` corridor places as a VPR folder dataset, 1 m apart along the east axis."""
    for side, folder in (("ref", "database"), ("query", "queries")):
        (root / folder).mkdir(parents=True)
        for i in range(count):
            shutil.copy(corridor_dir / side / f"{i:07d}.jpg", root / folder / f"@{i:.1f}@0.0@{side}{i}@.jpg")
    return root / "database", root / "queries"


def test_load_dataset_from_two_folders(tmp_path, corridor_dir):
    database, queries = vpr_folder_from_corridor(corridor_dir, tmp_path / "set", 6)
    dataset = load_dataset(database=database, queries=queries)
    assert len(dataset.database) == len(dataset.queries) == 6
    positives = dataset.all_positives(dist=1.5)
    assert [len(p) for p in positives] == [2, 3, 3, 3, 3, 2]
    with pytest.raises(VPREvalError, match="--dataset"):
        load_dataset(database=database, queries=queries, format="msls")
    with pytest.raises(VPREvalError, match="separate"):
        load_dataset(database=database.parent, queries=queries)


def test_two_stage_evaluation_on_real_images(tmp_path, corridor_dir, capsys):
    """The whole flow through the command line: extract, retrieve, match, re-rank, recall."""
    from supergf.cli.main import main

    database, queries = vpr_folder_from_corridor(corridor_dir, tmp_path / "set", 16)
    status = main([
        "eval-vpr", "--database", str(database), "--queries", str(queries), "--global", "gem-xfeat",
        "--positive-dist", "2.5", "--rerank", "5", "--matcher", "nn-mutual", "--max-keypoints", "512",
        "--denoise-above", "0", "--out", str(tmp_path / "out"),
    ])
    assert status == 0
    with h5py.File(tmp_path / "out" / "features.h5", "r") as f:
        assert "denoise_above" not in f.attrs["supergf_producer"]  # the option reaches extract
    assert "two-stage" in capsys.readouterr().out
    out = tmp_path / "out" / "recall.json"
    record = json.loads(out.read_text())
    single, two = record["recall"]["single-pass"], record["recall"]["two-stage"]
    assert record["dataset"]["queries_with_positives"] == 16
    assert (tmp_path / "out" / "recall.txt").read_text().startswith("retrieval")
    assert 0 < single["R@1"] <= single["R@5"] <= single["R@10"] <= single["R@20"] <= 100
    # re-ranking only permutes each query's first 5 candidates, so recall from 5 on cannot change
    assert {k: two[k] for k in ("R@5", "R@10", "R@20")} == {k: single[k] for k in ("R@5", "R@10", "R@20")}
    assert two["R@1"] >= single["R@1"]



def test_eval_vpr_records_its_settings_and_refuses_a_resume_with_others(tmp_path, corridor_dir, capsys):
    """run.json beside recall.json; a rerun into the folder with other extract settings (here a
    `key=value` word) stops before any work, naming the key."""
    from supergf.cli.main import main
    from supergf.pipeline.run import Run

    database, queries = vpr_folder_from_corridor(corridor_dir, tmp_path / "set", 4)
    args = ["eval-vpr", "--database", str(database), "--queries", str(queries), "--global", "gem-xfeat",
            "--out", str(tmp_path / "out")]
    assert main([*args, "extract.max_keypoints=256"]) == 0
    recorded = Run.load(tmp_path / "out")
    assert recorded.config.extract.max_keypoints == 256 and recorded.config.extract.frontend == "xfeat"
    assert recorded.config.retrieval.top_k == 20 and recorded.config.retrieval.index == "flat"
    assert recorded.artifacts["features"] == "features.h5"
    capsys.readouterr()
    assert main([*args, "--max-keypoints", "512"]) == 2
    err = capsys.readouterr().err
    assert "extract.max_keypoints=256" in err and "this one has extract.max_keypoints=512" in err
    assert Run.load(tmp_path / "out").config.extract.max_keypoints == 256
    assert main([*args, "retrieval.top_k=5"]) == 2
    assert "retrieval.top_k is set by the evaluation" in capsys.readouterr().err


def test_eval_vpr_offers_every_dataset_reader():
    import argparse

    from supergf.cli import eval_vpr
    from supergf.data.readers import FORMAT_ALIASES, READERS

    parser = argparse.ArgumentParser()
    eval_vpr.add_arguments(parser)
    choices = next(a.choices for a in parser._actions if a.dest == "format")
    assert set(choices) == set(READERS) | set(FORMAT_ALIASES)
