"""io/hloc.py: the hloc features and matches layout in one place."""

from __future__ import annotations

import numpy as np

from supergf.io.h5 import H5Reader, H5Writer
from supergf.io.hloc import (
    descriptors_of,
    feature_group,
    has_keypoints,
    names_to_pair,
    read_keypoints,
    read_pair_matches,
)


def test_names_to_pair_is_hlocs():
    assert names_to_pair("db/a.jpg", "q/sub/b.jpg") == "db-a.jpg/q-sub-b.jpg"


def test_features_store_descriptors_transposed_and_read_back_as_rows(tmp_path, rng):
    descriptors = rng.normal(size=(5, 3)).astype(np.float32)
    group = feature_group(rng.uniform(0, 9, (5, 2)), descriptors, np.ones(5), (10, 8))
    assert group["descriptors"].shape == (3, 5) and group["image_size"].tolist() == [10, 8]
    with H5Writer(tmp_path / "f.h5") as writer:
        writer.add("a/x.jpg", group)
    with H5Reader(tmp_path / "f.h5") as features:
        assert np.array_equal(descriptors_of(features.get("a/x.jpg")), descriptors)
        assert read_keypoints(features, "a/x.jpg").dtype == np.float64
        assert has_keypoints(features, "a/x.jpg") and not has_keypoints(features, "b.jpg")


def test_a_pair_is_found_in_either_order(tmp_path):
    with H5Writer(tmp_path / "m.h5") as writer:
        writer.add(names_to_pair("a.jpg", "b.jpg"), {"matches0": np.array([2, -1, 0], np.int32)})
    with H5Reader(tmp_path / "m.h5") as matches:
        assert read_pair_matches(matches, "a.jpg", "b.jpg").tolist() == [[0, 2], [2, 0]]
        assert read_pair_matches(matches, "b.jpg", "a.jpg").tolist() == [[2, 0], [0, 2]]
        assert read_pair_matches(matches, "a.jpg", "c.jpg") is None
