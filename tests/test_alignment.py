"""`eval-loc --align`: the similarity from an SfM model's frame to the ground truth's, recovered
exactly from the database cameras, robust to a wrong one, refused with too few or all at one place."""

from __future__ import annotations

import numpy as np
import pytest

from supergf.eval.alignment import AlignmentError, align_poses
from supergf.eval.localization import evaluate_pose_files, format_table
from supergf.geometry import pose_error, qvec_to_rotmat
from supergf.io.text import write_poses


def _random_poses(rng, count: int) -> dict:
    return {f"{i:02d}.jpg": (qvec_to_rotmat(rng.normal(size=4)), rng.uniform(-5, 5, 3)) for i in range(count)}


def _to_model_frame(poses: dict, scale: float, R: np.ndarray, t: np.ndarray) -> dict:
    """The poses in a frame with X_gt = scale R X_model + t."""
    return {n: (R_gt @ R, (t_gt + R_gt @ t) / scale) for n, (R_gt, t_gt) in poses.items()}


SIMILARITY = (0.37, qvec_to_rotmat(np.array([0.3, -0.5, 0.7, 0.2])), np.array([4.0, -2.0, 9.0]))


def test_a_known_similarity_is_recovered_exactly(rng):
    gt = _random_poses(rng, 8)
    alignment = align_poses(_to_model_frame(gt, *SIMILARITY), gt)
    assert alignment.scale == pytest.approx(SIMILARITY[0], rel=1e-9)
    assert np.allclose(alignment.R, SIMILARITY[1], atol=1e-9) and np.allclose(alignment.t, SIMILARITY[2], atol=1e-9)
    assert alignment.residual_rms < 1e-9 and len(alignment.used) == alignment.common == 8
    for name, pose in alignment.apply(_to_model_frame(gt, *SIMILARITY)).items():
        assert pose_error(*pose, *gt[name]) == pytest.approx((0.0, 0.0), abs=1e-5)  # arccos near 1: ~1e-6 deg


def test_a_wrong_camera_is_left_out(rng):
    gt = _random_poses(rng, 8)
    model = _to_model_frame(gt, *SIMILARITY)
    R, t = model["03.jpg"]
    model["03.jpg"] = (R, t + 10.0)  # its centre 10 model units (27 m) off
    alignment = align_poses(model, gt)
    assert "03.jpg" not in alignment.used and len(alignment.used) == 7
    assert alignment.scale == pytest.approx(SIMILARITY[0], rel=1e-9)


def test_too_few_common_images_name_the_file(rng):
    gt = _random_poses(rng, 5)
    model = {n: gt[n] for n in list(gt)[:2]}
    with pytest.raises(AlignmentError, match=r"db-poses.txt: 2 image\(s\) in both it and the ground truth \(3 needed"):
        align_poses(model, gt, source="out/model/db-poses.txt")


def test_cameras_along_one_line_align_by_their_orientations(rng):
    """A map of one straight street: the centres fix the scale and the line, the cameras'
    orientations the rotation about it."""
    gt = {f"{i}.jpg": (R, -R @ np.array([float(i), 0.0, 0.0]))
          for i, (R, _) in enumerate(_random_poses(rng, 6).values())}
    model = _to_model_frame(gt, *SIMILARITY)
    alignment = align_poses(model, gt)
    assert alignment.scale == pytest.approx(SIMILARITY[0], rel=1e-9)
    assert np.allclose(alignment.R, SIMILARITY[1], atol=1e-9) and np.allclose(alignment.t, SIMILARITY[2], atol=1e-9)
    assert len(alignment.used) == 6


def test_cameras_at_one_place_are_refused():
    gt = {f"{i}.jpg": (qvec_to_rotmat(np.array([1.0, 0.1 * i, 0.0, 0.0])), np.zeros(3)) for i in range(5)}
    with pytest.raises(AlignmentError, match="share one centre"):
        align_poses(gt, gt)


def test_eval_loc_aligns_the_queries_and_counts_only_them(tmp_path, rng):
    gt = _random_poses(rng, 10)
    model = _to_model_frame(gt, *SIMILARITY)
    database, queries = list(gt)[:7], list(gt)[7:]
    write_poses(tmp_path / "gt.txt", {n: gt[n] for n in queries})
    write_poses(tmp_path / "db-gt.txt", {n: gt[n] for n in database})
    write_poses(tmp_path / "db-poses.txt", {n: model[n] for n in database})
    write_poses(tmp_path / "poses.txt", {n: model[n] for n in queries})
    result = evaluate_pose_files(tmp_path / "poses.txt", tmp_path / "gt.txt", align_path=tmp_path / "db-poses.txt",
                                 align_gt_path=tmp_path / "db-gt.txt")
    assert result["num_queries"] == 3 and result["recall"]["0.25m,2deg"] == 1.0
    assert result["alignment"]["num_used"] == 7 and result["alignment"]["scale"] == pytest.approx(0.37)
    assert format_table(result).startswith("aligned the map to the ground truth with 7 of 7 database images: scale 0.37")
    assert evaluate_pose_files(tmp_path / "poses.txt", tmp_path / "gt.txt")["recall"]["5m,10deg"] == 0.0


def test_eval_loc_cli_prints_the_alignment_and_refuses_half_of_it(tmp_path, rng, capsys):
    from supergf.cli.main import main

    gt = _random_poses(rng, 6)
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "db-poses.txt", _to_model_frame(gt, *SIMILARITY))
    write_poses(tmp_path / "poses.txt", _to_model_frame(gt, *SIMILARITY))
    args = ["eval-loc", "--poses", str(tmp_path / "poses.txt"), "--gt", str(tmp_path / "gt.txt")]
    assert main([*args, "--align", str(tmp_path / "db-poses.txt"), "--align-gt", str(tmp_path / "gt.txt")]) == 0
    assert "with 6 of 6 database images: scale 0.37, residual RMS 0.000" in capsys.readouterr().out
    assert main([*args, "--align", str(tmp_path / "db-poses.txt")]) == 2
    assert "--align DB_POSES and --align-gt DB_GT go together" in capsys.readouterr().err
