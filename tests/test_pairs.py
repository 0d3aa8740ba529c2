"""`supergf pairs`: hloc pairs files from poses, exhaustively, and from retrieval."""

from __future__ import annotations

import numpy as np
import pytest
from _localization_scene import look_at

from supergf.cli.main import main
from supergf.io.h5 import H5Writer
from supergf.io.text import read_pairs, write_poses


def _poses(tmp_path):
    target = np.array([0.0, 0.0, 10.0])
    poses = {f"c{i}.jpg": look_at(np.array([float(x), 0.0, 0.0]), target) for i, x in enumerate([0, 1, 3, 7])}
    poses["back.jpg"] = look_at(np.array([0.5, 0.0, 0.0]), np.array([0.5, 0.0, -10.0]))  # faces away
    return write_poses(tmp_path / "poses.txt", poses)


def test_pairs_from_poses_pair_neighbours_that_look_the_same_way(tmp_path, capsys):
    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--from-poses", str(_poses(tmp_path)), "--neighbours", "1", "--out", str(out)]) == 0
    assert read_pairs(out) == [("c0.jpg", "c1.jpg"), ("c1.jpg", "c2.jpg"), ("c2.jpg", "c3.jpg")]
    assert "3 pairs" in capsys.readouterr().out


def test_exhaustive_pairs_within_a_list_and_between_two(tmp_path):
    (tmp_path / "db.txt").write_text("a.jpg\nb.jpg\nc.jpg\n")
    (tmp_path / "q").mkdir()
    for name in ("x.png", "y.jpg"):
        (tmp_path / "q" / name).write_bytes(b"")
    within, between = tmp_path / "within.txt", tmp_path / "between.txt"
    assert main(["pairs", "--exhaustive", "--query", str(tmp_path / "db.txt"), "--out", str(within)]) == 0
    assert read_pairs(within) == [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("b.jpg", "c.jpg")]
    args = ["pairs", "--exhaustive", "--query", str(tmp_path / "q"), "--db", str(tmp_path / "db.txt"), "--out", str(between)]
    assert main(args) == 0
    assert len(read_pairs(between)) == 6 and read_pairs(between)[0] == ("x.png", "a.jpg")


def test_sequential_pairs_join_each_image_with_its_next_ones_by_name(tmp_path):
    (tmp_path / "route.txt").write_text("d.jpg\na.jpg\nc.jpg\nb.jpg\n")
    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--sequential", "2", "--query", str(tmp_path / "route.txt"), "--out", str(out)]) == 0
    assert read_pairs(out) == [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("b.jpg", "c.jpg"), ("b.jpg", "d.jpg"),
                               ("c.jpg", "d.jpg")]
    assert main(["pairs", "--sequential", "0", "--query", str(tmp_path / "route.txt"), "--out", str(out)]) == 2


def test_pairs_from_retrieval_ranks_the_database_for_listed_queries(tmp_path):
    descriptors = {"db/a.jpg": [1.0, 0.0], "db/b.jpg": [0.0, 1.0], "q/1.jpg": [0.1, 1.0], "q/2.jpg": [1.0, 0.2]}
    path = tmp_path / "global.h5"
    with H5Writer(path) as writer:
        for name, value in descriptors.items():
            vector = np.asarray(value, np.float32)
            writer.add(name, {"global_descriptor": vector / np.linalg.norm(vector)})
    (tmp_path / "q.txt").write_text("q/1.jpg\nq/2.jpg\n")
    (tmp_path / "db.txt").write_text("db/a.jpg\ndb/b.jpg\n")
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--from-retrieval", "--query", str(path), "--query-list", str(tmp_path / "q.txt"),
            "--db", str(path), "--db-list", str(tmp_path / "db.txt"), "--top-k", "1", "--out", str(out)]
    assert main(args) == 0
    assert read_pairs(out) == [("q/1.jpg", "db/b.jpg"), ("q/2.jpg", "db/a.jpg")]


def test_pairs_errors_are_one_line(tmp_path, capsys):
    assert main(["pairs", "--from-retrieval", "--out", str(tmp_path / "p.txt")]) == 2
    assert "--query is required" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pairs", "--exhaustive", "--from-poses", "x.txt", "--out", str(tmp_path / "p.txt")])
