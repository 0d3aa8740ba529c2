"""The crash-safe HDF5 writer: resumable, never leaves a broken or half-written file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from supergf.io.lock import OutputLockError
from supergf.io.h5 import CHECKSUM_ATTR, ArtifactError, H5Reader, H5Writer, list_entries, open_h5, read_entry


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
    del writer
    with pytest.raises(ArtifactError, match="made by old, not by new"):
        H5Writer(out, producer="new")


def test_a_file_without_a_recorded_producer_is_refused(tmp_path):
    out = tmp_path / "hloc.h5"
    with h5py.File(out, "w") as f:
        f.create_group("a.jpg").create_dataset("keypoints", data=np.zeros((1, 2)))
    with pytest.raises(ArtifactError, match="an unrecorded producer"):
        H5Writer(out, producer="new")
    assert H5Writer(out).done == {"a.jpg"}  # no producer given: not checked


def _writer_process(out, hold: bool) -> subprocess.Popen:
    """A separate process that writes one entry of `out` as a part, then (hold) sleeps holding the lock."""
    code = (
        "import sys, time, numpy as np\n"
        "from supergf.io.h5 import H5Writer\n"
        f"w = H5Writer({str(out)!r}, flush_every=1)\n"
        "w.add('other.jpg', {'keypoints': np.zeros((1, 2), np.float32)})\n"
        "print('ready', flush=True)\n"
        f"time.sleep(60 if {hold} else 0)\n"
    )
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def test_a_second_live_writer_is_refused_with_the_owners_pid(tmp_path):
    out = tmp_path / "f.h5"
    owner = _writer_process(out, hold=True)
    try:
        assert owner.stdout.readline().strip() == "ready"
        with pytest.raises(OutputLockError, match=rf"f\.h5 is being written by another run \(pid {owner.pid}"):
            H5Writer(out)
        assert (tmp_path / "f.h5.parts" / "000000.h5").exists()  # the refused writer touched nothing
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait()
    # the killed owner's lock file is left behind; its lock died with it, so the next run takes over
    assert (tmp_path / "f.h5.lock").read_text().strip() == str(owner.pid)
    with H5Writer(out) as writer:
        assert writer.done == {"other.jpg"}
        writer.add("a.jpg", entry(0))
    assert sorted(list_entries(out)) == ["a.jpg", "other.jpg"]
    assert not (tmp_path / "f.h5.lock").exists()


def test_writers_in_one_process_exclude_each_other_until_closed(tmp_path):
    out = tmp_path / "f.h5"
    first = H5Writer(out)
    with pytest.raises(OutputLockError, match="being written by another run"):
        H5Writer(out)
    first.close()
    H5Writer(out).close()


def test_an_unwritable_output_is_one_clear_error(tmp_path):
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as root: permissions are not enforced")
        with pytest.raises(OutputLockError, match=r"ro/f\.h5: cannot write here .*writable output path"):
            H5Writer(locked / "f.h5")
    finally:
        locked.chmod(0o700)


def test_an_output_under_a_regular_file_is_one_clear_error(tmp_path):
    (tmp_path / "notes").write_text("a file, not a folder")
    with pytest.raises(OutputLockError, match=r"notes/f\.h5: cannot write here"):
        H5Writer(tmp_path / "notes" / "f.h5")


def test_every_dataset_carries_a_checksum_and_a_changed_byte_is_caught(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        writer.add("a.jpg", entry(0, n=50))
    with h5py.File(out, "r") as f:
        assert all(CHECKSUM_ATTR in f["a.jpg"][key].attrs for key in ("keypoints", "descriptors"))
        offset = f["a.jpg"]["descriptors"].id.get_offset()
    data = bytearray(out.read_bytes())
    data[offset + 10] ^= 0x01  # one bit of one float: still a finite number
    out.write_bytes(bytes(data))
    with H5Reader(out) as reader, pytest.raises(ArtifactError, match=r"a\.jpg/descriptors fails its checksum"):
        reader.get("a.jpg")


def test_garbage_anywhere_in_a_file_is_caught_or_harmless(tmp_path):
    """64 random bytes at any of ~150 offsets: the reader returns the original data or an ArtifactError."""
    out = tmp_path / "f.h5"
    entries = {f"im{i}.jpg": entry(i, n=100) for i in range(4)}
    with H5Writer(out) as writer:
        for name, datasets in entries.items():
            writer.add(name, datasets)
    clean = out.read_bytes()
    rng = np.random.default_rng(1)
    damaged = tmp_path / "damaged.h5"
    for start in range(0, len(clean), len(clean) // 150):
        data = bytearray(clean)
        data[start : start + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        damaged.write_bytes(bytes(data[: len(clean)]))
        try:
            with H5Reader(damaged) as reader:
                got = {name: reader.get(name) for name in reader.names()}
        except ArtifactError:
            continue
        assert set(got) == set(entries), start
        for name, datasets in entries.items():
            for key, value in datasets.items():
                np.testing.assert_array_equal(got[name][key], value)


def test_nan_is_never_written_and_never_read(tmp_path):
    out = tmp_path / "f.h5"
    bad = entry(0)
    bad["descriptors"][0, 0] = np.nan
    with H5Writer(out) as writer, pytest.raises(ArtifactError, match=r"a\.jpg/descriptors holds NaN or inf; not written"):
        writer.add("a.jpg", bad)
    foreign = tmp_path / "hloc.h5"  # no checksums: the finite check still applies
    with h5py.File(foreign, "w") as f:
        f.create_group("a.jpg").create_dataset("descriptors", data=bad["descriptors"])
    with H5Reader(foreign) as reader, pytest.raises(ArtifactError, match=r"hloc\.h5: a\.jpg/descriptors holds NaN"):
        reader.get("a.jpg", "descriptors")


def test_resuming_into_a_damaged_file_is_one_clear_error(tmp_path):
    out = tmp_path / "f.h5"
    with H5Writer(out) as writer:
        for i in range(4):
            writer.add(f"im{i}.jpg", entry(i, n=100))
    clean = out.read_bytes()
    rng = np.random.default_rng(2)
    seen = set()
    for start in range(0, len(clean), len(clean) // 100):  # some offsets break the structure, others the data
        data = bytearray(clean)
        data[start : start + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        out.write_bytes(bytes(data))
        try:
            H5Writer(out).close()
        except ArtifactError as err:
            seen.add(str(err).split(" (")[0].split(": ")[-1])
    assert seen and all(message.startswith(("damaged HDF5 file", "not a readable HDF5 file")) for message in seen), seen
