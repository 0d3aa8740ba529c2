"""The one-call pipeline on real photos with metric ground truth: Strecha fountain-P11, 8 images
mapped with their GT poses, 3 localized; errors must be within 0.25 m and 2 degrees."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from supergf.eval.localization import evaluate_poses, read_strecha_cameras
from supergf.io.images import read_image
from supergf.io.text import read_cameras, read_poses, write_cameras, write_poses
from supergf.pipeline import Localizer
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import log_path_for
from supergf.pipeline.config import RunConfig, RunConfigError
from supergf.pipeline.steps import run_pipeline

NAMES = [f"{i:04d}.jpg" for i in range(11)]
QUERIES = ["0002.jpg", "0005.jpg", "0008.jpg"]
DATABASE = [n for n in NAMES if n not in QUERIES]


def _xfeat_available() -> str | None:
    """Why XFeat + LighterGlue cannot run here, or None when they can."""
    if importlib.util.find_spec("supergf.features.xfeat") is None:
        return "supergf.features.xfeat is not importable"
    weights = os.environ.get("SUPERGF_WEIGHTS_DIR")
    if not weights or not (Path(weights) / "xfeat.pt").is_file():
        return "SUPERGF_WEIGHTS_DIR has no xfeat.pt"
    return None


def _link_images(source: Path, target: Path, names: list[str]) -> Path:
    target.mkdir(parents=True)
    for name in names:
        (target / name).symlink_to(source / name)
    return target


def _strecha_run(strecha_dir: Path, tmp_path: Path, *, with_query_cameras: bool, **options) -> tuple[dict, dict, Path]:
    cameras, poses = read_strecha_cameras(strecha_dir / "gt_dense_cameras", NAMES)
    write_cameras(tmp_path / "cameras.txt", {n: cameras[n] for n in DATABASE})
    write_cameras(tmp_path / "query-cameras.txt", {n: cameras[n] for n in QUERIES})
    write_poses(tmp_path / "db-poses.txt", {n: poses[n] for n in DATABASE})
    queries_dir = _link_images(strecha_dir / "images", tmp_path / "queries", QUERIES)
    (queries_dir / "broken.jpg").write_bytes(b"not a JPEG")  # an unreadable photo among the new ones
    (queries_dir / "my photo.jpg").write_bytes((queries_dir / QUERIES[0]).read_bytes())  # a name hloc cannot hold
    poses_path = run_pipeline(
        db_dir=_link_images(strecha_dir / "images", tmp_path / "db", DATABASE),
        db_poses_path=tmp_path / "db-poses.txt",
        cameras_path=tmp_path / "cameras.txt",
        queries_dir=queries_dir,
        query_cameras_path=tmp_path / "query-cameras.txt" if with_query_cameras else None,
        out_dir=tmp_path / "out",
        config=RunConfig.of(resize_max=1024, **options),
    )
    result = evaluate_poses(read_poses(poses_path), {n: poses[n] for n in QUERIES})
    log = [json.loads(line) for line in log_path_for(poses_path).read_text().splitlines()]
    print(json.dumps(result["errors"]))  # shown with -s; recorded in docs/localization.md
    return result, {record["name"]: record for record in log}, poses_path


def _assert_localized(result: dict, log: dict, poses_path: Path) -> None:
    assert result["num_localized"] == len(QUERIES)
    assert log["broken.jpg"]["status"] == "failed" and log["broken.jpg"]["reason"].startswith("unreadable image")
    assert "broken.jpg" not in read_poses(poses_path)
    assert log["my photo.jpg"]["status"] == "failed" and "white space" in log["my photo.jpg"]["reason"]
    for name, error in result["errors"].items():
        assert error["position"] < 0.25 and error["rotation_deg"] < 2.0, name
        assert log[name]["confidence"] > 0.99, name  # right poses of a real map: docs/localization.md
    assert result["recall"]["0.25m,2deg"] == 1.0


SIFT = dict(frontend="sift", matcher="nn-ratio", max_keypoints=4096)


@pytest.fixture(scope="module")
def sift_run(strecha_dir, tmp_path_factory):
    return _strecha_run(strecha_dir, tmp_path_factory.mktemp("strecha_sift"), with_query_cameras=True, **SIFT)


def test_sift_pipeline_localizes_held_out_images(sift_run):
    result, log, poses_path = sift_run
    _assert_localized(result, log, poses_path)
    assert all(log[n]["num_db_images"] == len(DATABASE) for n in QUERIES)  # exhaustive: no --global given


def test_localizer_gives_the_pose_of_the_localize_stage(sift_run, strecha_dir):
    _, _, poses_path = sift_run
    out = poses_path.parent
    localizer = Localizer.from_run(out)
    query_cameras = read_cameras(out / "queries.txt")
    stage_poses = read_poses(poses_path)
    for name in QUERIES[:2]:
        result = localizer.localize(read_image(strecha_dir / "images" / name), query_cameras[name], name=name)
        assert result.status == "ok"
        assert np.allclose(result.R, stage_poses[name][0], atol=1e-6)
        assert np.allclose(result.t, stage_poses[name][1], atol=1e-5)


@pytest.mark.slow
def test_sift_pipeline_without_query_intrinsics(strecha_dir, tmp_path):
    result, log, poses_path = _strecha_run(strecha_dir, tmp_path, with_query_cameras=False, **SIFT)
    _assert_localized(result, log, poses_path)
    for name in QUERIES:  # the focal length estimated from a 1.2 x 3072 px guess; GT is 2759.5 px
        assert abs(log[name]["camera"][3] - 2759.48) / 2759.48 < 0.02


@pytest.mark.slow  # about 2 min of CPU for LighterGlue on 52 pairs, several minutes on a shared machine
@pytest.mark.skipif(_xfeat_available() is not None, reason=f"SKIPPED LOUDLY: {_xfeat_available()}")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_xfeat_lighterglue_pipeline_localizes_held_out_images(strecha_dir, tmp_path, precision):
    result, log, poses_path = _strecha_run(
        strecha_dir, tmp_path, with_query_cameras=True, frontend="xfeat", matcher="lighterglue", precision=precision
    )
    _assert_localized(result, log, poses_path)


def test_global_retrieval_without_a_preset_is_refused():
    with pytest.raises(RunConfigError, match=r"needs extract.global_preset \(--global PRESET"):
        RunConfig.of(mode="global")
    with pytest.raises(RunConfigError, match="unknown retrieval mode 'random'"):
        RunConfig.of(mode="random")


def test_exhaustive_retrieval_refuses_large_sets(tmp_path, monkeypatch):
    import supergf.pipeline.steps as pipeline

    monkeypatch.setattr(pipeline, "MAX_EXHAUSTIVE_PAIRS", 5)
    write_poses(tmp_path / "db-poses.txt", {f"db{i}.jpg": (np.eye(3), np.zeros(3)) for i in range(3)})
    queries = tmp_path / "queries"
    queries.mkdir()
    for i in range(2):
        (queries / f"q{i}.jpg").write_bytes(b"")
    with pytest.raises(LocalizationError, match="2 x 3 pairs; give --global PRESET"):
        pipeline.run_pipeline(db_dir=tmp_path, db_poses_path=tmp_path / "db-poses.txt",
                              cameras_path=tmp_path / "c.txt", queries_dir=queries, out_dir=tmp_path / "out")
