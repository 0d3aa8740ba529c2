"""Pose recall, precision, median errors and the confidence curve, on poses with known errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from supergf.cli.main import main
from supergf.eval.localization import confidence_curves, evaluate_pose_files, evaluate_poses, read_log, read_strecha_cameras
from supergf.geometry import qvec_to_rotmat, rotmat_to_qvec
from supergf.io.text import write_poses


def _rotation_about_z(degrees: float) -> np.ndarray:
    a = math.radians(degrees) / 2
    return qvec_to_rotmat(np.array([math.cos(a), 0.0, 0.0, math.sin(a)]))


def _shifted(R: np.ndarray, t: np.ndarray, metres: float, degrees: float):
    """The pose turned by `degrees` about the camera z axis, its centre moved `metres` along x."""
    R_new = _rotation_about_z(degrees) @ R
    centre = -R.T @ t + np.array([metres, 0.0, 0.0])
    return R_new, -R_new @ centre


@pytest.fixture
def gt():
    return {f"q{i}": (np.eye(3), np.array([0.0, 0.0, float(i)])) for i in range(4)}


def test_recall_and_medians(gt):
    estimates = {
        "q0": _shifted(*gt["q0"], 0.1, 1.0),  # within every threshold
        "q1": _shifted(*gt["q1"], 0.4, 1.0),  # misses 0.25 m
        "q2": _shifted(*gt["q2"], 0.1, 30.0),  # misses every rotation threshold
    }  # q3 missing: a miss everywhere
    result = evaluate_poses(estimates, gt)
    assert result["recall"] == {"0.25m,2deg": 0.25, "0.5m,5deg": 0.5, "5m,10deg": 0.5}
    assert result["precision"] == pytest.approx({"0.25m,2deg": 1 / 3, "0.5m,5deg": 2 / 3, "5m,10deg": 2 / 3})
    assert result["num_queries"] == 4 and result["num_localized"] == 3
    assert result["median_position_error"] == pytest.approx(0.1)
    assert result["median_rotation_error_deg"] == pytest.approx(1.0)
    assert result["errors"]["q2"]["rotation_deg"] == pytest.approx(30.0)


def test_nothing_localized(gt):
    result = evaluate_poses({}, gt, thresholds=((1.0, 1.0),))
    assert result["recall"] == {"1m,1deg": 0.0}
    assert math.isnan(result["median_position_error"]) and result["num_localized"] == 0


def test_empty_ground_truth_is_an_error():
    with pytest.raises(ValueError, match="no queries"):
        evaluate_poses({}, {})


def test_cli_prints_a_table_and_writes_json(gt, tmp_path, capsys):
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "poses.txt", {"q0": gt["q0"], "q1": _shifted(*gt["q1"], 1.0, 3.0)})
    status = main(["eval-loc", "--poses", str(tmp_path / "poses.txt"), "--gt", str(tmp_path / "gt.txt"),
                   "--thresholds", "0.25,2", "2,5", "--out", str(tmp_path / "eval.json")])
    assert status == 0
    printed = capsys.readouterr().out
    assert "0.25m,2deg" in printed and "localized 2/4" in printed
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["recall"] == {"0.25m,2deg": 0.25, "2m,5deg": 0.5}
    assert saved == evaluate_pose_files(tmp_path / "poses.txt", tmp_path / "gt.txt", thresholds=((0.25, 2), (2, 5)))


def test_strecha_cameras_follow_the_readme(strecha_dir):
    cameras, poses = read_strecha_cameras(strecha_dir / "gt_dense_cameras", ["0000.jpg"], max_side=1024)
    camera, (R, t) = cameras["0000.jpg"], poses["0000.jpg"]
    assert (camera.width, camera.height) == (1024, 683)
    assert camera.params[0] == pytest.approx(2759.48 / 3, rel=1e-6)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(-R.T @ t, [-7.28137, -7.57667, 0.204446], atol=1e-5)  # the centre C of the file


def _record(name, status, confidence, pose=None):
    record = {"name": name, "status": status, "confidence": confidence}
    if pose is not None:
        record["pose"] = [*rotmat_to_qvec(pose[0]), *pose[1]]
    return json.dumps(record) + "\n"


@pytest.fixture
def logged(gt, tmp_path):
    """q0 right (confidence 0.9), q1 6 m off (0.8), q2 right but rejected (0.3), q3 failed."""
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "poses.txt", {"q0": gt["q0"], "q1": _shifted(*gt["q1"], 6.0, 1.0)})
    (tmp_path / "poses.log.jsonl").write_text(
        _record("q0", "ok", 0.9) + _record("q1", "ok", 0.8) + _record("q2", "rejected", 0.3, gt["q2"])
        + _record("q3", "failed", 0.0)
    )
    return tmp_path


def test_rejected_queries_counted_and_the_curve_drawn(logged, capsys):
    assert main(["eval-loc", "--poses", str(logged / "poses.txt"), "--gt", str(logged / "gt.txt"),
                 "--curve", str(logged / "curve.png"), "--out", str(logged / "eval.json")]) == 0
    assert "localized 2/4 (1 rejected below the minimum confidence)" in capsys.readouterr().out
    saved = json.loads((logged / "eval.json").read_text())
    assert saved["num_rejected"] == 1 and saved["precision"]["5m,10deg"] == 0.5
    assert (logged / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_confidence_curve_over_written_and_rejected_poses(logged, gt):
    from supergf.io.text import read_poses

    curve = confidence_curves(read_log(logged / "poses.log.jsonl"), read_poses(logged / "poses.txt"), gt)["5m,10deg"]
    assert curve["confidence"].tolist() == [0.9, 0.8, 0.3]
    assert curve["precision"] == pytest.approx([1.0, 0.5, 2 / 3])
    assert curve["recall"] == pytest.approx([0.25, 0.25, 0.5])


def test_curve_without_a_log_names_the_missing_file(gt, tmp_path):
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "poses.txt", {"q0": gt["q0"]})
    with pytest.raises(FileNotFoundError, match="poses.log.jsonl: no localize log"):
        evaluate_pose_files(tmp_path / "poses.txt", tmp_path / "gt.txt", curve_path=tmp_path / "curve.png")


@pytest.mark.parametrize("poses, fragment", [
    ({"query/q0": (np.eye(3), np.zeros(3))}, "names no query of"),
    ({}, "holds no pose and no localize log"),
], ids=["no-common-name", "empty"])
def test_poses_naming_no_ground_truth_query_are_refused(gt, tmp_path, capsys, poses, fragment):
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "poses.txt", poses)
    status = main(["eval-loc", "--poses", str(tmp_path / "poses.txt"), "--gt", str(tmp_path / "gt.txt")])
    captured = capsys.readouterr()
    assert status == 2 and fragment in captured.err and "Traceback" not in captured.err
    assert "%" not in captured.out and "nan" not in captured.out
    if poses:
        assert "prepend_camera_name=True" in captured.err


def test_all_queries_failed_is_a_zero_recall_not_an_error(gt, tmp_path):
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "poses.txt", {})
    (tmp_path / "poses.log.jsonl").write_text("".join(json.dumps({"name": name, "status": "failed"}) + "\n" for name in gt))
    assert evaluate_pose_files(tmp_path / "poses.txt", tmp_path / "gt.txt")["recall"]["5m,10deg"] == 0.0


def test_rejection_table_replays_each_minimum_confidence(gt):
    """q0 right (0.95), q1 6 m off (0.8), q2 right but rejected (0.3), q3 failed, q4 right and
    confident but rejected for its map: no minimum writes it."""
    from supergf.eval.localization import rejection_table

    truth = {**gt, "q4": (np.eye(3), np.array([0.0, 0.0, 4.0]))}
    poses = {"q0": truth["q0"], "q1": _shifted(*truth["q1"], 6.0, 1.0)}
    records = [json.loads(line) for line in (
        _record("q0", "ok", 0.95) + _record("q1", "ok", 0.8) + _record("q2", "rejected", 0.3, truth["q2"])
        + _record("q3", "failed", 0.0) + _record("q4", "rejected", 0.99, truth["q4"])).splitlines()]
    records[1]["num_inliers"] = 40
    records[2]["reason"] = "confidence 0.300 < 0.65"
    records[4]["reason"] = "its 50 inliers' 3D points are seen by 2 database image(s) of the map"
    table = rejection_table(records, poses, truth, minima=(0.0, 0.65, 0.9))
    assert (table["threshold"], table["num_queries"], table["num_posed"]) == ("5m,10deg", 5, 4)
    rows = [(r["min_confidence"], r["written"], r["wrong"], r["rejected_right"]) for r in table["minima"]]
    assert rows == [(0.0, 3, 1, 1), (0.65, 2, 1, 2), (0.9, 1, 0, 2)]
    assert [r["precision"] for r in table["minima"]] == pytest.approx([200 / 3, 50.0, 100.0])
    assert [r["recall"] for r in table["minima"]] == pytest.approx([40.0, 20.0, 20.0])
    (wrong,) = table["minima"][1]["wrong_poses"]
    assert wrong["name"] == "q1" and wrong["num_inliers"] == 40 and wrong["confidence"] == 0.8
    assert (wrong["position"], wrong["rotation_deg"]) == pytest.approx((6.0, 1.0))
    assert table["minima"][2]["wrong_poses"] == []


def test_rejection_table_with_nothing_written_has_no_precision(gt):
    from supergf.eval.localization import rejection_table

    records = [json.loads(_record("q0", "rejected", 0.2, gt["q0"]))]
    (row,) = rejection_table(records, {}, gt, minima=(0.5,))["minima"]
    assert row["written"] == 0 and math.isnan(row["precision"]) and row["recall"] == 0.0 and row["rejected_right"] == 1
