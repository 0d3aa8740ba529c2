"""The crash-safe HDF5 writer: resumable, never leaves a broken or half-written file."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from supergf.io.h5 import ArtifactError, H5Reader, H5Writer, list_entries, open_h5, read_entry


def entry(seed: int, n: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"keypoints": rng.random((n, 2), dtype=np.float32), "descriptors": rng.random((8, n), dtype=np.float32)}


def test_nested_names_round_trip(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out, flush_every=2) as writer:
        for i, name in enumerate(["db/a.jpg", "db/b.jpg", "q/sub/c.png", "top.jpg"]):
            writer.add(name, entry(i))
    assert sorted(list_entries(out)) == ["db/a.jpg", "db/b.jpg", "q/sub/c.png", "top.jpg"]
    np.testing.assert_array_equal(read_entry(out, "q/sub/c.png")["keypoints"], entry(2)["keypoints"])
    assert not (tmp_path / "f.h5.parts").exists()


def test_zero_keypoints_entry(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("empty.jpg", entry(0, n=0))
    with H5Reader(out) as reader:
        assert reader.get("empty.jpg", "keypoints").shape == (0, 2)


def test_resume_adds_only_new_names(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("a.jpg", entry(0))
    writer = H5Writer(out)
    assert writer.done == {"a.jpg"}
    writer.add("a.jpg", entry(99))  # already there: ignored
    writer.add("b.jpg", entry(1))
    writer.close()
    np.testing.assert_array_equal(read_entry(out, "a.jpg")["keypoints"], entry(0)["keypoints"])
    assert sorted(list_entries(out)) == ["a.jpg", "b.jpg"]


def test_finished_parts_survive_a_crash_and_count_as_done(tmp_path):
    out = tmp_path / "f.h5"
    writer = H5Writer(out, flush_every=1)
    writer.add("a.jpg", entry(0))
    writer.add("b.jpg", entry(1))
    del writer  # the process dies here: no close()
    (tmp_path / "f.h5.parts" / "000002.tmp").write_bytes(b"half a part")
    assert not out.exists()
    resumed = H5Writer(out)
    assert resumed.done == {"a.jpg", "b.jpg"}
    resumed.close()
    assert sorted(list_entries(out)) == ["a.jpg", "b.jpg"]


def test_crash_during_merge_keeps_the_previous_file(tmp_path, monkeypatch):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("a.jpg", entry(0))
    writer = H5Writer(out, flush_every=1)
    writer.add("b.jpg", entry(1))

    def die(*args):
        raise KeyboardInterrupt("killed while merging")

    monkeypatch.setattr(os, "replace", die)
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    monkeypatch.undo()
    assert list_entries(out) == ["a.jpg"]  # untouched and readable
    resumed = H5Writer(out)
    assert resumed.done == {"a.jpg", "b.jpg"}
    resumed.close()
    assert sorted(list_entries(out)) == ["a.jpg", "b.jpg"]


def test_corrupt_file_error_names_file_and_fix(tmp_path):
    bad = tmp_path / "features.h5"
    bad.write_bytes(b"this is not hdf5")
    with pytest.raises(ArtifactError, match=r"features\.h5.*delete it and rerun"):
        open_h5(bad)
    with pytest.raises(ArtifactError, match="no such file"):
        open_h5(tmp_path / "missing.h5")


def test_missing_entry_is_a_clear_error(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("a.jpg", entry(0))
    with H5Reader(out) as reader, pytest.raises(ArtifactError, match="no entry 'b.jpg'"):
        reader.get("b.jpg")


def test_hloc_layout_is_plain_hdf5(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("db/a.jpg", entry(0))
    with h5py.File(out, "r") as f:
        assert f["db"]["a.jpg"]["descriptors"].shape == (8, 5)


def test_resume_by_another_producer_is_refused_and_loses_nothing(tmp_path):
    out = tmp_path / "g.h5"
    with H5Writer(out, producer="head weights=sha256:aaa") as writer:
        writer.add("a.jpg", entry(0))
    with H5Writer(out, producer="head weights=sha256:aaa") as writer:  # the same producer resumes
        assert writer.done == {"a.jpg"}
        writer.add("b.jpg", entry(1))
    with pytest.raises(ArtifactError, match=r"g\.h5 holds entries made by head weights=sha256:aaa.*delete"):
        H5Writer(out, producer="head weights=sha256:bbb")
    assert sorted(list_entries(out)) == ["a.jpg", "b.jpg"]


def test_finished_parts_of_another_producer_are_refused(tmp_path):
    out = tmp_path / "g.h5"
    writer = H5Writer(out, flush_every=1, producer="old")
    writer.add("a.jpg", entry(0))  # flushed as a part, then the run dies before merging
    with pytest.raises(ArtifactError, match="made by old, not by new"):
        H5Writer(out, producer="new")


def test_a_file_without_a_recorded_producer_is_refused(tmp_path):
    out = tmp_path / "hloc.h5"
    with h5py.File(out, "w") as f:
        f.create_group("a.jpg").create_dataset("keypoints", data=np.zeros((1, 2)))
    with pytest.raises(ArtifactError, match="an unrecorded producer"):
        H5Writer(out, producer="new")
    assert H5Writer(out).done == {"a.jpg"}  # no producer given: not checked
