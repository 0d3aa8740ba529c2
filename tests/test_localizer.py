"""`supergf.Localizer` end to end on a rendered town, with nothing from ../shared: procedural
textures, OpenCV SIFT, nn-ratio matching and the shipped `supergf-sparse-sift` head. The map and
the database descriptors come from `run_pipeline`; the Localizer must then give each query the
pose the pipeline's localize stage gave it, and that pose must be near the ground truth."""

from __future__ import annotations

import json
import re
import shutil

import h5py
import numpy as np
import pytest

from supergf.data.synthetic import render_town
from supergf.errors import SupergfError
from supergf.geometry import pose_error
from supergf.io.images import DENOISE_ABOVE, read_image
from supergf.io.text import read_cameras, read_poses
from supergf.pipeline import Localizer
from supergf.pipeline.config import RunConfig
from supergf.pipeline.steps import run_pipeline

SETTINGS = dict(frontend="sift", matcher="nn-ratio", global_preset="supergf-sparse-sift", top_k=5)
CONFIG = RunConfig.of(**SETTINGS)


@pytest.fixture(scope="module")
def mapped_town(tmp_path_factory):
    town = render_town("town-tiny", tmp_path_factory.mktemp("town") / "tiny", seed=0)
    out = tmp_path_factory.mktemp("pipeline")
    run_pipeline(db_dir=town / "images", db_poses_path=town / "db_poses.txt", cameras_path=town / "db_with_intrinsics.txt",
                 queries_dir=town / "images" / "query_day", out_dir=out,
                 query_cameras_path=_query_day_cameras(town, out), config=CONFIG)
    return town, out


def _unrecorded(features_path, tmp_path):
    """A copy of a features file without its producer, as another tool writes them: the localizer
    cannot check how it was made."""
    from supergf.io.h5 import PRODUCER_ATTR

    copy = tmp_path / f"unrecorded-{features_path.name}"
    shutil.copy(features_path, copy)
    with h5py.File(copy, "r+") as f:
        del f.attrs[PRODUCER_ATTR]
    return copy


def _query_day_cameras(town, out):
    """The day queries' cameras, named relative to the query folder as the pipeline names them."""
    lines = [line.removeprefix("query_day/") for line in (town / "queries_with_intrinsics.txt").read_text().splitlines()
             if line.startswith("query_day/")]
    path = out / "query-day-cameras.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_localizer_gives_the_pipeline_pose_near_the_ground_truth(mapped_town):
    town, out = mapped_town
    localizer = Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS), global_descriptors_path=out / "global-db.h5")
    staged, truth = read_poses(out / "poses.txt"), read_poses(town / "query_poses.txt")
    cameras = read_cameras(out / "query-day-cameras.txt")
    assert len(staged) >= 2  # of the 4 day queries (SIFT on procedural textures)
    for name, (R_stage, t_stage) in staged.items():
        result = localizer.localize(read_image(town / "images" / "query_day" / name), cameras[name], name=name)
        assert result.status == "ok" and result.num_inliers >= 12
        assert np.allclose(result.R, R_stage, atol=1e-6) and np.allclose(result.t, t_stage, atol=1e-4)
        metres, degrees = pose_error(result.R, result.t, *truth[f"query_day/{name}"])
        assert metres < 1.0 and degrees < 2.0


def test_localizer_refuses_half_a_retrieval_setup(mapped_town):
    from supergf.localization.inputs import LocalizationError

    _, out = mapped_town
    with pytest.raises(LocalizationError, match="global_preset and global_descriptors_path"):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(frontend="sift", global_preset="supergf-sparse-sift"))


@pytest.mark.parametrize("setting", [{"upscale_to": 16}, {"resize_max": 8}, {"max_keypoints": 0},
                                     {"denoise_above": -1.0}])
def test_localizer_refuses_the_image_settings_extract_refuses(mapped_town, setting):

    _, out = mapped_town
    key = next(iter(setting))
    with pytest.raises(SupergfError, match=f"{key} must be at least"):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(frontend="sift", **setting))


def test_localizer_refuses_a_frontend_of_another_descriptor_size(mapped_town, weights_dir, tmp_path):
    from supergf.localization.inputs import LocalizationError

    _, out = mapped_town  # the map's features are SIFT's, 128-d
    with pytest.raises(LocalizationError, match=r"other settings \(frontend[,:] "):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(frontend="xfeat", matcher="nn-ratio"))
    hloc_made = _unrecorded(out / "features-db.h5", tmp_path)  # another tool's file: the sizes say it
    with pytest.raises(LocalizationError, match=r"\[128\]-d, but frontend 'xfeat' gives 64-d"):
        Localizer(out / "model", hloc_made, RunConfig.of(frontend="xfeat", matcher="nn-ratio"))


@pytest.mark.parametrize("setting", [{"resize_max": 640}, {"max_keypoints": 1024}])
def test_localizer_refuses_local_feature_settings_other_than_the_maps(mapped_town, setting):
    from supergf.localization.inputs import LocalizationError

    _, out = mapped_town
    with pytest.raises(LocalizationError, match=f"other settings \\({next(iter(setting))}: "):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(**{**SETTINGS, **setting}),
                  global_descriptors_path=out / "global-db.h5")


def test_localizer_refuses_descriptors_made_in_another_precision(mapped_town):
    """The map's sparse SIFT head ran in `auto`'s precision; the other one describes queries otherwise."""
    from supergf.localization.inputs import LocalizationError
    from supergf.precision import resolve_precision

    _, out = mapped_town
    other = "fp32" if resolve_precision("auto") == "bf16" else "bf16"
    with pytest.raises(LocalizationError, match=r"global-db.h5: descriptors made with other settings \(precision: "):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS, precision=other),
                  global_descriptors_path=out / "global-db.h5")


def test_from_run_reads_every_setting_back_and_localizes_like_the_explicit_localizer(mapped_town):
    town, out = mapped_town
    recorded = json.loads((out / "run.json").read_text())
    assert recorded["config"]["extract"]["frontend"] == "sift" and recorded["config"]["retrieval"]["top_k"] == 5
    explicit = Localizer(out / "model", out / "features-db.h5", CONFIG, global_descriptors_path=out / "global-db.h5")
    from_run = Localizer.from_run(out)
    assert from_run.config == explicit.config
    name = sorted(read_cameras(out / "queries.txt"))[0]
    image = read_image(town / "images" / "query_day" / name)
    first, second = explicit.localize(image, None, name=name), from_run.localize(image, None, name=name)
    assert first.status == second.status and first.num_inliers == second.num_inliers
    assert Localizer.from_run(out, {"retrieval.top_k": 2}).config.retrieval.top_k == 2


@pytest.mark.parametrize("override", ["extract.resize_max=640", "extract.frontend=xfeat", "extract.precision=fp32"])
def test_from_run_refuses_an_override_of_what_the_features_mean(mapped_town, override):
    from supergf.localization.inputs import LocalizationError

    _, out = mapped_town
    with pytest.raises(LocalizationError, match=f"{override.split('=')[0]} set what the map's features mean"):
        Localizer.from_run(out, [override])


def test_from_run_of_a_folder_without_a_run_names_it(tmp_path):
    from supergf.pipeline.run import RunError

    with pytest.raises(RunError, match=f"{tmp_path}: no run.json"):
        Localizer.from_run(tmp_path)


def test_localizer_below_its_min_confidence_rejects_and_gives_no_pose(mapped_town):
    town, out = mapped_town
    staged = read_poses(out / "poses.txt")
    name = next(iter(staged))
    localizer = Localizer(out / "model", out / "features-db.h5", RunConfig.of(min_confidence=1.0, **SETTINGS),
                          global_descriptors_path=out / "global-db.h5")
    cameras = read_cameras(out / "query-day-cameras.txt")
    result = localizer.localize(read_image(town / "images" / "query_day" / name), cameras[name])
    assert result.status == "rejected" and result.R is None and result.t is None
    assert 0.0 < result.confidence < 1.0 and result.reason.startswith("confidence ")


def test_localizer_saves_its_approximate_index_once_and_reloads_it(mapped_town, caplog):
    _, out = mapped_town
    caplog.set_level("INFO")
    first = Localizer(out / "model", out / "features-db.h5", RunConfig.of(index="hnsw", **SETTINGS), global_descriptors_path=out / "global-db.h5")
    assert first.index.kind == "hnsw" and "built and saved" in caplog.text
    caplog.clear()
    again = Localizer(out / "model", out / "features-db.h5", RunConfig.of(index="hnsw", **SETTINGS), global_descriptors_path=out / "global-db.h5")
    assert "loaded from" in caplog.text and len(again.index) == len(first.index)
    with pytest.raises(ValueError, match="choose one of"):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(index="lsh", **SETTINGS), global_descriptors_path=out / "global-db.h5")


def test_localizer_picks_its_auto_index_for_one_query_at_a_time(mapped_town, caplog):
    _, out = mapped_town
    caplog.set_level("INFO")
    localizer = Localizer(out / "model", out / "features-db.h5", RunConfig.of(index="auto", **SETTINGS),
                          global_descriptors_path=out / "global-db.h5")
    size = len(localizer.db_names)
    assert f"index flat (auto for {size} database images, one query at a time)" in caplog.messages


def test_localizer_describes_a_query_at_its_heads_resolution_whatever_resize_max(mapped_town, tmp_path):
    from supergf.io.h5 import read_entry

    town, out = mapped_town
    localizer = Localizer(out / "model", _unrecorded(out / "features-db.h5", tmp_path), RunConfig.of(resize_max=160, **SETTINGS),
                          global_descriptors_path=out / "global-db.h5")
    seen = []
    localizer.retrieve = lambda image, passes: seen.append((image.shape[:2],
                                                            localizer.global_model.describe_passes(passes)[0])) or []
    name = localizer.db_names[0]
    image = read_image(town / "images" / name)
    assert max(image.shape[:2]) == 320  # town-tiny renders 320x240, supergf-sparse-sift's resolution
    localizer.localize(image, None, name=name)
    (shape, descriptor), = seen
    assert shape == (240, 320)  # the head's pass, not the 160 px one of the local features
    np.testing.assert_allclose(descriptor, read_entry(out / "global-db.h5", name)["global_descriptor"], atol=1e-5)


def test_localizer_refuses_descriptors_of_another_head_size(mapped_town, tmp_path):
    import shutil

    import h5py

    from supergf.localization.inputs import LocalizationError

    town, out = mapped_town
    stale = tmp_path / "global-db.h5"
    shutil.copy(out / "global-db.h5", stale)
    with h5py.File(stale, "a") as f:  # what a pipeline run before the head read its own 320 px pass recorded
        f.attrs["supergf_producer"] = f.attrs["supergf_producer"].replace("resize_max=320", "resize_max=1024")
    with pytest.raises(LocalizationError, match=r"global-db.h5: descriptors made with other settings \(resize_max: "):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS), global_descriptors_path=stale)


def test_localizer_refuses_descriptors_made_with_another_blur_rule_for_the_heads(mapped_town, tmp_path):
    import shutil

    import h5py

    from supergf.localization.inputs import LocalizationError

    town, out = mapped_town
    other = tmp_path / "global-db.h5"
    shutil.copy(out / "global-db.h5", other)
    with h5py.File(other, "a") as f:  # as an XFeat extraction records its heads' rule; this SIFT one has none
        f.attrs["supergf_producer"] = f.attrs["supergf_producer"].replace("; ", " head_denoise_above=4; ", 1)
    with pytest.raises(LocalizationError, match=r"descriptors made with other settings \(head_denoise_above: "):
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS), global_descriptors_path=other)


def test_localizer_reads_the_heads_passes_the_database_was_described_with(mapped_town, tmp_path):
    from supergf.features.extract import extract_features
    from supergf.io.h5 import read_entry
    from supergf.localization.inputs import LocalizationError

    town, out = mapped_town
    names = Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS), global_descriptors_path=out / "global-db.h5").db_names
    (tmp_path / "list.txt").write_text("".join(f"{n}\n" for n in names))
    scales = (1.0, 0.75)  # SIFT keeps town-tiny's 320 px frames as they are: the second pass is a 240 px one
    described = extract_features(town / "images", tmp_path / "f.h5", frontend="sift", image_list=tmp_path / "list.txt",
                                 global_preset=SETTINGS["global_preset"], global_out=tmp_path / "g.h5",
                                 global_scales=scales, progress=False).global_path
    with pytest.raises(LocalizationError, match=r"other settings \(resize_max: "):  # two passes, one asked for
        Localizer(out / "model", out / "features-db.h5", RunConfig.of(**SETTINGS), global_descriptors_path=described)
    localizer = Localizer(out / "model", out / "features-db.h5", RunConfig.of(global_scales=scales, **SETTINGS), global_descriptors_path=described)
    seen = []
    localizer.retrieve = lambda image, passes: seen.append(localizer.global_model.describe_passes(passes)[0]) or []
    localizer.localize(read_image(town / "images" / names[0]), None, name=names[0])
    np.testing.assert_allclose(seen[0], read_entry(described, names[0])["global_descriptor"], atol=1e-5)
    assert not np.allclose(seen[0], read_entry(out / "global-db.h5", names[0])["global_descriptor"], atol=1e-3)
    with pytest.raises(SupergfError, match="give global_preset"):
        RunConfig.of(frontend="sift", global_scales=scales)


@pytest.mark.parametrize("denoise_above", [DENOISE_ABOVE, 0])
def test_localizer_blurs_a_noisy_query(mapped_town, denoise_above, tmp_path):
    from supergf.io.images import denoised, noise_sigma

    town, out = mapped_town
    localizer = Localizer(out / "model", _unrecorded(out / "features-db.h5", tmp_path), RunConfig.of(denoise_above=denoise_above, **SETTINGS),
                          global_descriptors_path=_unrecorded(out / "global-db.h5", tmp_path))
    name = localizer.db_names[0]
    image = read_image(town / "images" / name)
    noisy = np.clip(image + np.random.default_rng(0).normal(0, 25, image.shape), 0, 255).astype(np.uint8)
    seen = []
    original = localizer.frontend.extract
    localizer.frontend.extract = lambda images, **kw: seen.extend(images) or original(images, **kw)
    result = localizer.localize(noisy, None, name=name)
    np.testing.assert_array_equal(seen[0], denoised(noisy, denoise_above))
    assert (seen[0] is noisy) == (denoise_above == 0)
    assert result.signals, result.reason  # a pose's confidence reads the noise before the blur, blurred or not
    assert result.signals["noise_sigma"] == pytest.approx(noise_sigma(noisy))


@pytest.fixture(scope="module")
def day_query(mapped_town):
    town, out = mapped_town
    name = sorted(read_poses(out / "poses.txt"))[0]
    return read_image(town / "images" / "query_day" / name), read_cameras(out / "query-day-cameras.txt")[name], name


def test_localizer_takes_gray_and_reversed_arrays_as_extract_takes_their_files(mapped_town, day_query):
    town, out = mapped_town
    image, camera, name = day_query
    localizer = Localizer(out / "model", out / "features-db.h5", CONFIG, global_descriptors_path=out / "global-db.h5")
    gray = image.mean(axis=2).astype(np.uint8)
    from_gray = localizer.localize(gray, camera, name=name)
    assert from_gray.status == "ok"
    assert localizer.localize(np.repeat(gray[..., None], 3, axis=2), camera, name=name).num_inliers == from_gray.num_inliers
    mirrored = localizer.localize(image[:, ::-1][:, ::-1], camera, name=name)  # a negative-stride view twice
    assert mirrored.status == "ok" and np.allclose(mirrored.t, localizer.localize(image, camera, name=name).t)


@pytest.mark.parametrize("make, fragment", [
    (lambda image: image.transpose(2, 0, 1), "transpose it to (H, W, 3)"),
    (lambda image: image[:0], "an empty array"),
    (lambda image: image.astype(np.float32), "give uint8"),
    (lambda image: image[:12, :16], "too small (16x12 px"),
    (lambda image: image[:6, :8], "too small (8x6 px"),
], ids=["chw", "empty", "float", "16x12", "8x6"])
def test_localizer_refuses_the_arrays_extract_refuses(mapped_town, day_query, make, fragment):
    from supergf.io.images import ImageReadError

    town, out = mapped_town
    image, camera, name = day_query
    localizer = Localizer(out / "model", out / "features-db.h5", RunConfig.of(frontend="sift", matcher="nn-ratio"))
    with pytest.raises(ImageReadError, match=re.escape(f"{name}: ") + ".*" + re.escape(fragment)):
        localizer.localize(make(image), None, name=name)


def test_localizer_refuses_global_descriptors_as_its_features(mapped_town):
    from supergf.localization.inputs import LocalizationError

    _, out = mapped_town
    with pytest.raises(LocalizationError, match="global-db.h5: holds no local features"):
        Localizer(out / "model", out / "global-db.h5", RunConfig.of(frontend="sift", matcher="nn-ratio"))


@pytest.mark.parametrize("top_k", [0, -3])
def test_a_top_k_below_one_is_refused_before_a_localizer_is_built(top_k):
    from supergf.errors import SupergfError

    with pytest.raises(SupergfError, match=f"top_k must be at least 1, got {top_k}"):
        RunConfig.of(**{**SETTINGS, "top_k": top_k})
