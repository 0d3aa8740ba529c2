"""The match stage on a real photo and its warp by a known homography, plus the edge cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from supergf.io.h5 import H5Reader, H5Writer, ProducerMismatchError
from supergf.io.images import read_image, resize_max
from supergf.io.text import write_pairs
from supergf.matching.match import MatchError, match_features, names_to_pair

# A mild viewpoint change: rotation, scale, shear and some perspective.
HOMOGRAPHY = np.array([[0.92, -0.18, 60.0], [0.14, 0.95, 10.0], [1.2e-4, -0.6e-4, 1.0]])
TRUE_MATCH_PX = 3.0


@pytest.fixture(scope="module")
def image_pair(strecha_dir):
    """A 640-px fountain photo and its warp by HOMOGRAPHY, RGB uint8."""
    image = resize_max(read_image(strecha_dir / "images" / "0005.jpg"), 640)
    h, w = image.shape[:2]
    return image, cv2.warpPerspective(image, HOMOGRAPHY, (w, h))


def write_features(path, features: dict[str, dict]) -> None:
    with H5Writer(path) as writer:
        for name, datasets in features.items():
            writer.add(name, datasets)


def true_match_fraction(feats0: dict, feats1: dict, matches0: np.ndarray) -> tuple[float, int]:
    """Precision of the matches under HOMOGRAPHY, and their number."""
    valid = matches0 >= 0
    points0 = feats0["keypoints"][valid].astype(np.float64)
    points1 = feats1["keypoints"][matches0[valid]]
    projected = cv2.perspectiveTransform(points0[None], HOMOGRAPHY)[0]
    errors = np.linalg.norm(projected - points1, axis=1)
    return float(np.mean(errors < TRUE_MATCH_PX)) if len(errors) else 0.0, int(valid.sum())


def run_pair(tmp_path, feats0: dict, feats1: dict, matcher: str) -> np.ndarray:
    write_features(tmp_path / "features.h5", {"a/0.jpg": feats0, "b/1.jpg": feats1})
    write_pairs(tmp_path / "pairs.txt", [("a/0.jpg", "b/1.jpg")])
    out = match_features(tmp_path / "pairs.txt", tmp_path / "features.h5", tmp_path / "matches.h5", matcher=matcher)
    with H5Reader(out) as reader:
        return reader.get(names_to_pair("a/0.jpg", "b/1.jpg"), "matches0")


def frontend_or_skip(name: str):
    from supergf.features import get_frontend

    try:
        return get_frontend(name)
    except ModuleNotFoundError as err:
        pytest.skip(f"SKIPPED LOUDLY: the {name} frontend is not available ({err})")


# Thresholds sit below what was measured on this pair with 1024 keypoints (docs/retrieval.md):
# SIFT nn-mutual 642 matches, 92% true; SIFT nn-ratio 586, 98%; ALIKED+LightGlue 853, 98.5%;
# XFeat+LighterGlue 410, 95.6%.
@pytest.mark.parametrize(
    "matcher, frontend, min_count, min_precision",
    [
        ("nn-mutual", "sift", 400, 0.85),
        ("nn-ratio", "sift", 400, 0.93),
        ("lightglue", "aliked", 600, 0.95),
        ("lighterglue", "xfeat", 300, 0.9),
    ],
)
def test_matchers_find_true_correspondences(tmp_path, image_pair, request, matcher, frontend, min_count, min_precision):
    if "glue" in matcher:
        request.getfixturevalue("weights_dir")
    extractor = frontend_or_skip(frontend)
    feats0, feats1 = (f.to_hloc() for f in extractor.extract(list(image_pair), max_keypoints=1024))
    matches0 = run_pair(tmp_path, feats0, feats1, matcher)
    precision, count = true_match_fraction(feats0, feats1, matches0)
    assert count >= min_count, f"{matcher} on {frontend}: only {count} matches"
    assert precision >= min_precision, f"{matcher} on {frontend}: {precision:.3f} of {count} matches are true"


@pytest.mark.parametrize("name", ["lightglue", "lighterglue"])
def test_lightglue_loads_every_weight_strictly(weights_dir, name):
    from supergf.matching.lightglue import PRESETS, LightGlueMatcher
    from supergf.weights import load_state_dict

    glue = LightGlueMatcher.from_pretrained(name)
    preset = PRESETS[name]
    stored = load_state_dict(weights_dir / preset.weights)
    loaded = glue.model.state_dict()
    matcher_keys = [k for k in stored if k.startswith(preset.state_prefix)]
    assert len(matcher_keys) == len(loaded) - 1  # all but the derived confidence_thresholds
    assert all(np.array_equal(loaded[k[len(preset.state_prefix):]], stored[k]) for k in matcher_keys)
    assert not glue.model.training


def test_lightglue_rejects_a_checkpoint_of_the_other_network(tmp_path, weights_dir):
    from supergf.matching.lightglue import LightGlueMatcher
    from supergf.weights import WeightsError

    with pytest.raises(WeightsError, match="does not fit"):
        LightGlueMatcher.from_pretrained("lightglue", weights=weights_dir / "xfeat-lighterglue.pt")


def test_lightglue_rejects_wrong_descriptor_size(weights_dir, rng):
    from supergf.matching.lightglue import LightGlueMatcher

    glue = LightGlueMatcher.from_pretrained("lighterglue")
    keypoints = rng.uniform(0, 100, size=(10, 2))
    with pytest.raises(ValueError, match="64-d"):
        glue.match(keypoints, rng.normal(size=(10, 128)), (100, 100), keypoints, rng.normal(size=(10, 128)), (100, 100))


def empty_features(dim: int = 128) -> dict[str, np.ndarray]:
    return {
        "keypoints": np.zeros((0, 2), np.float32),
        "descriptors": np.zeros((dim, 0), np.float32),
        "scores": np.zeros(0, np.float32),
        "image_size": np.array([640, 480]),
    }


@pytest.mark.parametrize("matcher", ["nn-mutual", "nn-ratio", "lighterglue"])
def test_zero_keypoints_on_either_side(tmp_path, rng, request, matcher):
    if "glue" in matcher:
        request.getfixturevalue("weights_dir")
    dim = 64 if matcher == "lighterglue" else 128
    some = {
        "keypoints": rng.uniform(0, 400, size=(20, 2)).astype(np.float32),
        "descriptors": rng.normal(size=(dim, 20)).astype(np.float32),
        "scores": np.ones(20, np.float32),
        "image_size": np.array([640, 480]),
    }
    write_features(tmp_path / "f.h5", {"empty.jpg": empty_features(dim), "some.jpg": some})
    write_pairs(tmp_path / "pairs.txt", [("empty.jpg", "some.jpg"), ("some.jpg", "empty.jpg")])
    out = match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5", matcher=matcher)
    with H5Reader(out) as reader:
        assert reader.get(names_to_pair("empty.jpg", "some.jpg"), "matches0").shape == (0,)
        # (some, empty) is the reverse of a done pair: it is not matched again
        assert names_to_pair("some.jpg", "empty.jpg") not in reader


def test_zero_keypoints_against_zero_keypoints(tmp_path):
    write_features(tmp_path / "f.h5", {"a.jpg": empty_features(), "b.jpg": empty_features()})
    write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    out = match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    with H5Reader(out) as reader:
        assert reader.get(names_to_pair("a.jpg", "b.jpg"), "matching_scores0").shape == (0,)


def random_features(rng, count: int, dim: int = 32) -> dict[str, np.ndarray]:
    return {
        "keypoints": rng.uniform(0, 100, size=(count, 2)).astype(np.float32),
        "descriptors": rng.normal(size=(dim, count)).astype(np.float32),
        "scores": np.ones(count, np.float32),
        "image_size": np.array([100, 100]),
    }


def test_resume_skips_done_pairs_and_deduplicates(tmp_path, rng, monkeypatch):
    names = [f"dir/{i}.jpg" for i in range(4)]
    write_features(tmp_path / "f.h5", {n: random_features(rng, 30) for n in names})
    write_pairs(tmp_path / "first.txt", [(names[0], names[1]), (names[0], names[2])])
    match_features(tmp_path / "first.txt", tmp_path / "f.h5", tmp_path / "m.h5")

    import supergf.matching.match as stage

    matched = []
    real = stage.nn_match
    monkeypatch.setattr(stage, "nn_match", lambda *a, **k: matched.append(1) or real(*a, **k))
    all_pairs = [(names[0], names[1]), (names[2], names[0]), (names[0], names[3]), (names[3], names[0])]
    write_pairs(tmp_path / "all.txt", all_pairs)
    out = match_features(tmp_path / "all.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    assert len(matched) == 1  # only (0, 3): (0, 1) and (2, 0) were done, (3, 0) is (0, 3) reversed
    with H5Reader(out) as reader:
        assert reader.get(names_to_pair(names[0], names[3]), "matches0").shape == (30,)
        assert len(reader.names()) == 3


def test_separate_database_features_and_errors(tmp_path, rng):
    write_features(tmp_path / "q.h5", {"q.jpg": random_features(rng, 10)})
    write_features(tmp_path / "db.h5", {"d.jpg": random_features(rng, 12), "wide.jpg": random_features(rng, 5, 64)})
    write_pairs(tmp_path / "pairs.txt", [("q.jpg", "d.jpg")])
    out = match_features(tmp_path / "pairs.txt", tmp_path / "q.h5", tmp_path / "m.h5", features_db_path=tmp_path / "db.h5")
    with H5Reader(out) as reader:
        assert reader.get(names_to_pair("q.jpg", "d.jpg"), "matches0").max() < 12
    write_pairs(tmp_path / "wide.txt", [("q.jpg", "wide.jpg")])
    with pytest.raises(MatchError, match="32-d.*64-d"):
        match_features(tmp_path / "wide.txt", tmp_path / "q.h5", tmp_path / "m2.h5", features_db_path=tmp_path / "db.h5")
    write_pairs(tmp_path / "missing.txt", [("q.jpg", "nope.jpg")])
    with pytest.raises(MatchError, match="nope.jpg"):
        match_features(tmp_path / "missing.txt", tmp_path / "q.h5", tmp_path / "m3.h5", features_db_path=tmp_path / "db.h5")


def test_a_matcher_failing_on_a_pair_names_the_pair(tmp_path, rng, monkeypatch):
    from supergf.errors import SupergfError
    from supergf.matching import match as stage

    def failing_pair(first, second):
        raise SupergfError("this matcher cannot match these two")

    monkeypatch.setattr(stage, "make_matcher", lambda *a, **k: stage.PairMatcher(lambda feats: feats, failing_pair))
    write_features(tmp_path / "f.h5", {"a.jpg": random_features(rng, 10), "b.jpg": random_features(rng, 12)})
    write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    with pytest.raises(MatchError, match=r"f\.h5, pair \(a\.jpg, b\.jpg\): this matcher cannot match these two"):
        match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")


@pytest.mark.parametrize("count", [0, 1, 3, 8, 10, 17])
def test_batches_keep_order_and_spread_evenly_over_the_workers(count):
    from supergf.matching.match import PAIRS_PER_BATCH, _batches

    batches = _batches(list(range(count)), PAIRS_PER_BATCH, 2)
    assert [item for batch in batches for item in batch] == list(range(count))
    sizes = [len(batch) for batch in batches]
    assert all(sizes) and max(sizes, default=0) <= PAIRS_PER_BATCH and max(sizes, default=0) - min(sizes, default=0) <= 1
    assert len(batches) % 2 == 0 or len(batches) == count


def test_a_batch_matcher_gives_each_pair_its_result_and_a_failing_pair_is_named(tmp_path, rng, monkeypatch):
    """match_pairs hands a matcher with a `batch` its pairs in batches; when a batch fails, the pair
    that fails is named."""
    from supergf.errors import SupergfError
    from supergf.matching import match as stage

    nn = stage.make_matcher("nn-mutual")
    seen = []

    def batch(prepared):
        seen.append(len(prepared))
        return [nn.pair(*pair) for pair in prepared]

    monkeypatch.setattr(stage, "make_matcher", lambda *a, **k: stage.PairMatcher(nn.prepare, nn.pair, batch))
    names = [f"{i}.jpg" for i in range(6)]
    features = {n: random_features(rng, 20 + i) for i, n in enumerate(names)}
    write_features(tmp_path / "f.h5", features)
    pairs = [(names[0], n) for n in names[1:]]
    write_pairs(tmp_path / "pairs.txt", pairs)
    out = match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    assert sum(seen) == len(pairs) and max(seen) > 1
    with H5Reader(out) as reader:
        for n0, n1 in pairs:
            expected = nn(features[n0], features[n1])[0]
            assert np.array_equal(reader.get(names_to_pair(n0, n1), "matches0"), expected)

    def failing_pair(first, second):
        if len(second) == 23:
            raise SupergfError("this matcher cannot match these two")
        return nn.pair(first, second)

    def failing_batch(prepared):
        return [failing_pair(*pair) for pair in prepared]

    monkeypatch.setattr(stage, "make_matcher",
                        lambda *a, **k: stage.PairMatcher(lambda f: stage._descriptors(f), failing_pair, failing_batch))
    with pytest.raises(MatchError, match=r"pair \(0\.jpg, 3\.jpg\): this matcher cannot match these two"):
        match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m2.h5")


def test_matches_of_features_extracted_another_way_are_refused(tmp_path, rng):
    names = ["a.jpg", "b.jpg"]
    with H5Writer(tmp_path / "f.h5", producer="sift max_keypoints=30") as writer:
        for name in names:
            writer.add(name, random_features(rng, 30))
    write_pairs(tmp_path / "pairs.txt", [tuple(names)])
    match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")  # same features: resumes
    with pytest.raises(ProducerMismatchError, match="m.h5"):
        match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5", matcher="nn-ratio")
    (tmp_path / "f.h5").unlink()
    with H5Writer(tmp_path / "f.h5", producer="sift max_keypoints=10") as writer:
        for name in names:
            writer.add(name, random_features(rng, 10))
    with pytest.raises(ProducerMismatchError, match="m.h5"):  # its indices point into the old keypoints
        match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")


def test_pairs_another_tool_appended_are_not_resumed_as_ours(tmp_path, rng):
    """hloc appending to a supergf matches file keeps its producer attribute; the entries digest
    the writer recorded no longer matches, so the resume refuses instead of trusting those pairs."""
    import h5py

    names = ["a.jpg", "b.jpg", "c.jpg"]
    write_features(tmp_path / "f.h5", {n: random_features(rng, 20) for n in names})
    write_pairs(tmp_path / "pairs.txt", [("a.jpg", "b.jpg")])
    match_features(tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    with h5py.File(tmp_path / "m.h5", "a") as f:  # as hloc's match_features appends
        f.create_group(names_to_pair("a.jpg", "c.jpg")).create_dataset("matches0", data=np.zeros(20, np.int32))
    write_pairs(tmp_path / "all.txt", [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg")])
    with pytest.raises(ProducerMismatchError, match=r"m\.h5 holds 2 entries, not the set .* recorded writing"):
        match_features(tmp_path / "all.txt", tmp_path / "f.h5", tmp_path / "m.h5")


def test_a_resume_in_another_precision_is_refused(tmp_path, rng, weights_dir):
    """bf16 matches are recorded as such; fp32 keeps the producer of the files made before the setting."""
    names = ["a.jpg", "b.jpg"]
    with H5Writer(tmp_path / "f.h5", producer="xfeat") as writer:
        for name in names:
            writer.add(name, random_features(rng, 40, dim=64))
    write_pairs(tmp_path / "pairs.txt", [tuple(names)])
    args = (tmp_path / "pairs.txt", tmp_path / "f.h5", tmp_path / "m.h5")
    match_features(*args, matcher="lighterglue", precision="bf16")
    with H5Reader(tmp_path / "m.h5") as reader:
        assert reader.producer == "lighterglue precision=bf16 on [xfeat]"
    match_features(*args, matcher="lighterglue", precision="bf16")  # same precision: resumes
    with pytest.raises(ProducerMismatchError, match="m.h5"):
        match_features(*args, matcher="lighterglue", precision="fp32")
    fp32 = tmp_path / "fp32.h5"
    match_features(*args[:2], fp32, matcher="lighterglue", precision="fp32")
    with H5Reader(fp32) as reader:
        assert reader.producer == "lighterglue on [xfeat]"


def test_auto_precision_follows_the_hardware(monkeypatch):
    from supergf import precision
    from supergf.matching.match import MatchSettings

    for units, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(precision, "has_bf16_units", lambda device, units=units: units)
        assert precision.resolve_precision("auto") == expected
        assert precision.resolve_precision("fp32") == "fp32" and precision.resolve_precision("bf16") == "bf16"
    with pytest.raises(precision.PrecisionError, match="--precision"):
        MatchSettings(precision="fp16")
