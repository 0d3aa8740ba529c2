"""The synthetic town: exact geometry, labels, file layouts, resumability and realism (matching)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from supergf.cli.main import main as cli_main
from supergf.data.synthetic import PRESETS, correct_matches, fov_overlap, read_overlaps, render_town, transfer_points
from supergf.data.synthetic.conditions import CONDITIONS
from supergf.data.synthetic.geometry import quads
from supergf.data.synthetic.gl import GLRenderer
from supergf.data.synthetic.labels import LabelError, subsample_depth
from supergf.data.synthetic.renderer import TownRenderer
from supergf.data.synthetic.scene import TownLayout, build_town, parked_cars
from supergf.data.synthetic.textures import CATEGORIES, load_textures
from supergf.data.synthetic.town import SynthError, plan_shots
from supergf.data.synthetic.trajectories import intrinsics, look_at_pose
from supergf.features import get_frontend
from supergf.geometry import qvec_to_rotmat
from supergf.io.images import read_image
from supergf.io.text import read_cameras, read_poses, write_poses
from supergf.matching.nn import nn_match

SEED = 0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """town-tiny with procedural textures: geometry and files do not need ../shared (realism tests below do)."""
    return render_town("town-tiny", tmp_path_factory.mktemp("town") / "tiny", seed=SEED)


def load_depth(out: Path, name: str) -> np.ndarray:
    with np.load((out / "depth" / name).with_suffix(".npz")) as data:
        return data["depth"]


def poses_and_K(out: Path):
    poses = {**read_poses(out / "db_poses.txt"), **read_poses(out / "query_poses.txt")}
    camera = next(iter(read_cameras(out / "queries_with_intrinsics.txt").values()))
    return poses, camera.K()


# ---------------------------------------------------------------- exact pinhole rendering


def test_projection_convention_matches_pixel_centres():
    """A white square at z = 10 in front of an identity camera covers exactly the pixels whose
    centre projects inside it, and its depth is exactly 10."""
    width, height = 64, 48
    K = np.array([[50.0, 0, 31.3], [0, 50.0, 23.6], [0, 0, 1]])
    renderer = GLRenderer(width, height)
    try:
        white = renderer.texture(np.full((4, 4, 4), 255, np.uint8))
        square = quads([[-1.0, -0.6, 10.0]], [[2.0, 0, 0]], [[0, 1.2, 0]])
        uniforms = CONDITIONS["day"].uniforms(np.zeros((0, 3)))
        color, depth = renderer.render([renderer.mesh(square, white)], np.eye(3), np.zeros(3), K, uniforms)
    finally:
        renderer.release()
    v, u = np.mgrid[0:height, 0:width]
    x, y = (u - K[0, 2]) / K[0, 0] * 10, (v - K[1, 2]) / K[1, 1] * 10
    expected = (np.abs(x) < 1.0) & (np.abs(y) < 0.6)
    assert np.array_equal(depth > 0, expected)
    assert np.allclose(depth[expected], 10.0, atol=1e-4)
    assert color.shape == (height, width, 3)


def test_depth_reprojects_between_views_below_half_a_pixel(tiny):
    """Back-project pixels of one view with its depth, find them in a neighbouring view (inverse
    depth interpolated there, exact on planes) and project back: the round trip closes."""
    poses, K = poses_and_K(tiny)
    errors = []
    for a, b in (("db_day/00010.jpg", "db_day/00011.jpg"), ("db_day/00020.jpg", "query_day/00000.jpg")):
        depth0, depth1 = load_depth(tiny, a), load_depth(tiny, b)
        v, u = np.mgrid[2 : depth0.shape[0] - 2 : 3, 2 : depth0.shape[1] - 2 : 3]
        points = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        landed, visible = transfer_points(points, depth0, K, poses[a], depth1, K, poses[b])
        landed, points = landed[visible], points[visible]
        inverse = _bilinear(1.0 / np.where(depth1 > 0, depth1, np.inf), landed)
        back, ok = _back_project(landed, inverse, K, poses[b], poses[a])
        errors.append(np.linalg.norm(back - points, axis=1)[ok])
    errors = np.concatenate(errors)
    assert len(errors) > 2000
    assert np.median(errors) < 0.05
    assert np.mean(errors < 0.5) > 0.9  # the rest straddle depth edges in the second view


def _bilinear(grid: np.ndarray, points: np.ndarray) -> np.ndarray:
    x0, y0 = np.floor(points[:, 0]).astype(int), np.floor(points[:, 1]).astype(int)
    x0, y0 = np.clip(x0, 0, grid.shape[1] - 2), np.clip(y0, 0, grid.shape[0] - 2)
    fx, fy = points[:, 0] - x0, points[:, 1] - y0
    top = grid[y0, x0] * (1 - fx) + grid[y0, x0 + 1] * fx
    bottom = grid[y0 + 1, x0] * (1 - fx) + grid[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _back_project(points, inverse_depth, K, pose_from, pose_to):
    ok = np.isfinite(inverse_depth) & (inverse_depth > 0)
    z = 1.0 / np.where(ok, inverse_depth, 1.0)
    rays = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ np.linalg.inv(K).T
    world = (rays * z[:, None] - pose_from[1]) @ pose_from[0]
    cam = world @ pose_to[0].T + pose_to[1]
    return (cam @ K.T)[:, :2] / cam[:, 2:], ok


def test_look_at_pose_is_colmap_convention():
    R, t = look_at_pose(np.array([[3.0, 4.0, 1.5]]), np.array([np.pi / 2]), np.zeros(1), np.zeros(1))
    assert np.allclose(R[0] @ R[0].T, np.eye(3)) and np.isclose(np.linalg.det(R[0]), 1.0)
    assert np.allclose(R[0][2], [0, 1, 0], atol=1e-12)  # looks north (+y)
    assert np.allclose(R[0][1], [0, 0, -1], atol=1e-12)  # image y points down
    assert np.allclose(-R[0].T @ t[0], [3.0, 4.0, 1.5])


# ---------------------------------------------------------------- outputs and their formats


def test_output_layout_and_counts(tiny):
    manifest = json.loads((tiny / "manifest.json").read_text())
    spec = PRESETS["town-tiny"]
    assert manifest["complete"] and manifest["seed"] == SEED
    assert manifest["counts"] == {"database": spec.db_count, "queries": sum(n for _, n in spec.queries)}
    db, queries = read_poses(tiny / "db_poses.txt"), read_poses(tiny / "query_poses.txt")
    assert len(db) == 30 and len(queries) == 10
    assert {n.split("/")[0] for n in queries} == {"query_day", "query_dusk", "query_night"}
    for name in [*list(db)[:2], *queries]:
        assert read_image(tiny / "images" / name).shape == (240, 320, 3)
        depth = load_depth(tiny, name)
        assert depth.shape == (240, 320) and depth.dtype == np.float32 and (depth > 0).mean() > 0.3
    cameras = read_cameras(tiny / "queries_with_intrinsics.txt")
    assert set(cameras) == set(queries)
    assert all(c.model == "PINHOLE" and (c.width, c.height) == (320, 240) for c in cameras.values())


def test_poses_round_trip_and_match_the_colmap_model(tiny, tmp_path):
    db = read_poses(tiny / "db_poses.txt")
    again = read_poses(write_poses(tmp_path / "poses.txt", db))
    assert all(np.allclose(again[n][0], db[n][0], atol=1e-9) and np.allclose(again[n][1], db[n][1], atol=1e-9) for n in db)
    lines = (tiny / "sfm_db" / "images.txt").read_text().split("\n")[2:]
    image_lines, point_lines = lines[0::2][: len(db)], lines[1::2][: len(db)]
    assert all(line == "" for line in point_lines)
    for line in image_lines:
        fields = line.split()
        R, t = qvec_to_rotmat(np.array(fields[1:5], float)), np.array(fields[5:8], float)
        assert fields[8] == "1" and np.allclose(R, db[fields[9]][0], atol=1e-8) and np.allclose(t, db[fields[9]][1], atol=1e-8)
    camera = (tiny / "sfm_db" / "cameras.txt").read_text().splitlines()[1].split()
    assert camera[:4] == ["1", "PINHOLE", "320", "240"]
    assert [ln for ln in (tiny / "sfm_db" / "points3D.txt").read_text().splitlines() if not ln.startswith("#")] == []


def test_vpr_layout_names_carry_metric_positions(tiny):
    db, queries = read_poses(tiny / "db_poses.txt"), read_poses(tiny / "query_poses.txt")
    for folder, poses in (("database", db), ("queries", queries)):
        files = sorted((tiny / "vpr" / folder).glob("*.jpg"))
        assert len(files) == len(poses)
        centers = {tuple(np.round((-R.T @ t)[:2], 2)) for R, t in poses.values()}
        parsed = {(float(f.name.split("@")[1]), float(f.name.split("@")[2])) for f in files}
        assert parsed == centers
        assert all(f.name.endswith("@.jpg") and f.name.count("@") == 15 for f in files)


def test_rendering_again_reuses_and_other_settings_refuse(tiny):
    stamp = (tiny / "images" / "db_day" / "00000.jpg").stat().st_mtime_ns
    assert render_town("town-tiny", tiny, seed=SEED) == tiny
    assert (tiny / "images" / "db_day" / "00000.jpg").stat().st_mtime_ns == stamp
    with pytest.raises(SynthError, match="other settings"):
        render_town("town-tiny", tiny, seed=SEED + 1)
    with pytest.raises(SynthError, match="unknown preset"):
        render_town("town-huge", tiny)


def test_cli_reuses_a_complete_output_and_checks_size(tiny, capsys):
    assert cli_main(["synth", "--preset", "town-tiny", "--out", str(tiny), "--seed", str(SEED)]) == 0
    assert str(tiny) in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli_main(["synth", "--preset", "town-tiny", "--out", str(tiny), "--size", "640by480"])


def test_refuses_a_foreign_non_empty_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SynthError, match="no manifest"):
        render_town("town-tiny", tmp_path)


# ---------------------------------------------------------------- FoV-overlap labels


def _as_torch(depth, K, pose):
    return torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(pose[0]), torch.from_numpy(pose[1])


def test_overlap_with_itself_is_one(tiny):
    poses, K = poses_and_K(tiny)
    for name in ("db_day/00005.jpg", "query_night/00001.jpg"):
        depth, K_t, R, t = _as_torch(load_depth(tiny, name), K, poses[name])
        assert fov_overlap(depth, K_t, R, t, depth[None], K_t[None], R[None], t[None]).item() == pytest.approx(1.0)


def test_overlap_is_zero_facing_away_and_zero_without_surfaces():
    K = intrinsics(64, 48)
    wall = np.full((48, 64), 10.0, np.float32)
    (R0, t0), (R1, t1) = [
        (R[0], t[0]) for R, t in (look_at_pose(np.zeros((1, 3)), np.array([yaw]), np.zeros(1), np.zeros(1)) for yaw in (0.0, np.pi))
    ]
    query = _as_torch(wall, K, (R0, t0))
    db = [a[None] for a in _as_torch(wall, K, (R1, t1))]
    assert fov_overlap(*query, *db).item() == 0.0
    sky = _as_torch(np.zeros_like(wall), K, (R0, t0))
    assert fov_overlap(*sky, *[a[None] for a in query]).item() == 0.0
    empty = [torch.zeros((0, *a.shape)) for a in query]
    assert fov_overlap(*query, *empty).shape == (0,)


def test_overlap_is_symmetric_in_support_and_falls_with_distance(tiny):
    """Along a forward route the later view sees most of what the earlier one sees far ahead,
    while the earlier view's near ground is behind the later one: O(later, earlier) > O(earlier, later)."""
    poses, K = poses_and_K(tiny)
    names = [f"db_day/{i:05d}.jpg" for i in range(12)]  # 2.5 m apart along one route
    views = {n: _as_torch(*subsample_depth(load_depth(tiny, n), K, 2), poses[n]) for n in names}
    stacked = [torch.stack([views[n][k] for n in names]) for k in range(4)]
    matrix = torch.stack([fov_overlap(*views[n], *stacked) for n in names]).numpy()
    assert np.array_equal(matrix > 0, matrix.T > 0)
    both = np.minimum(matrix, matrix.T)
    assert np.median(np.diag(both, 1)) > 0.4 and np.diag(both, 1).mean() > 3 * np.diag(both, 8).mean()
    assert np.all(np.diag(matrix, -1) > np.diag(matrix, 1))


def test_overlap_file_reads_back_and_every_query_has_a_positive(tiny):
    labels = read_overlaps(tiny / "overlaps.npz")
    assert labels.query_names == list(read_poses(tiny / "query_poses.txt"))
    assert labels.db_names == list(read_poses(tiny / "db_poses.txt"))
    assert np.all((labels.overlap > 0) & (labels.overlap <= 1))
    dense = labels.matrix()
    assert dense.shape == (10, 30)
    assert (dense.max(axis=1) >= 0.5).mean() >= 0.8
    with pytest.raises(LabelError, match="supergf synth"):
        read_overlaps(tiny / "missing.npz")


# ---------------------------------------------------------------- scene, traversals, conditions


def test_queries_differ_from_the_database_but_stay_near_it():
    layout = TownLayout(*PRESETS["town-tiny"].blocks)
    database, queries = plan_shots(PRESETS["town-tiny"], layout, np.random.default_rng(SEED))
    db_centers = np.stack([-s.R.T @ s.t for s in database])
    q_centers = np.stack([-s.R.T @ s.t for s in queries])
    nearest = np.linalg.norm(q_centers[:, None] - db_centers[None], axis=2).min(axis=1)
    assert np.all(nearest < 8.0) and np.all(nearest > 0.01)
    db_heading = np.array([s.R[2] for s in database])
    q_heading = np.array([s.R[2] for s in queries])
    assert (q_heading @ db_heading.T).max(axis=1).min() < 1.0 - 1e-6  # no query repeats a database view


def test_procedural_textures_render_a_textured_town():
    rng = np.random.default_rng(SEED)
    library = load_textures(None, rng, per_category=2)
    assert set(library) == set(CATEGORIES) and all(t.dtype == np.uint8 and t.shape[2] == 4 for ts in library.values() for t in ts)
    counts = {c: len(v) for c, v in library.items()}
    layout = TownLayout(1, 1)
    town = build_town(layout, counts, rng)
    renderer = TownRenderer(town, library, 160, 120)
    try:
        renderer.set_dynamic(parked_cars(town, rng, occupancy=0.5, texture_counts=counts))
        R, t = look_at_pose(np.array([[10.0, -1.3, 1.6]]), np.array([0.0]), np.zeros(1), np.zeros(1))
        K = intrinsics(160, 120)
        image, depth = renderer.render(R[0], t[0], K, CONDITIONS["day"], rng)
        light = {c: renderer.radiance(R[0], t[0], K, CONDITIONS[c])[0].mean() for c in ("day", "dusk", "night")}
    finally:
        renderer.release()
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8 and image.std() > 20
    assert 0.3 < (depth > 0).mean() < 1.0  # buildings and ground below, sky above
    assert light["day"] > light["dusk"] > 3 * light["night"]  # before the sensor's gain and noise


# ---------------------------------------------------------------- distinct surfaces

# sha256 of the default town's scene (town-tiny's layout, procedural textures, seed 0): every
# material's vertices, the lamps, the parking spots and one traversal's cars, as rendered before
# distinct surfaces existed. Kept towns and caches depend on the default staying the same.
DEFAULT_SCENE_SHA256 = "06011250e29b4e8e0f4ad26ab13fded05419e2a27ba26613139b37fdb10e34f8"
DEFAULT_TEXTURES_SHA256 = "e0ef8475abe42341c718e65043ff3a1d7e574e2172d2917b14a0378b48ad8832"


def _tiny_scene(distinct_surfaces: bool = False):
    library = load_textures(None, np.random.default_rng([SEED, 1]), distinct_surfaces=distinct_surfaces)
    counts = {c: len(v) for c, v in library.items()}
    town = build_town(TownLayout(*PRESETS["town-tiny"].blocks), counts, np.random.default_rng([SEED, 2]), distinct_surfaces)
    return library, town, counts


def test_the_default_town_is_the_scene_it_always_was(tiny):
    library, town, counts = _tiny_scene()
    textures = hashlib.sha256(b"".join(image.tobytes() for category in sorted(library) for image in library[category]))
    scene = hashlib.sha256()
    cars = parked_cars(town, np.random.default_rng([SEED, 4, 0]), 0.5, counts)
    for material, vertices in [*sorted(town.vertices().items()), ("", town.parking), ("", town.lamps), *sorted(cars.items())]:
        scene.update(material.encode())
        scene.update(vertices.tobytes())
    assert textures.hexdigest() == DEFAULT_TEXTURES_SHA256
    assert scene.hexdigest() == DEFAULT_SCENE_SHA256
    assert "distinct_surfaces" not in json.loads((tiny / "manifest.json").read_text())  # the kept manifests' keys


def _uv_ranges(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv = vertices[:, 6:8].reshape(-1, 6, 2)
    return uv.min(axis=1), uv.max(axis=1)


def test_distinct_surfaces_show_each_texture_once_per_surface():
    """Walls, windows and cars show one crop inside their texture, ground tiles exactly one
    turned texture period; no two walls show the same crop of the same photo, cars have many
    textures, and each street has one solid centre line."""
    library, town, counts = _tiny_scene(distinct_surfaces=True)
    cars = parked_cars(town, np.random.default_rng([SEED, 4, 0]), 0.5, counts)
    meshes = {**town.vertices(), **{f"car {material}": vertices for material, vertices in cars.items()}}
    assert sum(material.startswith("car misc/") for material in meshes) > 4  # cars of many textures
    assert len(library["facade"]) == 64 and len(library["window"]) == 16
    crops = []
    for material, vertices in meshes.items():
        low, high = _uv_ranges(vertices)
        category = material.split("/")[0]
        if category in ("facade", "window", "car window", "car misc"):
            assert low.min() >= -1e-6 and high.max() <= 1 + 1e-6, material
            crops += [(material, *np.round(lo, 4), *np.round(hi, 4)) for lo, hi in zip(low, high)] if category == "facade" else []
        lawn = vertices[::6, 2] > 0.04  # the blocks' lawns; the grass to the horizon stays periodic
        if category in ("road", "ground") or category == "grass" and lawn.any():
            tiles = slice(None) if category != "grass" else lawn
            np.testing.assert_allclose((high - low)[tiles], 1.0, atol=1e-5, err_msg=material)
    assert len(set(crops)) == len(crops) > 100
    paint = meshes["paint/0"].reshape(-1, 6, 13)
    lengths = np.linalg.norm(paint[:, 1, :2] - paint[:, 0, :2], axis=1)
    assert np.sum(lengths > 1.0) == len(TownLayout(*PRESETS["town-tiny"].blocks).streets())  # one line a street; lamp heads are paint too


def test_distinct_surfaces_are_a_recorded_setting(tiny):
    with pytest.raises(SynthError, match="other settings"):
        render_town("town-tiny", tiny, seed=SEED, distinct_surfaces=True)


# ---------------------------------------------------------------- realism: matching under exact ground truth

MATCH_SIZE = (640, 480)  # the tiny town seen at the demo size, where SIFT finds enough keypoints
PAIRS = ((8, 9), (16, 17), (24, 25))  # neighbouring database poses, 2.5 m apart


@pytest.fixture(scope="module")
def view_pairs(textures_dir):
    """(image0 by day, depth0, pose0, {condition: (image1, depth1)}, pose1) of neighbouring views."""
    spec = PRESETS["town-tiny"]
    library = load_textures(textures_dir, np.random.default_rng([SEED, 1]))
    counts = {c: len(v) for c, v in library.items()}
    layout = TownLayout(*spec.blocks)
    town = build_town(layout, counts, np.random.default_rng([SEED, 2]))
    database, _ = plan_shots(spec, layout, np.random.default_rng([SEED, 3]))
    rng = np.random.default_rng(5)
    renderer = TownRenderer(town, library, *MATCH_SIZE)
    K = intrinsics(*MATCH_SIZE)
    pairs = []
    try:
        renderer.set_dynamic(parked_cars(town, rng, occupancy=0.5, texture_counts=counts))
        for i, j in PAIRS:
            a, b = database[i], database[j]
            image0, depth0 = renderer.render(a.R, a.t, K, CONDITIONS["day"], rng)
            seen = {c: renderer.render(b.R, b.t, K, CONDITIONS[c], rng) for c in ("day", "dusk", "night")}
            pairs.append((image0, depth0, (a.R, a.t), seen, (b.R, b.t)))
    finally:
        renderer.release()
    return K, pairs


def count_correct(frontend, K, pair, condition: str) -> int:
    """Mutual-NN matches of the pair under `condition` that the depth ground truth confirms (3 px)."""
    image0, depth0, pose0, seen, pose1 = pair
    image1, depth1 = seen[condition]
    f0, f1 = frontend.extract([image0, image1], max_keypoints=2048)
    matches, _ = nn_match(f0.descriptors, f1.descriptors, mutual=True)
    valid = (matches >= 0).numpy()
    p0, p1 = f0.keypoints.numpy()[valid], f1.keypoints.numpy()[matches.numpy()[valid]]
    return int(correct_matches(p0, p1, depth0, K, pose0, depth1, K, pose1, threshold_px=3.0).sum())


def _ladder(frontend, view_pairs) -> dict[str, list[int]]:
    K, pairs = view_pairs
    return {c: [count_correct(frontend, K, pair, c) for pair in pairs] for c in ("day", "dusk", "night")}


def test_sift_matches_day_views_and_night_is_much_harder_than_dusk(view_pairs):
    ladder = _ladder(get_frontend("sift"), view_pairs)
    assert min(ladder["day"]) >= 100, ladder
    assert sum(ladder["day"]) > sum(ladder["dusk"]) > sum(ladder["night"]), ladder
    assert sum(ladder["night"]) < 0.5 * sum(ladder["dusk"]), ladder


def test_xfeat_matches_day_views_and_night_is_much_harder_than_dusk(view_pairs, weights_dir):
    try:
        frontend = get_frontend("xfeat")
    except ModuleNotFoundError as err:
        pytest.skip(f"SKIPPED: the xfeat frontend does not import yet ({err})")
    ladder = _ladder(frontend, view_pairs)
    assert min(ladder["day"]) >= 100, ladder
    assert sum(ladder["day"]) > sum(ladder["dusk"]) > sum(ladder["night"]), ladder
    assert sum(ladder["night"]) < 0.5 * sum(ladder["dusk"]), ladder


def test_cli_presets_are_the_library_presets():
    from supergf.cli.synth import PRESET_NAMES

    assert set(PRESET_NAMES) == set(PRESETS)


def test_correct_matches_of_no_matches_is_empty():
    K = intrinsics(64, 48)
    pose = (np.eye(3), np.zeros(3))
    wall = np.full((48, 64), 5.0, np.float32)
    assert correct_matches(np.zeros((0, 2)), np.zeros((0, 2)), wall, K, pose, wall, K, pose).shape == (0,)
    same = np.array([[10.0, 20.0], [30.0, 7.0]])
    assert correct_matches(same, same, wall, K, pose, wall, K, pose).all()


def test_the_cli_offers_every_town_preset():
    from supergf.cli.synth import PRESET_NAMES

    assert PRESET_NAMES == tuple(PRESETS)


def test_synth_offers_every_town_preset():
    from supergf.cli.synth import PRESET_NAMES

    assert set(PRESET_NAMES) == set(PRESETS)
