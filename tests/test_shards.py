"""extract/match --shard K/N and `supergf merge`: the split, the merged content, resume, refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import cv2
import h5py
import numpy as np
import pytest

from supergf.cli.main import main
from supergf.io.h5 import H5Writer, list_entries
from supergf.io.shards import Shard, ShardError, existing_shard_count, merge_shards, parse_shard
from supergf.matching.match import match_features
from test_extract import scene_image

NAMES = [f"{i:02d}.jpg" for i in range(12)]


def contents(path) -> dict:
    """Every dataset (value, dtype, attributes) and the file's attributes, by name."""
    found = {}
    with h5py.File(path) as f:
        found["/"] = dict(f.attrs)
        f.visititems(lambda name, obj: found.__setitem__(name, (obj[()].tobytes(), obj.dtype, obj.shape, dict(obj.attrs)))
                     if isinstance(obj, h5py.Dataset) else None)
    return found


def supergf(*args: str) -> list[str]:
    return [sys.executable, "-m", "supergf.cli.main", *args]


def extract_args(images, out, *extra) -> list[str]:
    return supergf("extract", "--images", str(images), "--frontend", "sift", "--max-keypoints", "200",
                   "--out", str(out), *extra)


# Every run is a fresh process with one OpenCV thread: float results can depend on a process's
# thread settings, which other tests in this process may have changed.
ENV = {**os.environ, "OPENCV_FOR_THREADS_NUM": "1"}


def run_all(commands: list[list[str]]) -> None:
    """Start every command at once, then wait for all of them."""
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV) for c in commands]
    for proc in procs:
        out, _ = proc.communicate()
        assert proc.returncode == 0, out.decode()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """12 images, their features and pairs, each made by one fresh single process."""
    root = tmp_path_factory.mktemp("shards")
    images = root / "images"
    images.mkdir()
    for i, name in enumerate(NAMES):
        cv2.imwrite(str(images / name), scene_image(i))
    (root / "pairs.txt").write_text("".join(f"{a} {b}\n" for a in NAMES for b in NAMES if a < b)
                                    + f"{NAMES[1]} {NAMES[0]}\n")  # listed both ways: matched once
    run_all([extract_args(images, root / "single.h5")])
    return root


def test_split_is_a_deterministic_partition():
    names = [f"db/{i:05d}.jpg" for i in range(3000)]
    shards = [Shard(k, 3).select(names) for k in range(3)]
    assert sorted(sum(shards, [])) == names
    assert all(900 < len(s) < 1100 for s in shards)
    assert Shard(1, 3).select(names) == shards[1]
    assert Shard(2, 4).path("/x/feats.h5").as_posix() == "/x/feats.shard-2-of-4.h5"
    assert parse_shard(" 3/8 ") == Shard(3, 8)
    for bad in ["3", "8/8", "-1/2", "a/b"]:
        with pytest.raises(ShardError, match="K/N|0..N-1"):
            parse_shard(bad)


def test_two_shard_processes_at_once_merge_to_the_single_process_content(scene):
    out = scene / "sharded.h5"
    run_all([extract_args(scene / "images", out, "--shard", f"{k}/2") for k in range(2)])
    shard_files = [scene / f"sharded.shard-{k}-of-2.h5" for k in range(2)]
    assert all(list_entries(p) for p in shard_files)
    assert main(["merge", "--out", str(out), *map(str, shard_files)]) == 0
    assert contents(out) == contents(scene / "single.h5")

    pairs, features = str(scene / "pairs.txt"), str(scene / "single.h5")
    single = scene / "matches.h5"
    run_all([supergf("match", "--matcher", "nn-mutual", "--pairs", pairs, "--features", features, "--out", str(single))])
    run_all([supergf("match", "--matcher", "nn-mutual", "--pairs", pairs, "--features", features, "--out", str(scene / "m.h5"),
                     "--shard", f"{k}/2") for k in range(2)])
    merged = merge_shards(scene / "m.h5", [scene / f"m.shard-{k}-of-2.h5" for k in range(2)])
    assert contents(merged) == contents(single)
    assert len(list_entries(merged)) == len(NAMES) * (len(NAMES) - 1) // 2


def test_a_killed_shard_resumes_alone(scene):
    out = scene / "killed.h5"
    shard0 = Shard(0, 2).path(out)
    parts = shard0.with_name(shard0.name + ".parts")
    proc = subprocess.Popen(extract_args(scene / "images", out, "--shard", "0/2", "--checkpoint-every", "1",
                                         "--batch-size", "1"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=ENV)
    deadline = time.monotonic() + 120
    while not list(parts.glob("*.h5")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "shard 0 ended before it was killed"
    with pytest.raises(ShardError, match="unfinished"):
        merge_shards(out, [shard0, Shard(1, 2).path(out)])
    run_all([extract_args(scene / "images", out, "--shard", f"{k}/2") for k in range(2)])
    assert not parts.exists()
    merged = merge_shards(out, [Shard(k, 2).path(out) for k in range(2)])
    assert contents(merged) == contents(scene / "single.h5")


def write_shard(path, names, producer="p"):
    with H5Writer(path, producer=producer) as writer:
        for name in names:
            writer.add(name, {"global_descriptor": np.ones(4, np.float32)})


def test_merge_refuses_missing_overlapping_and_mixed_shards(tmp_path, capsys):
    a, b, c = (tmp_path / f"g.shard-{k}-of-3.h5" for k in range(3))
    write_shard(a, ["x.jpg"])
    write_shard(b, ["y.jpg"])
    with pytest.raises(ShardError, match=r"shard 2/3 is missing"):
        merge_shards(tmp_path / "g.h5", [a, b])
    write_shard(c, ["x.jpg"])
    with pytest.raises(ShardError, match="'x.jpg' is in both"):
        merge_shards(tmp_path / "g.h5", [a, b, c])
    os.remove(c)
    write_shard(c, ["z.jpg"], producer="other")
    assert main(["merge", "--out", str(tmp_path / "g.h5"), str(a), str(b), str(c)]) == 2
    assert "rerun the shards with the same settings" in capsys.readouterr().err
    with pytest.raises(ShardError, match="not a shard file"):
        merge_shards(tmp_path / "g.h5", [tmp_path / "g.h5"])
    assert not (tmp_path / "g.h5").exists()
    os.remove(c)
    write_shard(c, ["z.jpg"])
    before = a.read_bytes()
    with pytest.raises(ShardError, match="is one of the shards being merged"):
        merge_shards(a, [a, b, c])
    assert a.read_bytes() == before


def test_a_shard_without_items_still_leaves_its_file(tmp_path):
    features = tmp_path / "f.h5"
    with H5Writer(features, producer="sift") as writer:
        for name in ["a.jpg", "b.jpg"]:
            writer.add(name, {"keypoints": np.zeros((2, 2), np.float32), "descriptors": np.eye(4, 2, dtype=np.float32),
                              "scores": np.ones(2, np.float32), "image_size": np.array([8, 8])})
    (tmp_path / "pairs.txt").write_text("a.jpg b.jpg\n")
    keeps = next(k for k in range(2) if Shard(k, 2).keeps("a.jpg b.jpg"))
    paths = [match_features(tmp_path / "pairs.txt", features, tmp_path / "m.h5", shard=Shard(k, 2), progress=False)
             for k in range(2)]
    assert [len(list_entries(p)) for p in paths] == [int(k == keeps) for k in range(2)]
    merged = merge_shards(tmp_path / "m.h5", paths)
    assert list_entries(merged) == ["a.jpg/b.jpg"]
    assert h5py.File(merged).attrs["supergf_producer"] == h5py.File(paths[keeps]).attrs["supergf_producer"]


def test_existing_shard_count_finds_the_n_of_an_outputs_shard_files(tmp_path):
    out = tmp_path / "m.h5"
    assert existing_shard_count(out) is None
    for path in [Shard(0, 4).path(out), Shard(1, 4).path(out), Shard(0, 2).path(tmp_path / "other.h5"),
                 tmp_path / "m.shard-0-of-8.h5.lock"]:
        path.write_bytes(b"")
    assert existing_shard_count(out) == 4
