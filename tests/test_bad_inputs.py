"""A hostile user's inputs, stage by stage, through the command line: each is a one-line error naming
the file and the fix (exit 2), or a per-item failure while the rest goes on (exit 1); never a
traceback, a NaN written, or an empty file presented as a result."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _localization_scene import make_scene
from PIL import Image

from supergf.cli.main import main
from supergf.errors import SupergfError
from supergf.io.h5 import H5Writer, list_entries
from supergf.io.images import image_size, read_image
from supergf.io.lock import OutputLock
from supergf.io.text import Camera, FormatError, read_cameras, read_poses, write_cameras, write_pairs, write_poses
from supergf.localization.colmap import ModelError, ModelNotFoundError, load_model
from supergf.localization.inputs import LocalizationError
from supergf.localization.mapping import build_map


def _run(argv: list[str], capsys) -> tuple[int, str]:
    status = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return status, err


def _one_line_error(argv: list[str], capsys, *fragments: str) -> str:
    """Run a command that must fail as a whole: exit 2 and one stderr line holding every fragment."""
    status, err = _run(argv, capsys)
    lines = [line for line in err.splitlines() if line.startswith("supergf ")]  # not the progress bars
    assert status == 2 and len(lines) == 1, err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _noise(rng, size=(48, 64)) -> np.ndarray:
    return (rng.random((*size, 3)) * 255).astype(np.uint8)


@pytest.fixture
def images(tmp_path, rng) -> Path:
    root = tmp_path / "images"
    root.mkdir()
    for i in range(3):
        Image.fromarray(_noise(rng)).save(root / f"{i}.png")
    return root


def _features(path: Path, rng, names=("a.jpg", "b.jpg"), dim: int = 64, n: int = 300) -> Path:
    with H5Writer(path) as writer:
        for name in names:
            writer.add(name, {
                "keypoints": (rng.random((n, 2)) * 60).astype(np.float32),
                "descriptors": rng.normal(size=(dim, n)).astype(np.float32),
                "scores": rng.random(n).astype(np.float32),
                "image_size": np.array([64, 48]),
            })
    return path


# --- extract: the whole run cannot be right ---------------------------------------------------------

@pytest.mark.parametrize("change, fragments", [
    (lambda a, t: a.__setitem__(a.index("--images") + 1, str(t / "nowhere")), ["nowhere", "no such folder"]),
    (lambda a, t: a.__setitem__(a.index("--images") + 1, str((t / "empty").mkdir() or t / "empty")),
     ["empty", "no images"]),
    (lambda a, t: a.extend(["--image-list", str(t / "list.txt")]), ["list.txt", "no such image list"]),
    (lambda a, t: a.extend(["--max-keypoints", "0"]), ["max_keypoints must be at least 1, got 0", "--max-keypoints"]),
    (lambda a, t: a.extend(["--max-keypoints", "-5"]), ["max_keypoints must be at least 1, got -5"]),
    (lambda a, t: a.extend(["--resize-max", "-10"]), ["resize_max must be at least 32", "--resize-max"]),
    (lambda a, t: a.extend(["--upscale-to", "16"]), ["upscale_to must be at least 32, got 16", "--upscale-to"]),
    (lambda a, t: a.extend(["--denoise-above", "-1"]), ["denoise_above must be at least 0 (0: never blur), got -1.0", "--denoise-above"]),
    (lambda a, t: a.extend(["--denoise-above", "nan"]), ["denoise_above must be at least 0", "--denoise-above"]),
    (lambda a, t: a.extend(["--global", "gem-sift", "--global-out", str(t / "g.h5"), "--global-resize-max", "16"]),
     ["global_resize_max must be at least 32, got 16", "--global-resize-max"]),
    (lambda a, t: a.extend(["--global-resize-max", "640"]), ["--global-resize-max", "give --global PRESET"]),
    (lambda a, t: a.extend(["--global", "gem-sift", "--global-out", str(t / "g.h5"), "--global-scales", "1", "0"]),
     ["global scales must be positive numbers, got [1.0, 0.0]", "--global-scales"]),
    (lambda a, t: a.extend(["--global-scales", "1.5"]), ["--global-scales", "give --global PRESET"]),
    (lambda a, t: a.extend(["--global", "gem-sift", "--global-out", str(t / "g.h5"), "--global-scales", "1", "0.05"]),
     ["global scales [1.0, 0.05] make a 16 px head pass", "at least 32 px", "--global-scales"]),
    (lambda a, t: a.__setitem__(a.index("--out") + 1, str(t / "notes" / "f.h5")), ["notes/f.h5", "cannot write"]),
    (lambda a, t: a.__setitem__(a.index("--out") + 1, str(t)), ["a folder, not an HDF5 file"]),
], ids=["missing-folder", "empty-folder", "missing-list", "max-keypoints-0", "max-keypoints-negative",
        "resize-max-negative", "upscale-to-16", "denoise-above-negative", "denoise-above-nan",
        "global-resize-max-16", "global-resize-max-alone", "global-scales-0", "global-scales-alone", "global-scales-16-px",
        "unwritable-out",
        "out-is-a-folder"])
def test_extract_refuses_a_run_that_cannot_be_right(images, tmp_path, capsys, change, fragments):
    (tmp_path / "notes").write_text("a file, not a folder")
    argv = ["extract", "--images", str(images), "--frontend", "sift", "--out", str(tmp_path / "f.h5")]
    change(argv, tmp_path)
    _one_line_error(argv, capsys, *fragments)
    assert not (tmp_path / "f.h5").exists()


@pytest.mark.parametrize("lines, fragment", [
    ("0.png\n.//0.png\n", "'0.png' and './/0.png' name the same image"),
    ("sub//0.png\nsub/0.png\n", "'sub//0.png' and 'sub/0.png' name the same image"),
    ("0.png\n../secret.png\n", "'../secret.png' leads outside the image folder"),
    ("/etc/hostname.png\n", "'/etc/hostname.png' leads outside the image folder"),
], ids=["dot-slash", "double-slash", "dot-dot", "absolute"])
def test_extract_refuses_an_image_list_naming_one_image_twice_or_outside(images, tmp_path, capsys, lines, fragment):
    (tmp_path / "list.txt").write_text(lines)
    _one_line_error(["extract", "--images", str(images), "--image-list", str(tmp_path / "list.txt"), "--frontend",
                     "sift", "--out", str(tmp_path / "f.h5")], capsys, "list.txt", fragment)
    assert not (tmp_path / "f.h5").exists()


def test_the_folder_walk_follows_linked_folders_and_names_what_it_skips(images, tmp_path, caplog):
    from supergf.io.images import list_images

    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(images / "0.png", other / "linked.png")
    (images / "sub").symlink_to(other)  # a linked subfolder: its images are listed
    (images / "loop").symlink_to(images)  # a loop
    (images / "gone.jpg").symlink_to(tmp_path / "nothing.jpg")
    (images / "anim.gif").write_bytes(b"GIF89a")
    (images / "photo.heic").write_bytes(b"\0")
    (images / "x.jpg").mkdir()
    with caplog.at_level("WARNING"):
        names = list_images(images)
    assert names == ["0.png", "1.png", "2.png", "sub/linked.png"]
    for fragment in ("1 folder link(s) to a folder already listed", "loop", "1 link(s) to nothing", "gone.jpg",
                     "2 image(s) of a format not read", "anim.gif", "photo.heic", "1 folder(s) named like an image",
                     "x.jpg"):
        assert fragment in caplog.text, fragment


@pytest.mark.parametrize("reader, text", [
    (read_poses, "a.jpg 1 0 0 0 0 0 0\n"),
    (read_cameras, "a.jpg PINHOLE 640 480 500 500 320 240\n"),
], ids=["poses", "cameras"])
def test_a_byte_order_mark_is_read_as_the_editor_meant(tmp_path, reader, text):
    path = tmp_path / "file.txt"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert list(reader(path)) == ["a.jpg"]


def test_a_pairs_file_with_a_byte_order_mark_is_read(tmp_path):
    from supergf.io.text import read_pairs

    (tmp_path / "pairs.txt").write_bytes(b"\xef\xbb\xbfa.jpg b.jpg\n")
    assert read_pairs(tmp_path / "pairs.txt") == [("a.jpg", "b.jpg")]


def test_extract_fails_bad_images_one_by_one_and_does_the_rest(images, tmp_path, capsys, monkeypatch, rng):
    Image.fromarray(_noise(rng, (300, 400))).save(images / "bomb.png")
    Image.fromarray(_noise(rng, (1, 1))).save(images / "dot.png")
    Image.fromarray(_noise(rng)).save(images / "my photo.png")
    # PIL refuses images over twice MAX_IMAGE_PIXELS (a 20000 x 15000 JPEG by default): 400 x 300 here
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 20_000)
    out = tmp_path / "f.h5"
    status, err = _run(["extract", "--images", str(images), "--frontend", "sift", "--out", str(out)], capsys)
    assert status == 1
    for name, reason in [("bomb.png", "too large to decode safely"), ("dot.png", "too small (1x1 px"),
                         ("my photo.png", "white space")]:
        assert any(name in line and reason in line for line in err.splitlines()), (name, err)
    assert sorted(list_entries(out)) == ["0.png", "1.png", "2.png"]


def test_extract_with_no_readable_image_writes_no_file(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.jpg").write_text("not an image")
    status, err = _run(["extract", "--images", str(tmp_path / "images"), "--frontend", "sift",
                        "--out", str(tmp_path / "f.h5")], capsys)
    assert status == 2 and "no image could be read" in err and "a.jpg: not an image" in err
    assert not (tmp_path / "f.h5").exists()


def test_exif_orientation_is_applied(tmp_path):
    ys, xs = np.mgrid[0:48, 0:64]
    pixels = np.stack([xs * 4, ys * 5, np.full_like(xs, 128)], axis=-1).astype(np.uint8)  # smooth: JPEG keeps it
    exif = Image.Exif()
    exif[0x0112] = 6  # stored sideways: turn 90 degrees clockwise to show
    Image.fromarray(pixels).save(tmp_path / "turned.jpg", exif=exif, quality=98)
    image = read_image(tmp_path / "turned.jpg")
    assert image.shape == (64, 48, 3) and image_size(tmp_path / "turned.jpg") == (48, 64)
    def error(k):
        return np.abs(image.astype(int) - np.rot90(pixels, k=k).astype(int)).mean()

    assert error(-1) < 5 < 40 < error(1)  # turned clockwise, not the other way


def test_a_second_extract_on_the_same_output_is_refused_while_the_first_runs(images, tmp_path, capsys):
    out = tmp_path / "f.h5"
    with H5Writer(out):  # a run of this process, writing out
        _one_line_error(["extract", "--images", str(images), "--frontend", "sift", "--out", str(out)], capsys,
                        "f.h5 is being written by another run", f"pid {os.getpid()}", "wait")
    status, _ = _run(["extract", "--images", str(images), "--frontend", "sift", "--out", str(out)], capsys)
    assert status == 0 and len(list_entries(out)) == 3


def test_concurrent_extract_processes_one_refused_result_complete(images, tmp_path):
    out = tmp_path / "f.h5"
    command = [sys.executable, "-m", "supergf.cli.main", "extract", "--images", str(images), "--frontend", "sift",
               "--out", str(out)]
    runs = [subprocess.Popen(command, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(run.wait(timeout=120), run.stderr.read()) for run in runs]
    for status, err in results:
        assert "Traceback" not in err
        assert status == 0 or (status == 2 and "is being written by another run" in err), err
    assert any(status == 0 for status, _ in results)
    assert len(list_entries(out)) == 3


# --- match -------------------------------------------------------------------------------------------

def _match_argv(tmp_path, *extra: str) -> list[str]:
    return ["match", "--matcher", "nn-mutual", "--pairs", str(tmp_path / "pairs.txt"), "--features",
            str(tmp_path / "f.h5"), "--out", str(tmp_path / "m.h5"), *extra]


@pytest.fixture
def match_inputs(tmp_path, rng) -> Path:
    _features(tmp_path / "f.h5", rng)
    write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    return tmp_path


def test_match_of_overwritten_features_is_refused(match_inputs, capsys):
    """Garbage over a descriptor block (the same file size): caught by the checksum, nothing written."""
    features = match_inputs / "f.h5"
    with h5py.File(features, "r") as f:
        offset = f["b.jpg"]["descriptors"].id.get_offset()
    with open(features, "r+b") as f:
        f.seek(offset)
        f.write(b"\xff" * 4096)  # NaN bytes
    _one_line_error(_match_argv(match_inputs), capsys, "f.h5", "b.jpg/descriptors fails its checksum", "rerun")
    assert not (match_inputs / "m.h5").exists()


def test_match_of_features_with_three_64_kib_blocks_overwritten_is_refused(tmp_path, rng, capsys):
    features = _features(tmp_path / "f.h5", rng, names=[f"{i}.jpg" for i in range(6)], n=2048)
    write_pairs(tmp_path / "pairs.txt", [(f"{i}.jpg", f"{j}.jpg") for i in range(6) for j in range(i + 1, 6)])
    size = features.stat().st_size
    with open(features, "r+b") as f:
        for quarter in (1, 2, 3):
            f.seek(size * quarter // 4)
            f.write(rng.integers(0, 256, 64 * 1024, dtype=np.uint8).tobytes())
    assert features.stat().st_size == size
    _one_line_error(_match_argv(tmp_path), capsys, "f.h5", "the file is corrupt")
    assert not (tmp_path / "m.h5").exists()


@pytest.mark.parametrize("extra, pairs, fragments", [
    (["--ratio", "1.5", "--matcher", "nn-ratio"], None, ["ratio must be in (0, 1], got 1.5"]),
    ([], "", ["pairs.txt: no pairs"]),
    ([], "a.jpg c.jpg\n", ["f.h5: no local features for 'c.jpg'"]),
    ([], "a.jpg x/y.jpg\nb.jpg c.jpg\na.jpg x-y.jpg\n",
     ["pairs.txt: images 'x/y.jpg' and 'x-y.jpg' get the same hloc pair key", "rename one"]),
], ids=["ratio", "empty-pairs", "unknown-name", "pair-key-collision"])
def test_match_refuses_bad_settings_and_pairs(match_inputs, capsys, extra, pairs, fragments):
    if pairs is not None:
        (match_inputs / "pairs.txt").write_text(pairs)
    _one_line_error(_match_argv(match_inputs, *extra), capsys, *fragments)
    assert not (match_inputs / "m.h5").exists()


def test_rerank_refuses_names_sharing_a_pair_key(match_inputs, capsys):
    (match_inputs / "pairs.txt").write_text("a.jpg x-y.jpg\na.jpg x/y.jpg\n")
    _one_line_error(["rerank", "--pairs", str(match_inputs / "pairs.txt"), "--features", str(match_inputs / "f.h5"),
                     "--matches", str(match_inputs / "m.h5"), "--out", str(match_inputs / "r.txt")], capsys,
                    "'x-y.jpg' and 'x/y.jpg' get the same hloc pair key")
    assert not (match_inputs / "r.txt").exists()


def test_match_to_an_unwritable_out_is_one_line(match_inputs, capsys):
    (match_inputs / "notes").write_text("a file, not a folder")
    _one_line_error(_match_argv(match_inputs, "--out", str(match_inputs / "notes" / "m.h5")), capsys,
                    "notes/m.h5: cannot write here")


def test_lightglue_on_xfeat_features_and_a_wrong_checkpoint_are_one_line(match_inputs, capsys, weights_dir):
    line = _one_line_error(_match_argv(match_inputs, "--matcher", "lightglue"), capsys,
                           "f.h5, pair (a.jpg, b.jpg)", "takes 128-d descriptors", "got 64-d", "lighterglue for xfeat")
    assert len(line) < 400
    wrong = weights_dir / "xfeat-lighterglue.pt"
    line = _one_line_error(_match_argv(match_inputs, "--matcher", "lightglue", "--weights", str(wrong)), capsys,
                           "xfeat-lighterglue.pt does not fit the lightglue network", "give a lightglue checkpoint")
    assert len(line) < 600  # a summary, not torch's dump of every key


def test_match_checkpoints_by_time(tmp_path):
    """The time rule that bounds what a kill loses (match uses 2 s): due parts are written on add."""
    out = tmp_path / "m.h5"
    writer = H5Writer(out, flush_seconds=0.0)
    writer.add("a/b", {"matches0": np.zeros(3, np.int32)})
    assert len(list((tmp_path / "m.h5.parts").glob("*.h5"))) == 1
    writer.close()


SLOW_MATCH = """
import sys, time
import supergf.matching.match as match
fast = match.nn_match

def slow(*args, **kwargs):
    time.sleep(0.2)
    return fast(*args, **kwargs)

match.nn_match = slow
from supergf.cli.main import main
from supergf.errors import SupergfError
sys.exit(main(sys.argv[1:]))
"""


def test_sigkill_of_match_after_a_few_seconds_keeps_the_pairs_done(tmp_path, rng):
    names = [f"{i}.jpg" for i in range(20)]
    _features(tmp_path / "f.h5", rng, names=names)
    write_pairs(tmp_path / "pairs.txt", [(a, b) for a in names for b in names if a < b])
    run = subprocess.Popen([sys.executable, "-c", SLOW_MATCH, *_match_argv(tmp_path)], stderr=subprocess.DEVNULL)
    parts = tmp_path / "m.h5.parts"
    try:
        for _ in range(300):
            if list(parts.glob("*.h5")):
                break
            time.sleep(0.05)
    finally:
        run.send_signal(signal.SIGKILL)
        run.wait()
    kept = sum(len(list_entries(p)) for p in parts.glob("*.h5"))
    assert 0 < kept < 64  # checkpointed by time, long before 64 pairs (the old rule: 64 pairs or 30 s)
    _run_status = main(_match_argv(tmp_path))
    assert _run_status == 0 and len(list_entries(tmp_path / "m.h5")) == len(names) * (len(names) - 1) // 2


# --- retrieve ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make, fragments", [
    (lambda p, rng: _features(p, rng), ["no global descriptors", "--global-out"]),
    (lambda p, rng: h5py.File(p, "w").close(), ["no global descriptors"]),
    (lambda p, rng: p.write_bytes(b""), ["not a readable HDF5 file"]),
], ids=["local-features", "empty-hdf5", "zero-bytes"])
def test_retrieve_refuses_a_query_file_without_global_descriptors(tmp_path, rng, capsys, make, fragments):
    with H5Writer(tmp_path / "db.h5") as writer:
        writer.add("d.jpg", {"global_descriptor": np.ones(8, np.float32)})
    make(tmp_path / "q.h5", rng)
    _one_line_error(["retrieve", "--query", str(tmp_path / "q.h5"), "--db", str(tmp_path / "db.h5"),
                     "--out", str(tmp_path / "pairs.txt")], capsys, "q.h5", *fragments)
    assert not (tmp_path / "pairs.txt").exists()


def _two_image_globals(path):
    with H5Writer(path) as writer:
        writer.add("a.jpg", {"global_descriptor": np.ones(8, np.float32)})
        writer.add("b.jpg", {"global_descriptor": np.full(8, 2.0, np.float32)})


def test_retrieve_to_an_unwritable_out_is_one_line(tmp_path, capsys):
    _two_image_globals(tmp_path / "g.h5")
    (tmp_path / "notes").write_text("a file")
    _one_line_error(["retrieve", "--query", str(tmp_path / "g.h5"), "--db", str(tmp_path / "g.h5"),
                     "--out", str(tmp_path / "notes" / "pairs.txt")], capsys, "notes", "check that the path")


# --- text files: poses and cameras -------------------------------------------------------------------

GOOD_POSE = "a.jpg 1 0 0 0 0 0 0"
GOOD_CAMERA = "a.jpg PINHOLE 640 480 500 500 320 240"


@pytest.mark.parametrize("line, fragment", [
    ("b.jpg nan 0 0 0 0 0 0", "pose values must be finite"),
    ("b.jpg 1 0 0 0 inf 0 0", "pose values must be finite"),
    ("b.jpg 0 0 0 0 1 2 3", "quaternion qw qx qy qz is zero"),
    ("b.jpg 1 0 0 zero 0 0 0", "pose values must be numbers"),
    ("b.jpg 1 0 0 0 0 0", "expected `name qw qx qy qz tx ty tz`"),
    ("a.jpg 1 0 0 0 1 1 1", "a.jpg is already on line 1"),
], ids=["nan", "inf", "zero-quaternion", "word", "fields", "duplicate"])
def test_bad_pose_lines_name_the_line(tmp_path, line, fragment):
    path = tmp_path / "poses.txt"
    path.write_text(f"{GOOD_POSE}\n{line}\n")
    with pytest.raises(FormatError, match=rf"poses\.txt:2: .*{re.escape(fragment)}"):
        read_poses(path)


@pytest.mark.parametrize("line, fragment", [
    ("b.jpg PINHOLE 640 480 nan 500 320 240", "camera parameters must be finite"),
    ("b.jpg PINHOLE 640 480 -500 500 320 240", "focal length must be positive"),
    ("b.jpg SIMPLE_RADIAL 640 480 0 320 240 0", "focal length must be positive"),
    ("b.jpg PINHOLE 3072.5 480 500 500 320 240", "positive whole pixels, got 3072.5"),
    ("b.jpg PINHOLE 640 480 500 f 320 240", "camera parameters must be numbers"),
    ("b.jpg PINHOLE 640 0 500 500 320 240", "positive whole pixels, got 0"),
    ("a.jpg PINHOLE 640 480 500 500 320 240", "a.jpg is already on line 1"),
], ids=["nan-focal", "negative-focal", "zero-focal", "fractional-width", "word", "zero-height", "duplicate"])
def test_bad_camera_lines_name_the_line(tmp_path, line, fragment):
    path = tmp_path / "cameras.txt"
    path.write_text(f"{GOOD_CAMERA}\n{line}\n")
    with pytest.raises(FormatError, match=rf"cameras\.txt:2: .*{re.escape(fragment)}"):
        read_cameras(path)


def test_a_binary_file_given_as_a_text_file_is_one_line(images, tmp_path, capsys):
    binary = images / "0.png"
    with pytest.raises(FormatError, match=r"0\.png: not a text file"):
        read_poses(binary)
    _one_line_error(["extract", "--images", str(images), "--image-list", str(binary), "--out", str(tmp_path / "f.h5")],
                    capsys, "0.png: not a text file")


def test_nan_is_never_written_to_poses_or_cameras(tmp_path):
    with pytest.raises(FormatError, match=r"poses\.txt: cannot write a\.jpg: its values hold NaN or inf"):
        write_poses(tmp_path / "poses.txt", {"a.jpg": (np.eye(3), np.array([0.0, np.nan, 0.0]))})
    with pytest.raises(FormatError, match=r"cameras\.txt: cannot write a\.jpg"):
        write_cameras(tmp_path / "cameras.txt", {"a.jpg": Camera("PINHOLE", 64, 48, np.array([np.inf, 50, 32, 24]))})
    assert not list(tmp_path.iterdir())


def test_names_with_white_space_are_never_written(tmp_path):
    with pytest.raises(FormatError, match=r"cannot write image 'my photo\.jpg': the name holds white space"):
        write_pairs(tmp_path / "pairs.txt", [("a.jpg", "my photo.jpg")])
    assert not (tmp_path / "pairs.txt").exists()


# --- map ---------------------------------------------------------------------------------------------

def _map_argv(paths, out: Path) -> list[str]:
    return ["map", "--db-poses", str(paths["db_poses"]), "--cameras", str(paths["cameras"]),
            "--features", str(paths["features"]), "--pairs", str(paths["db_pairs"]),
            "--matches", str(paths["matches"]), "--out", str(out)]


@pytest.mark.parametrize("key, line, fragment", [
    ("db_poses", "{name} nan 0 0 0 0 0 0", "must be finite"),
    ("db_poses", "{name} 0 0 0 0 0 0 0", "quaternion qw qx qy qz is zero"),
    ("cameras", "{name} PINHOLE 640 480 nan 500 320 240", "must be finite"),
    ("cameras", "{name} PINHOLE 640 480 -1 500 320 240", "focal length must be positive"),
], ids=["nan-pose", "zero-quaternion", "nan-focal", "negative-focal"])
def test_map_refuses_non_finite_poses_and_cameras(tmp_path, rng, capsys, key, line, fragment):
    scene = make_scene(rng)
    paths = scene.write(tmp_path / "scene", db=list(scene.poses)[:3], queries=[], rng=rng)
    lines = paths[key].read_text().splitlines()
    lines[1] = line.format(name=lines[1].split()[0])
    paths[key].write_text("\n".join(lines) + "\n")
    _one_line_error(_map_argv(paths, tmp_path / "model"), capsys, f"{paths[key].name}:2:", fragment)
    assert not (tmp_path / "model" / "points3D.bin").exists()


def test_a_two_image_database_gives_a_map(tmp_path, rng):
    """Every track of a two-image map is seen twice: COLMAP's rule of ignoring such tracks left it empty."""
    scene = make_scene(rng)
    db = list(scene.poses)[:2]
    paths = scene.write(tmp_path / "scene", db=db, queries=[], rng=rng)
    model = load_model(build_map(features_path=paths["features"], pairs_path=paths["db_pairs"],
                                 matches_path=paths["matches"], cameras_path=paths["cameras"],
                                 out_dir=tmp_path / "model", db_poses_path=paths["db_poses"]))
    index = model.point3D_index[db[0]]
    observed = index >= 0
    assert observed.mean() > 0.9
    # points about 10 units away, seen 6 degrees apart: within 1% of their depth
    assert np.median(np.linalg.norm(model.points3D[index[observed]] - scene.points[observed], axis=1)) < 0.1


def test_a_map_without_3d_points_is_an_error(tmp_path, rng):
    scene = make_scene(rng)
    paths = scene.write(tmp_path / "scene", db=list(scene.poses)[:3], queries=[], rng=rng)
    with pytest.raises(LocalizationError, match="has no 3D points, so no query can be localized"):
        build_map(features_path=paths["features"], pairs_path=paths["db_pairs"], matches_path=paths["matches"],
                  cameras_path=paths["cameras"], out_dir=tmp_path / "model", db_poses_path=paths["db_poses"],
                  max_epipolar_error_px=0.0)  # every match dropped


# --- the command line's error funnel -----------------------------------------------------------------

def test_verbose_shows_the_traceback_of_an_input_error(tmp_path, capsys):
    argv = ["extract", "--images", str(tmp_path / "nowhere"), "--out", str(tmp_path / "f.h5")]
    for verbose in (["-v", *argv], [*argv, "-v"]):
        assert main(verbose) == 2
        err = capsys.readouterr().err
        assert "Traceback" in err and err.strip().splitlines()[-1].startswith("supergf extract: error:")


def test_a_bug_is_not_hidden(monkeypatch):
    import supergf.cli.models as module

    def bug(args):
        raise ZeroDivisionError("a genuine bug")

    monkeypatch.setattr(module, "run", bug)
    with pytest.raises(ZeroDivisionError):
        main(["models"])


@pytest.mark.parametrize("frontend, preset", [("sift", "supergf-sparse-sift"), ("xfeat", "supergf-pair-xfeat")])
def test_a_blank_image_gets_no_global_descriptor_from_a_head_that_reads_keypoints(images, tmp_path, capsys, request,
                                                                                  frontend, preset):
    if frontend == "xfeat":
        request.getfixturevalue("weights_dir")
    Image.fromarray(np.full((48, 64, 3), 128, np.uint8)).save(images / "blank.png")
    out, global_out = tmp_path / "f.h5", tmp_path / "g.h5"
    status, err = _run(["extract", "--images", str(images), "--frontend", frontend, "--out", str(out),
                        "--global", preset, "--global-out", str(global_out)], capsys)
    assert status == 1 and "blank.png: no keypoints found" in err
    assert sorted(list_entries(out)) == ["0.png", "1.png", "2.png", "blank.png"]
    assert sorted(list_entries(global_out)) == ["0.png", "1.png", "2.png"]


def test_a_second_map_into_the_same_folder_is_refused(tmp_path, rng, capsys):
    scene = make_scene(rng)
    paths = scene.write(tmp_path / "scene", db=list(scene.poses)[:3], queries=[], rng=rng)
    with OutputLock(tmp_path / "model"):
        _one_line_error(_map_argv(paths, tmp_path / "model"), capsys, "model is being written by another run")
    assert not (tmp_path / "model").exists()


def test_retrieve_refuses_an_empty_query_list(tmp_path, capsys):
    _two_image_globals(tmp_path / "g.h5")
    (tmp_path / "list.txt").write_text("# nothing here\n")
    _one_line_error(["retrieve", "--query", str(tmp_path / "g.h5"), "--db", str(tmp_path / "g.h5"),
                     "--query-list", str(tmp_path / "list.txt"), "--out", str(tmp_path / "pairs.txt")], capsys,
                    "list.txt: names no images")
    assert not (tmp_path / "pairs.txt").exists()


@pytest.mark.parametrize("option", ["--top-k", "--chunk-size"])
def test_retrieve_refuses_counts_below_one(tmp_path, capsys, option):
    with H5Writer(tmp_path / "g.h5") as writer:
        writer.add("a.jpg", {"global_descriptor": np.ones(8, np.float32)})
    _one_line_error(["retrieve", "--query", str(tmp_path / "g.h5"), "--db", str(tmp_path / "g.h5"), option, "0",
                     "--out", str(tmp_path / "pairs.txt")], capsys, "must be at least 1")


def test_localize_without_a_model_is_one_line(tmp_path, capsys):
    _one_line_error(["localize", "--model", str(tmp_path / "nowhere"), "--queries", "q.txt", "--features", "f.h5",
                     "--pairs", "p.txt", "--matches", "m.h5", "--out", str(tmp_path / "poses.txt")], capsys,
                    "nowhere: no COLMAP model", "supergf map")


@pytest.mark.parametrize("option, value, fragment", [
    ("--max-error", "-1", "max_error_px must be a positive number of pixels, got -1"),
    ("--max-error", "nan", "max_error_px must be a positive number of pixels, got nan"),
    ("--min-inliers", "0", "min_inliers must be at least 4"),
    ("--min-inliers", "-5", "min_inliers must be at least 4"),
])
def test_localize_refuses_a_pose_setting_that_cannot_be_right(tmp_path, capsys, option, value, fragment):
    _one_line_error(["localize", "--model", str(tmp_path / "nowhere"), "--queries", "q.txt", "--features", "f.h5",
                     "--pairs", "p.txt", "--matches", "m.h5", "--out", str(tmp_path / "poses.txt"), option, value],
                    capsys, fragment, f"fix {option}")
    assert not (tmp_path / "poses.txt").exists()


def test_a_failed_extract_releases_its_output_while_its_error_is_still_held(images, tmp_path, monkeypatch):
    import supergf.features.extract as extract

    def no_weights(*args, **kwargs):
        raise SupergfError("no weights for this frontend")

    with monkeypatch.context() as patch:
        patch.setattr(extract, "get_frontend", no_weights)
        with pytest.raises(SupergfError, match="no weights") as failure:
            extract.extract_features(images, tmp_path / "f.h5", frontend="sift", progress=False)
    # `failure` keeps the failed call's frames (and any writer in them) alive: the lock must be gone anyway
    assert failure.value is not None
    extract.extract_features(images, tmp_path / "f.h5", frontend="sift", progress=False)
    assert len(list_entries(tmp_path / "f.h5")) == 3


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("model")
    scene = make_scene(rng)
    paths = scene.write(root / "scene", db=list(scene.poses), queries=[], rng=rng)
    return build_map(features_path=paths["features"], pairs_path=paths["db_pairs"], matches_path=paths["matches"],
                     cameras_path=paths["cameras"], out_dir=root / "model", db_poses_path=paths["db_poses"])


@pytest.mark.parametrize("file, damage", [
    ("points3D.bin", "truncate"), ("images.bin", "truncate"), ("cameras.bin", "truncate"), ("cameras.bin", "ones"),
])
def test_a_damaged_model_is_one_line(model_dir, tmp_path, capsys, file, damage):
    damaged = tmp_path / "model"
    shutil.copytree(model_dir, damaged)
    data = (damaged / file).read_bytes()
    half = len(data) // 2
    (damaged / file).write_bytes(data[:half] if damage == "truncate" else data[:half] + b"\xff" * (len(data) - half))
    with pytest.raises(ModelError, match=r"model: damaged COLMAP model .*rerun `supergf map`"):
        load_model(damaged)
    _one_line_error(["localize", "--model", str(damaged), "--queries", "q.txt", "--features", "f.h5",
                     "--pairs", "p.txt", "--matches", "m.h5", "--out", str(tmp_path / "poses.txt")], capsys,
                    "damaged COLMAP model")


def test_a_map_killed_while_replacing_a_model_leaves_no_mix_of_two(tmp_path, rng, monkeypatch):
    import supergf.localization.mapping as mapping

    scene = make_scene(rng)
    paths = scene.write(tmp_path / "scene", db=list(scene.poses), queries=[], rng=rng)

    def run():
        return build_map(features_path=paths["features"], pairs_path=paths["db_pairs"], matches_path=paths["matches"],
                         cameras_path=paths["cameras"], out_dir=tmp_path / "model", db_poses_path=paths["db_poses"])

    run()
    moves = []

    def dies_on_the_third_move(src, dst):
        moves.append(dst)
        if len(moves) == 3:
            raise KeyboardInterrupt("killed")
        os.rename(src, dst)

    monkeypatch.setattr(mapping.os, "replace", dies_on_the_third_move)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.undo()
    with pytest.raises(ModelNotFoundError, match="no COLMAP model"):
        load_model(tmp_path / "model")  # the old model is gone and the new one is not whole yet
    assert len(load_model(run()).points3D) > 0.9 * len(scene.points)


def test_garbage_in_a_global_descriptor_file_is_one_line_or_harmless(tmp_path, capsys, rng):
    """Random bytes over the HDF5 structure (B-tree, heaps, headers) at offsets across the file:
    retrieve gives the clean run's pairs or one line naming the file, never a traceback."""
    with H5Writer(tmp_path / "g.h5", producer="head") as writer:
        for i in range(40):
            writer.add(f"db/{i}.jpg", {"global_descriptor": rng.normal(size=16).astype(np.float32)})
    clean = tmp_path / "g.h5"
    argv = lambda path, out: ["retrieve", "--query", str(path), "--db", str(path), "--out", str(out)]  # noqa: E731
    assert main(argv(clean, tmp_path / "clean.txt")) == 0
    data = clean.read_bytes()
    for offset in [2048, *range(0, len(data), len(data) // 12)]:
        damaged = bytearray(data)
        damaged[offset:offset + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        (tmp_path / "d.h5").write_bytes(bytes(damaged))
        status, err = _run(argv(tmp_path / "d.h5", tmp_path / "d.txt"), capsys)
        if status == 0:
            assert (tmp_path / "d.txt").read_text() == (tmp_path / "clean.txt").read_text(), offset
        else:
            lines = [line for line in err.splitlines() if line.startswith("supergf ")]
            assert status == 2 and len(lines) == 1 and "d.h5" in lines[0], (offset, err)
        (tmp_path / "d.txt").unlink(missing_ok=True)


@pytest.mark.parametrize("stage", ["part", "merge"])
def test_a_full_disk_during_match_is_one_line_and_leaves_no_temporary_file(match_inputs, capsys, monkeypatch, stage):
    """ENOSPC simulated in-process (a real small tmpfs needs a mount): the temporary file is removed,
    so the rerun, with space again, finishes."""
    import errno

    import supergf.io.h5 as h5

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        if stage == "part":
            patch.setattr(h5, "_write_groups", full)
        else:
            patch.setattr(h5, "stamp", full)
        _one_line_error(_match_argv(match_inputs), capsys, "m.h5: writing", "no space left on device",
                        "free disk space and rerun")
    assert not list(match_inputs.glob("m.h5*.tmp")) and not list(match_inputs.glob("m.h5.parts/*.tmp"))
    assert not (match_inputs / "m.h5").exists()
    assert main(_match_argv(match_inputs)) == 0 and list_entries(match_inputs / "m.h5") == ["a.jpg/b.jpg"]
