"""The localize stage on a generated scene: exact poses back, failures and low-confidence poses
reported and never written."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _localization_scene import CAMERA, features_entry, look_at, make_scene

from supergf.geometry import pose_error, project, qvec_to_rotmat
from supergf.io.h5 import H5Writer
from supergf.io.text import read_poses, write_cameras, write_pairs
from supergf.localization import verify
from supergf.localization.inputs import LocalizationError
from supergf.matching.match import names_to_pair
from supergf.localization.localize import localize, log_path_for
from supergf.localization.mapping import build_map
from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE

DB = [f"img{i:02d}.jpg" for i in (0, 1, 3, 4, 6, 7)]
QUERIES = ["img02.jpg", "img05.jpg"]


@pytest.fixture
def mapped(tmp_path, rng):
    scene = make_scene(rng, num_images=8)
    paths = scene.write(tmp_path, db=DB, queries=QUERIES, outlier_fraction=0.3, rng=rng)
    paths["model"] = build_map(
        features_path=paths["features"],
        pairs_path=paths["db_pairs"],
        matches_path=paths["matches"],
        cameras_path=paths["cameras"],
        db_poses_path=paths["db_poses"],
        out_dir=tmp_path / "model",
    )
    return scene, paths


def _localize(paths, out):
    return localize(
        model_dir=paths["model"],
        queries_path=paths["queries"],
        features_path=paths["features"],
        pairs_path=paths["query_pairs"],
        matches_path=paths["matches"],
        out_path=out,
    )


def _log(poses_path) -> dict[str, dict]:
    lines = log_path_for(poses_path).read_text().splitlines()
    return {record["name"]: record for record in map(json.loads, lines)}


def test_queries_localized_with_their_true_pose(mapped, tmp_path):
    scene, paths = mapped
    poses = read_poses(_localize(paths, tmp_path / "poses.txt"))
    assert sorted(poses) == sorted(QUERIES)
    for name in QUERIES:
        dist, angle = pose_error(*poses[name], *scene.poses[name])
        assert dist < 0.01 and angle < 0.1
    log = _log(tmp_path / "poses.txt")
    # 400 true correspondences (minus untriangulated points) among the lifted matches, 30% outliers per pair
    assert all(log[n]["status"] == "ok" and 300 <= log[n]["num_inliers"] < log[n]["num_matches"] for n in QUERIES)
    assert all(log[n]["num_db_images"] == len(DB) and log[n]["time_s"] >= 0 for n in QUERIES)


def test_query_without_matches_is_failed_and_absent(mapped, tmp_path, rng):
    scene, paths = mapped
    cameras = {n: CAMERA for n in QUERIES + ["lost.jpg", "empty.jpg", "unpaired.jpg"]}
    write_cameras(paths["queries"], cameras)
    with H5Writer(paths["features"]) as writer:
        writer.add("lost.jpg", features_entry(rng.uniform(0, 400, (50, 2))))
        writer.add("empty.jpg", features_entry(np.zeros((0, 2))))
        writer.add("unpaired.jpg", features_entry(rng.uniform(0, 400, (50, 2))))
    with H5Writer(paths["matches"]) as writer:
        for db in DB:
            writer.add(names_to_pair("lost.jpg", db), {"matches0": np.full(50, -1), "matching_scores0": np.zeros(50)})
            writer.add(names_to_pair("empty.jpg", db), {"matches0": np.zeros(0, int), "matching_scores0": np.zeros(0)})
    pairs = [line.split() for line in paths["query_pairs"].read_text().splitlines()]
    write_pairs(paths["query_pairs"], [tuple(p) for p in pairs] + [(q, db) for q in ("lost.jpg", "empty.jpg") for db in DB])
    poses = read_poses(_localize(paths, tmp_path / "poses.txt"))
    assert sorted(poses) == sorted(QUERIES)
    log = _log(tmp_path / "poses.txt")
    for name in ("lost.jpg", "empty.jpg", "unpaired.jpg"):
        assert log[name]["status"] == "failed" and log[name]["num_inliers"] == 0 and log[name]["num_matches"] == 0
    assert log["unpaired.jpg"]["reason"] == "no retrieved database image in the pairs file"
    assert "PnP inliers" in log["lost.jpg"]["reason"]


def test_matches_from_other_features_are_refused(mapped, tmp_path, rng):
    scene, paths = mapped
    with H5Writer(paths["features"]) as writer:
        writer.add("other.jpg", features_entry(rng.uniform(0, 400, (10, 2))))
    with H5Writer(paths["matches"]) as writer:
        writer.add(names_to_pair("other.jpg", DB[0]), {"matches0": np.full(10, 10_000), "matching_scores0": np.ones(10)})
    write_cameras(paths["queries"], {"other.jpg": CAMERA})
    write_pairs(paths["query_pairs"], [("other.jpg", DB[0])])
    with pytest.raises(LocalizationError, match="same extraction"):
        _localize(paths, tmp_path / "poses.txt")


def test_missing_pair_matches_name_the_file(mapped, tmp_path):
    scene, paths = mapped
    write_pairs(paths["query_pairs"], [(QUERIES[0], "img05.jpg")])  # a pair never matched
    with pytest.raises(LocalizationError, match="matches.h5: no matches for the pair"):
        _localize(paths, tmp_path / "poses.txt")


def test_map_and_localize_commands(tmp_path, rng, capsys):
    from supergf.cli.main import main

    scene = make_scene(rng, num_images=8)
    paths = scene.write(tmp_path, db=DB, queries=QUERIES, outlier_fraction=0.1, rng=rng)
    assert main(["map", "--db-poses", str(paths["db_poses"]), "--cameras", str(paths["cameras"]),
                 "--features", str(paths["features"]), "--pairs", str(paths["db_pairs"]),
                 "--matches", str(paths["matches"]), "--out", str(tmp_path / "model")]) == 0
    assert main(["localize", "--model", str(tmp_path / "model"), "--queries", str(paths["queries"]),
                 "--features", str(paths["features"]), "--pairs", str(paths["query_pairs"]),
                 "--matches", str(paths["matches"]), "--out", str(tmp_path / "poses.txt")]) == 0
    assert "localized 2/2 queries (0 rejected" in capsys.readouterr().out
    assert sorted(read_poses(tmp_path / "poses.txt")) == sorted(QUERIES)
    assert main(["localize", "--model", str(tmp_path / "model"), "--queries", str(paths["queries"]),
                 "--features", str(paths["features"]), "--pairs", str(paths["query_pairs"]),
                 "--matches", str(paths["matches"]), "--out", str(tmp_path / "strict.txt"), "--min-confidence", "1"]) == 0
    assert "localized 0/2 queries (2 rejected" in capsys.readouterr().out


def test_matches_from_other_query_features_are_refused(mapped, tmp_path, rng):
    scene, paths = mapped
    with H5Writer(paths["features"]) as writer:
        writer.add("few.jpg", features_entry(rng.uniform(0, 400, (5, 2))))
    with H5Writer(paths["matches"]) as writer:  # 400 entries: made for another extraction of few.jpg
        writer.add(names_to_pair("few.jpg", DB[0]), scene.matches_entry(0.0, rng))
    write_cameras(paths["queries"], {"few.jpg": CAMERA})
    write_pairs(paths["query_pairs"], [("few.jpg", DB[0])])
    with pytest.raises(LocalizationError, match="few.jpg: a match refers to query keypoint"):
        _localize(paths, tmp_path / "poses.txt")


def _add_query(paths, name, keypoints, matches0_per_db, noise_sigma=2.0):
    """A query with its keypoints (N, 2) and matches0 (N,) to each database image given (its image's
    noise_sigma: see features_entry)."""
    write_cameras(paths["queries"], {name: CAMERA})
    with H5Writer(paths["features"]) as writer:
        writer.add(name, features_entry(keypoints, noise_sigma))
    with H5Writer(paths["matches"]) as writer:
        for db, matches0 in matches0_per_db.items():
            writer.add(names_to_pair(name, db), {"matches0": matches0, "matching_scores0": np.ones(len(matches0))})
    write_pairs(paths["query_pairs"], [(name, db) for db in matches0_per_db])


def test_wrong_place_with_many_inliers_is_rejected(mapped, tmp_path, rng):
    """A repeated facade: 60 matches agree on a pose 20 m behind the true one, bunched in a corner of
    the image, among 340 wrong matches. PnP accepts it with 60 inliers; the confidence does not."""
    scene, paths = mapped
    wrong_pose = look_at(np.array([0.0, 0.0, -10.0]), np.array([0.0, 0.0, 10.0]))
    uv, _ = project(CAMERA.K(), *wrong_pose, scene.points)
    keypoints = rng.uniform(0, [CAMERA.width, CAMERA.height], (len(uv), 2))
    keypoints[:60] = uv[:60] - 0.5
    matches0 = rng.integers(0, len(uv), len(uv))
    matches0[:60] = np.arange(60)
    _add_query(paths, "facade.jpg", keypoints, {DB[0]: matches0})
    poses = read_poses(_localize(paths, tmp_path / "poses.txt"))
    record = _log(tmp_path / "poses.txt")["facade.jpg"]
    assert record["signals"]["num_inliers"] >= 55 and record["status"] == "rejected"
    assert record["confidence"] < DEFAULT_MIN_CONFIDENCE and record["reason"].startswith("confidence ")
    assert "facade.jpg" not in poses
    R, t = qvec_to_rotmat(np.array(record["pose"][:4])), np.array(record["pose"][4:])
    assert pose_error(R, t, *wrong_pose)[0] < 0.5  # the log keeps the pose PnP found, for eval-loc's curve


def test_right_pose_with_few_inliers_from_consistent_retrievals_is_kept(mapped, tmp_path, rng):
    """40 true matches spread over the image, the same in every retrieved image, and 5 wrong ones."""
    scene, paths = mapped
    n = len(scene.points)
    chosen = rng.choice(n, 45, replace=False)
    matches0 = np.full(n, -1)
    matches0[chosen] = chosen
    matches0[chosen[40:]] = rng.integers(0, n, 5)
    _add_query(paths, "sparse.jpg", scene.keypoints["img05.jpg"], {db: matches0 for db in DB})
    poses = read_poses(_localize(paths, tmp_path / "poses.txt"))
    record = _log(tmp_path / "poses.txt")["sparse.jpg"]
    assert record["status"] == "ok" and record["num_inliers"] <= 41 and record["confidence"] >= DEFAULT_MIN_CONFIDENCE
    dist, angle = pose_error(*poses["sparse.jpg"], *scene.poses["img05.jpg"])
    assert dist < 0.05 and angle < 0.5


def test_min_confidence_one_rejects_every_pose_and_writes_none(mapped, tmp_path):
    scene, paths = mapped
    out = localize(model_dir=paths["model"], queries_path=paths["queries"], features_path=paths["features"],
                   pairs_path=paths["query_pairs"], matches_path=paths["matches"], out_path=tmp_path / "poses.txt",
                   min_confidence=1.0)
    assert read_poses(out) == {}
    assert all(r["status"] == "rejected" and len(r["pose"]) == 7 for r in _log(out).values())
    with pytest.raises(LocalizationError, match="in \\[0, 1\\]"):
        localize(model_dir=paths["model"], queries_path=paths["queries"], features_path=paths["features"],
                 pairs_path=paths["query_pairs"], matches_path=paths["matches"], out_path=out, min_confidence=70)


def test_no_query_gets_a_database_or_another_query_pose(mapped, tmp_path):
    scene, paths = mapped
    poses = read_poses(_localize(paths, tmp_path / "poses.txt"))
    for name, pose in poses.items():
        for other in DB + [q for q in QUERIES if q != name]:
            assert pose_error(*pose, *scene.poses[other])[0] > 0.5


@pytest.mark.parametrize("signal", ["num_inliers", "inlier_ratio", "spread", "noise_sigma"])
def test_confidence_increases_with_every_signal_and_falls_with_the_noise(signal):
    base = {"num_inliers": 30.0, "inlier_ratio": 0.3, "spread": 0.4, "noise_sigma": 5.0}
    values = np.linspace(base[signal] * 0.5, base[signal] * 2.0, 20)
    scores = [verify.confidence({**base, signal: v}) for v in values]
    assert all(0.0 <= s <= 1.0 for s in scores)
    assert np.all(np.diff(scores) < 0) if signal == "noise_sigma" else np.all(np.diff(scores) > 0)


def test_the_same_correspondences_from_a_noisy_image_are_trusted_less(mapped, tmp_path, rng):
    """Two queries with the same keypoints and matches, one recorded as a noisy night frame: the
    same pose, a lower confidence, and only the clean one written at a minimum between the two."""
    scene, paths = mapped
    matches0 = _true_matches(len(scene.points), 45, rng)
    for name, noise in (("clean.jpg", 2.0), ("noisy.jpg", 20.0)):
        _add_query(paths, name, scene.keypoints["img05.jpg"], {DB[0]: matches0}, noise_sigma=noise)
    write_cameras(paths["queries"], {"clean.jpg": CAMERA, "noisy.jpg": CAMERA})
    write_pairs(paths["query_pairs"], [("clean.jpg", DB[0]), ("noisy.jpg", DB[0])])
    log = _log(_localize(paths, tmp_path / "poses.txt"))
    clean, noisy = log["clean.jpg"], log["noisy.jpg"]
    assert (clean["signals"]["noise_sigma"], noisy["signals"]["noise_sigma"]) == (2.0, 20.0)
    assert clean["num_inliers"] == noisy["num_inliers"] and noisy["confidence"] < clean["confidence"]
    between = (clean["confidence"] + noisy["confidence"]) / 2
    out = localize(model_dir=paths["model"], queries_path=paths["queries"], features_path=paths["features"],
                   pairs_path=paths["query_pairs"], matches_path=paths["matches"], out_path=tmp_path / "mid.txt",
                   min_confidence=between)
    assert sorted(read_poses(out)) == ["clean.jpg"]


def test_features_without_noise_sigma_are_scored_no_higher_than_with_it(mapped, tmp_path, rng, caplog):
    """hloc's layout records no noise: the confidence takes the fit's noisiest image, never noiseless,
    so it is at most what the recorded noise of any image of the fit's range gives; the log says so."""
    scene, paths = mapped
    matches0 = _true_matches(len(scene.points), 45, rng)
    for name, noise in (("hloc.jpg", None), ("night.jpg", 12.5), ("day.jpg", 2.0)):
        _add_query(paths, name, scene.keypoints["img05.jpg"], {DB[0]: matches0}, noise_sigma=noise)
    write_cameras(paths["queries"], {name: CAMERA for name in ("hloc.jpg", "night.jpg", "day.jpg")})
    write_pairs(paths["query_pairs"], [(name, DB[0]) for name in ("hloc.jpg", "night.jpg", "day.jpg")])
    with caplog.at_level("WARNING"):
        log = _log(_localize(paths, tmp_path / "poses.txt"))
    assert "1 image(s) without noise_sigma, e.g. hloc.jpg" in caplog.text and "supergf extract" in caplog.text
    hloc, night, day = log["hloc.jpg"], log["night.jpg"], log["day.jpg"]
    assert hloc["noise"] == "unknown" and night["noise"] == day["noise"] == "image"
    assert hloc["signals"]["noise_sigma"] == verify.UNKNOWN_NOISE_SIGMA
    assert hloc["num_inliers"] == night["num_inliers"] and hloc["confidence"] < night["confidence"] < day["confidence"]


def _true_matches(num_points: int, count: int, rng) -> np.ndarray:
    """matches0 of a query that sees the map's points: `count` of them matched to themselves."""
    chosen = rng.choice(num_points, count, replace=False)
    matches0 = np.full(num_points, -1)
    matches0[chosen] = chosen
    return matches0


def test_a_map_of_two_images_cannot_verify_a_pose(tmp_path, rng):
    """Two views triangulate any pair of rays: a pose whose inlier points only two database images
    see is rejected with the reason, however high its confidence."""
    scene = make_scene(rng, num_images=8)
    paths = scene.write(tmp_path, db=DB[:2], queries=QUERIES, rng=rng)
    paths["model"] = build_map(features_path=paths["features"], pairs_path=paths["db_pairs"],
                               matches_path=paths["matches"], cameras_path=paths["cameras"],
                               db_poses_path=paths["db_poses"], out_dir=tmp_path / "model")
    out = _localize(paths, tmp_path / "poses.txt")
    assert read_poses(out) == {}
    for record in _log(out).values():
        assert record["status"] == "rejected" and record["confidence"] >= DEFAULT_MIN_CONFIDENCE
        assert "seen by 2 database image(s)" in record["reason"] and "map more images" in record["reason"]
