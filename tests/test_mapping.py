"""The map stage on a generated scene with exact ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from _localization_scene import make_scene

from supergf.geometry import camera_center, pose_error, umeyama
from supergf.io.text import read_cameras, read_poses, write_pairs
from supergf.localization.colmap import load_model
from supergf.localization.inputs import LocalizationError
from supergf.localization.mapping import build_map


def _map(paths, out_dir, **kwargs):
    return build_map(
        features_path=paths["features"],
        pairs_path=paths["db_pairs"],
        matches_path=paths["matches"],
        cameras_path=paths["cameras"],
        out_dir=out_dir,
        **kwargs,
    )


def test_triangulation_from_known_poses_recovers_points(tmp_path, rng):
    scene = make_scene(rng)
    db = list(scene.poses)
    paths = scene.write(tmp_path, db=db, queries=[], outlier_fraction=0.2, rng=rng)
    model = load_model(_map(paths, tmp_path / "model", db_poses_path=paths["db_poses"]))
    assert sorted(model.poses) == sorted(db)
    for name in db:
        R, t = model.poses[name]
        assert np.allclose(R, scene.poses[name][0], atol=1e-9) and np.allclose(t, scene.poses[name][1], atol=1e-9)
    # keypoint i of every image observes scene point i
    index = model.point3D_index[db[0]]
    observed = index >= 0
    assert observed.mean() > 0.9
    errors = np.linalg.norm(model.points3D[index[observed]] - scene.points[observed], axis=1)
    # a few random matches that happen to lie on the epipolar lines survive, as in real data
    assert np.median(errors) < 0.02 and np.mean(errors > 0.1) < 0.02


def test_incremental_sfm_without_poses_recovers_the_shape(tmp_path, rng):
    scene = make_scene(rng)
    db = list(scene.poses)
    paths = scene.write(tmp_path, db=db, queries=[], rng=rng)
    model = load_model(_map(paths, tmp_path / "model"))
    assert sorted(model.poses) == sorted(db)
    centres = np.array([camera_center(*model.poses[n]) for n in db])
    true = np.array([camera_center(*scene.poses[n]) for n in db])
    # free SfM has its own similarity frame: compare distance ratios between camera centres
    ratio = np.linalg.norm(centres[1:] - centres[0], axis=1) / np.linalg.norm(true[1:] - true[0], axis=1)
    assert np.ptp(ratio) / ratio.mean() < 0.01


def test_pairs_with_a_non_database_image_name_the_file(tmp_path, rng):
    scene = make_scene(rng, num_images=3)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    write_pairs(paths["db_pairs"], [("img00.jpg", "elsewhere.jpg")])
    with pytest.raises(LocalizationError, match="pairs-db.txt.*elsewhere.jpg"):
        _map(paths, tmp_path / "model", db_poses_path=paths["db_poses"])


def test_missing_camera_names_the_file(tmp_path, rng):
    scene = make_scene(rng, num_images=3)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    paths["cameras"].write_text(paths["cameras"].read_text().splitlines()[0] + "\n")
    with pytest.raises(LocalizationError, match="cameras.txt: no camera for 2"):
        _map(paths, tmp_path / "model", db_poses_path=paths["db_poses"])


def test_covisible_pairs_from_poses():
    from _localization_scene import look_at

    from supergf.retrieval.pairs import covisible_pairs

    target = np.array([0.0, 0.0, 10.0])
    poses = {f"c{i}": look_at(np.array([float(x), 0.0, 0.0]), target) for i, x in enumerate([0, 1, 3, 7])}
    poses["back"] = look_at(np.array([0.5, 0.0, 0.0]), np.array([0.5, 0.0, -10.0]))  # faces away
    assert covisible_pairs(poses, num_neighbours=1) == [("c0", "c1"), ("c1", "c2"), ("c2", "c3")]
    all_pairs = covisible_pairs(poses, num_neighbours=10)
    assert len(all_pairs) == 6 and not any("back" in pair for pair in all_pairs)
    assert covisible_pairs({"only": poses["c0"]}) == []


def _uncalibrated(paths, out_dir, **kwargs):
    return build_map(features_path=paths["features"], pairs_path=paths["db_pairs"], matches_path=paths["matches"],
                     out_dir=out_dir, **kwargs)


def test_sfm_without_cameras_refines_the_prior_focal_length(tmp_path, rng):
    """COLMAP's prior (1.2 x 640 = 768 px) for a 500 px camera: bundle adjustment recovers it, and
    the model's cameras and poses are written beside it."""
    scene = make_scene(rng, num_images=8)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    model_dir = _uncalibrated(paths, tmp_path / "model")
    cameras = read_cameras(model_dir / "db-cameras.txt")
    assert sorted(cameras) == sorted(scene.poses) and sorted(read_poses(model_dir / "db-poses.txt")) == sorted(cameras)
    assert all(c.model == "SIMPLE_RADIAL" and abs(c.params[0] - 500.0) < 5.0 for c in cameras.values())


def test_sfm_registering_too_few_images_names_the_folder(tmp_path, rng):
    scene = make_scene(rng, num_images=4)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], outlier_fraction=1.0, rng=rng)  # random matches
    images = tmp_path / "images"
    images.mkdir()
    for name in scene.poses:
        Image.new("RGB", (640, 480)).save(images / name)
    with pytest.raises(LocalizationError, match=r"images: SfM registered 0 of the 4 images \(at least 3 needed\); "
                                                r"give more images that overlap each other, or their poses"):
        _uncalibrated(paths, tmp_path / "model", image_dir=images)
    assert not (tmp_path / "model" / "images.bin").exists()


def test_known_poses_without_cameras_are_refused(tmp_path, rng):
    scene = make_scene(rng, num_images=3)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    with pytest.raises(LocalizationError, match="db_poses.txt: known poses need known intrinsics; give --cameras"):
        _uncalibrated(paths, tmp_path / "model", db_poses_path=paths["db_poses"])


def _centres_and_rotations(model, names):
    return (np.array([camera_center(*model.poses[n]) for n in names]), np.array([model.poses[n][0] for n in names]))


def test_hierarchical_sfm_maps_in_parts_and_agrees_with_the_one_piece_map(tmp_path, rng, caplog):
    """16 images mapped as parts of 8 (clusters of 8 and the 5 images they share, merged, then one
    bundle adjustment) register every image, with the camera centres and rotations of the
    incremental map up to a similarity."""
    scene = make_scene(rng, num_images=16)
    db = list(scene.poses)
    paths = scene.write(tmp_path, db=db, queries=[], rng=rng)
    one_piece = load_model(_map(paths, tmp_path / "incremental", mapper="incremental"))
    with caplog.at_level("INFO", logger="supergf.localization.mapping"):
        parts = load_model(_map(paths, tmp_path / "parts", mapper="auto", part_images=8))
    assert "hierarchical SfM of 16 images" in caplog.text
    assert sorted(parts.poses) == sorted(one_piece.poses) == sorted(db)
    assert len(parts.points3D) > 0.9 * len(scene.points)
    centres, rotations = _centres_and_rotations(parts, db)
    one_centres, one_rotations = _centres_and_rotations(one_piece, db)
    s, R, t = umeyama(centres, one_centres)
    extent = np.ptp(one_centres, axis=0).max()
    assert np.abs(s * centres @ R.T + t - one_centres).max() < 5e-3 * extent  # 3 cm of the 6 m the cameras span
    # rotations relative to the first camera's do not depend on the frame
    relative, one_relative = rotations @ rotations[0].T, one_rotations @ one_rotations[0].T
    angles = [pose_error(Rp, np.zeros(3), Ro, np.zeros(3))[1] for Rp, Ro in zip(relative, one_relative)]
    assert max(angles) < 0.05


def test_auto_mapper_maps_a_database_of_one_part_in_one_piece(tmp_path, rng, caplog):
    scene = make_scene(rng, num_images=6)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    with caplog.at_level("INFO", logger="supergf.localization.mapping"):
        _map(paths, tmp_path / "model", part_images=8)
    assert "incremental SfM of 6 images" in caplog.text  # 6 images fit one part of 8


@pytest.mark.parametrize("settings, message", [
    (dict(mapper="parts"), r"unknown mapping.mapper 'parts'; choose one of \('auto', 'incremental', 'hierarchical'\)"),
    (dict(part_images=7), r"mapping.part_images must be at least 8, got 7; fix --map-part-images"),
])
def test_bad_mapper_settings_are_refused_in_one_line(tmp_path, rng, settings, message):
    from supergf.pipeline.config import RunConfig, RunConfigError

    with pytest.raises(RunConfigError, match=message) as refused:
        RunConfig.of(**settings)
    assert "\n" not in str(refused.value)
    scene = make_scene(rng, num_images=3)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    with pytest.raises(LocalizationError, match=message):
        _map(paths, tmp_path / "model", **settings)
    assert not (tmp_path / "model").exists()


def test_hierarchical_sfm_whose_parts_find_no_model_names_the_fix(tmp_path, rng):
    scene = make_scene(rng, num_images=12, num_points=60)  # too few matches for any part to start a model
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], outlier_fraction=1.0, rng=rng)  # random matches
    with pytest.raises(LocalizationError, match=r"SfM registered 0 of the 12 images .* map in larger parts "
                                                r"\(--map-part-images\) or in one piece \(--mapper incremental\)"):
        _map(paths, tmp_path / "model", mapper="hierarchical", part_images=8)
    assert not (tmp_path / "model" / "images.bin").exists()


def test_map_command_refuses_a_bad_mapper_setting_in_one_line(tmp_path, rng, capsys):
    from supergf.cli.main import main

    scene = make_scene(rng, num_images=3)
    paths = scene.write(tmp_path, db=list(scene.poses), queries=[], rng=rng)
    files = ["--features", str(paths["features"]), "--pairs", str(paths["db_pairs"]), "--matches",
             str(paths["matches"]), "--out", str(tmp_path / "model")]
    assert main(["map", *files, "mapping.part_images=3"]) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "mapping.part_images must be at least 8, got 3; fix --map-part-images" in error
    with pytest.raises(SystemExit):
        main(["map", *files, "--mapper", "parts"])
    assert "invalid choice: 'parts'" in capsys.readouterr().err
