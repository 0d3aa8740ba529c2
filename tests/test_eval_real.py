"""The real-image checks: how each check is built, and `eval-real` end to end on a small copy of shared/."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from supergf.cli.main import main
from supergf.data.readers import open_dataset
from supergf.eval.real import (
    TINY_SIZE,
    RealCheckError,
    build_check,
    check_photos,
    evaluate_real,
    night_photometric,
    training_photos,
)
from supergf.io.images import read_image


@pytest.fixture
def small_shared(tmp_path, corridor_dir, textures_dir):
    """A shared/ folder with the first 12 corridor places and 8 facade photographs: 6 of a check
    package (photos-night's), 2 of another (training's)."""
    shared = tmp_path / "shared"
    corridor = shared / "data" / "corridor"
    for folder in ("query", "ref"):
        (corridor / folder).mkdir(parents=True)
        for i in range(12):
            shutil.copy2(corridor_dir / folder / f"{i:07d}.jpg", corridor / folder / f"{i:07d}.jpg")
    rows = ["query_index,query_file,positive_ref_indices"]
    rows += [f"{i},query/{i:07d}.jpg," + " ".join(str(j) for j in range(max(0, i - 2), min(12, i + 3))) for i in range(12)]
    (corridor / "ground_truth.csv").write_text("\n".join(rows) + "\n")
    (shared / "textures" / "facade").mkdir(parents=True)
    index = ["file,category,source_package"]
    for i, path in enumerate(sorted((textures_dir / "facade").glob("*.jpg"))[:8]):
        shutil.copy2(path, shared / "textures" / "facade" / path.name)
        index.append(f"facade/{path.name},facade,{'ufoai-textures' if i < 6 else 'flightgear-data-base'}")
    (shared / "textures" / "index.csv").write_text("\n".join(index) + "\n")
    return shared


def test_night_photometric_darkens_deterministically():
    day = np.full((48, 64, 3), 180, dtype=np.uint8)
    first = night_photometric(day, np.random.default_rng(1))
    again = night_photometric(day, np.random.default_rng(1))
    assert first.dtype == np.uint8 and first.shape == day.shape
    assert np.array_equal(first, again)
    assert first.mean() < 0.7 * day.mean()
    assert first[..., 0].mean() > first[..., 2].mean()  # the warm cast: more red than blue


def test_training_photos_exclude_every_check_photo(small_shared):
    textures = small_shared / "textures"
    held_out, training = check_photos(textures), training_photos(textures)
    assert len(held_out) == 6 and len(training) == 2
    assert not set(held_out) & set(training)


def test_checks_are_built_with_their_ground_truth(tmp_path, small_shared):
    corridor = open_dataset(build_check("corridor", small_shared, tmp_path), "vpr-bench")
    night = open_dataset(build_check("corridor-night", small_shared, tmp_path), "vpr-bench")
    tiny = open_dataset(build_check("corridor-tiny", small_shared, tmp_path), "vpr-bench")
    photos = open_dataset(build_check("photos-night", small_shared, tmp_path), "vpr-bench")
    assert len(corridor.queries) == len(night.queries) == len(tiny.queries) == 12
    assert [list(p) for p in night.all_positives()] == [list(p) for p in corridor.all_positives()]
    assert read_image(night.queries[0].path).mean() < 0.7 * read_image(corridor.queries[0].path).mean()
    assert read_image(night.database[0].path).shape == read_image(corridor.database[0].path).shape
    assert read_image(tiny.queries[3].path).shape[:2] == TINY_SIZE[::-1]
    assert read_image(tiny.database[3].path).shape[:2] == TINY_SIZE[::-1]
    assert len(photos.queries) == len(photos.database) == 6
    assert [list(p) for p in photos.all_positives()] == [[i] for i in range(6)]


def test_a_built_check_is_reused(tmp_path, small_shared):
    root = build_check("photos-night", small_shared, tmp_path)
    stamp = (root / "ground_truth.csv").stat().st_mtime_ns
    assert build_check("photos-night", small_shared, tmp_path) == root
    assert (root / "ground_truth.csv").stat().st_mtime_ns == stamp


@pytest.mark.shared
def test_eval_real_compares_presets_side_by_side(tmp_path, small_shared, weights_dir):
    path = evaluate_real(tmp_path / "out", shared_dir=small_shared, checks=("corridor", "photos-night"),
                         presets=("gem-xfeat", "vlad-xfeat"))
    record = json.loads(path.read_text())
    assert record["checks"] == ["corridor", "photos-night"]
    assert record["config"]["extract"]["max_keypoints"] == 2048 and "global_preset" not in record["config"]["extract"]
    run = json.loads((tmp_path / "out" / "runs" / "corridor" / "vlad-xfeat" / "run.json").read_text())
    assert run["config"]["extract"]["global_weights"].endswith("vocabulary.safetensors")
    assert set(record["recall"]) == {"gem-xfeat", "vlad-xfeat"}
    for per_check in record["recall"].values():
        for recall in per_check.values():
            assert 0 <= recall["R@1"] <= recall["R@5"] <= recall["R@10"] <= 100
    # 12 corridor places, 5 positives each at most: a VLAD vocabulary of the database finds most at R@5
    assert record["recall"]["vlad-xfeat"]["corridor"]["R@5"] >= 50
    table = (tmp_path / "out" / "real.txt").read_text().splitlines()
    assert "corridor R@1/5/10" in table[0] and "photos-night R@1/5/10" in table[0]
    assert [line.split()[0] for line in table[1:]] == ["gem-xfeat", "vlad-xfeat"]


@pytest.mark.shared
def test_eval_real_cli_takes_a_trained_file(tmp_path, small_shared, weights_dir, capsys):
    from supergf.models.registry import get_preset

    weights = get_preset("netvlad-xfeat").weight_file
    status = main(["eval-real", "--out", str(tmp_path / "out"), "--shared", str(small_shared),
                   "--checks", "corridor-tiny", "--presets", f"netvlad-xfeat={weights}"])
    assert status == 0
    printed = capsys.readouterr().out
    assert f"netvlad-xfeat={weights}" in printed and "corridor-tiny R@1/5/10" in printed


def test_eval_real_without_shared_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("SUPERGF_SHARED_DIR", raising=False)
    assert main(["eval-real", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--shared" in err and "Traceback" not in err


def test_missing_corridor_names_the_folder(tmp_path):
    with pytest.raises(RealCheckError, match="corridor set is missing"):
        build_check("corridor", tmp_path / "nowhere", tmp_path / "out")


@pytest.mark.shared
def test_a_query_without_a_global_descriptor_counts_as_a_miss(tmp_path, small_shared, weights_dir):
    """A black query has no keypoint, so a sparse head gives it no descriptor: a miss, not a failed run."""
    from PIL import Image

    for i in (0, 1):
        Image.new("RGB", (160, 120)).save(small_shared / "data" / "corridor" / "query" / f"{i:07d}.jpg")
    path = evaluate_real(tmp_path / "out", shared_dir=small_shared, checks=("corridor",), presets=("vlad-xfeat",))
    recall = json.loads(path.read_text())["recall"]["vlad-xfeat"]["corridor"]
    run = json.loads((tmp_path / "out" / "runs" / "corridor" / "vlad-xfeat" / "recall.json").read_text())
    assert run["without_global_descriptor"] == {"queries": 2, "database": 0}
    assert recall["R@10"] <= 100 * 10 / 12 + 1e-9  # the two black queries are misses
