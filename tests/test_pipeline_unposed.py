"""The pipeline on unposed, uncalibrated database photos: SfM builds the map (poses and intrinsics),
the queries are localized in it, and `eval-loc --align` takes them to the ground truth's frame."""

from __future__ import annotations

import time

import pytest

from supergf.pipeline.config import RunConfig
from supergf.data.synthetic import render_town
from supergf.eval.localization import evaluate_pose_files, read_strecha_cameras
from supergf.io.text import read_cameras, read_poses, write_cameras, write_poses
from supergf.pipeline.steps import run_pipeline

SIFT = dict(frontend="sift", matcher="nn-ratio", max_keypoints=4096)
NAMES = [f"{i:04d}.jpg" for i in range(11)]
QUERIES = ["0003.jpg", "0007.jpg"]
DATABASE = [n for n in NAMES if n not in QUERIES]


def _link_images(source, target, names):
    target.mkdir(parents=True)
    for name in names:
        (target / name).symlink_to(source / name)
    return target


def test_strecha_unposed_uncalibrated_pipeline_localizes_within_a_quarter_metre(strecha_dir, tmp_path):
    """9 database photos without poses or intrinsics (no EXIF: COLMAP's 1.2 x 3072 px prior; GT f =
    2759.5 px), 2 queries; after the alignment every query is within 0.25 m and 2 degrees."""
    _, poses = read_strecha_cameras(strecha_dir / "gt_dense_cameras", NAMES)
    gt = write_poses(tmp_path / "gt.txt", {n: poses[n] for n in QUERIES})
    db_gt = write_poses(tmp_path / "db-gt.txt", {n: poses[n] for n in DATABASE})
    start = time.perf_counter()
    poses_path = run_pipeline(db_dir=_link_images(strecha_dir / "images", tmp_path / "db", DATABASE),
                              queries_dir=_link_images(strecha_dir / "images", tmp_path / "queries", QUERIES),
                              out_dir=tmp_path / "out", config=RunConfig.of(resize_max=1024, **SIFT))
    result = evaluate_pose_files(poses_path, gt, align_path=tmp_path / "out" / "model" / "db-poses.txt",
                                 align_gt_path=db_gt)
    cameras = read_cameras(tmp_path / "out" / "model" / "db-cameras.txt")
    print(f"{time.perf_counter() - start:.0f} s", result["alignment"], result["errors"],
          {n: c.params.tolist() for n, c in cameras.items()})
    assert sorted(cameras) == DATABASE  # every database image registered
    assert all(abs(c.params[0] - 2759.48) / 2759.48 < 0.01 for c in cameras.values())  # refined from 3686 px
    assert result["num_queries"] == len(QUERIES) and result["alignment"]["num_used"] == len(DATABASE)
    assert result["alignment"]["residual_rms"] < 0.05
    assert result["recall"]["0.25m,2deg"] == 1.0, result["errors"]


@pytest.mark.slow  # 70-200 s on a shared 2-core machine: SIFT on 30 images upscaled to 640 px, 435 pairs
def test_rendered_town_unposed_uncalibrated_pipeline_maps_and_localizes(tmp_path):
    """The 30 database images of town-tiny with neither poses nor intrinsics (GT f = 228.5 px, the
    prior 384 px) and the 4 day queries: SfM maps the street, its focal length moves from the prior
    towards the truth, and queries localize. 320x240 renders of a street corner make a weak SfM that
    varies between runs with pycolmap's threads (docs/localization.md), so the accuracy after
    `--align` is measured on Strecha, not asserted here."""
    town = render_town("town-tiny", tmp_path / "town", seed=0)
    queries = tmp_path / "queries"
    queries.mkdir()
    for image in sorted((town / "images" / "query_day").iterdir()):
        (queries / f"q{image.name}").symlink_to(image)  # a query named like a database image would collide
    poses_path = run_pipeline(db_dir=town / "images" / "db_day", queries_dir=queries, out_dir=tmp_path / "out",
                              config=RunConfig.of(frontend="sift", matcher="nn-ratio", upscale_to=640,
                                                  max_keypoints=4096))
    cameras = read_cameras(tmp_path / "out" / "model" / "db-cameras.txt")
    assert len(cameras) >= 15 and sorted(read_poses(tmp_path / "out" / "model" / "db-poses.txt")) == sorted(cameras)
    assert all(abs(c.params[0] - 228.5) < 0.5 * (384.0 - 228.5) for c in cameras.values())
    assert len(read_poses(poses_path)) >= 2


def _route_split(town, tmp_path, count: int = 30):
    """The first `count` images of the town's database route: every fifth (2, 7, ...) a query named
    q<name>, the others the database; their ground-truth poses."""
    gt = read_poses(town / "db_poses.txt")
    names = [f"{i:05d}.jpg" for i in range(count)]
    queries = names[2::5]
    route = town / "images" / "db_day"
    db_dir = _link_images(route, tmp_path / "db", [n for n in names if n not in queries])
    (tmp_path / "q").mkdir()
    for name in queries:
        (tmp_path / "q" / f"q{name}").symlink_to(route / name)
    db_gt = write_poses(tmp_path / "gt-db.txt", {n: gt[f"db_day/{n}"] for n in names if n not in queries})
    query_gt = write_poses(tmp_path / "gt-q.txt", {f"q{n}": gt[f"db_day/{n}"] for n in queries})
    return db_dir, tmp_path / "q", db_gt, query_gt


@pytest.fixture(scope="module")
def distinct_street(textures_dir, tmp_path_factory):
    """The demo town's first 30 route images rendered with distinct surfaces (no facade, ground or
    car texture repeats at a fixed period), split by `_route_split`, with their intrinsics."""
    root = tmp_path_factory.mktemp("street")
    town = render_town("town-small", root / "town", seed=0, textures=textures_dir, distinct_surfaces=True)
    db_dir, queries_dir, db_gt, query_gt = _route_split(town, root)
    cameras = read_cameras(town / "db_with_intrinsics.txt")
    db_cameras = write_cameras(root / "db-cameras.txt", {n: cameras[f"db_day/{n}"] for n in read_poses(db_gt)})
    return db_dir, queries_dir, db_gt, query_gt, db_cameras


def _street_run(street, out_dir, cameras_path=None):
    db_dir, queries_dir, db_gt, query_gt, _ = street
    config = RunConfig.of(global_preset="supergf-pair-xfeat", top_k=5).with_overrides(
        {"mapping.pairs": "sequential", "mapping.neighbours": 6})
    poses_path = run_pipeline(db_dir=db_dir, queries_dir=queries_dir, out_dir=out_dir, config=config,
                              cameras_path=cameras_path)
    assert len(read_poses(out_dir / "model" / "db-poses.txt")) == 24
    result = evaluate_pose_files(poses_path, query_gt, align_path=out_dir / "model" / "db-poses.txt",
                                 align_gt_path=db_gt)
    print(result["alignment"], result["recall"], result["errors"])
    assert result["num_queries"] == 6 and result["recall"]["0.5m,5deg"] == 1.0, result["errors"]
    return result


@pytest.mark.slow  # 89 s on the 2-core machine at load 1 to 3: the render, XFeat + LighterGlue on 30 images, 153 pairs
def test_town_street_without_repeats_unposed_localizes_within_a_quarter_metre(distinct_street, tmp_path):
    """24 images along one street of the demo town rendered with distinct surfaces, without poses or
    intrinsics, matched each with its next 6 by name: every image registers, and after the
    alignment every query is within 0.5 m / 5 degrees and half of them (measured: 3 of 6) within
    0.25 m / 2 degrees, against 1 of 6 with the repeating default textures. What is left is the
    along-street compression of the map's ends (docs/localization.md)."""
    result = _street_run(distinct_street, tmp_path / "out")
    assert result["recall"]["0.25m,2deg"] >= 0.5, result["errors"]


@pytest.mark.slow  # about 60 s after the render above
def test_town_street_with_known_intrinsics_is_mapped_from_a_narrow_first_pair(distinct_street, tmp_path, caplog):
    """The same street with its true intrinsics given: walking forward, no image pair is seen at
    COLMAP's 16 degrees, so incremental SfM starts from a narrower pair (8 or 4 degrees in the runs
    measured, `INIT_TRI_ANGLES_DEG`; before, it made no model at all), with a warning; measured: 5
    of 6 queries within 0.25 m / 2 degrees."""
    result = _street_run(distinct_street, tmp_path / "out", cameras_path=distinct_street[4])
    assert result["recall"]["0.25m,2deg"] >= 0.8, result["errors"]
    assert "no first image pair seen at 16 degrees or more; it started from a pair at" in caplog.text
