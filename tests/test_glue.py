"""supergf's LightGlue forward (matching/glue.py) gives kornia's matches on real photos, and the
pair workers keep order, results and torch's thread count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from supergf.io.images import read_image, resize_max
from supergf.matching.workers import pair_workers

FOUNTAIN_PAIRS = [("0004.jpg", "0005.jpg"), ("0000.jpg", "0003.jpg")]


@pytest.fixture(scope="module")
def photos(strecha_dir, corridor_dir):
    names = sorted({n for pair in FOUNTAIN_PAIRS for n in pair})
    images = {n: resize_max(read_image(strecha_dir / "images" / n), 640) for n in names}
    images["corridor"] = read_image(corridor_dir / "ref" / "0000040.jpg")  # 160x120: few keypoints
    return images


@pytest.fixture(scope="module")
def features(photos):
    """frontend -> {name: LocalFeatures at 1024 keypoints}, extracted on first use."""
    from supergf.features import get_frontend

    cache = {}

    def of(frontend: str) -> dict:
        if frontend not in cache:
            try:
                extractor = get_frontend(frontend)
            except ModuleNotFoundError as err:
                pytest.skip(f"SKIPPED LOUDLY: the {frontend} frontend is not available ({err})")
            names = list(photos)
            cache[frontend] = dict(zip(names, extractor.extract([photos[n] for n in names], max_keypoints=1024)))
        return cache[frontend]

    return of


def kornia_match(glue, f0, f1) -> tuple[np.ndarray, np.ndarray]:
    """The reference: kornia's own forward on the same inputs."""
    args0 = (f0.keypoints.numpy(), f0.descriptors.numpy(), f0.image_size)
    args1 = (f1.keypoints.numpy(), f1.descriptors.numpy(), f1.image_size)
    with torch.inference_mode():
        out = glue.model({"image0": glue._image(*args0), "image1": glue._image(*args1)})
    return out["matches0"][0].numpy(), out["matching_scores0"][0].numpy()


@pytest.mark.parametrize(
    "name, frontend, conf",
    [
        ("lighterglue", "xfeat", {}),  # the preset: point pruning, no early stopping
        ("lighterglue", "xfeat", {"depth_confidence": 0.95}),  # early stopping too
        pytest.param("lightglue", "aliked", {}, marks=pytest.mark.slow),  # 4 heads, 9 layers, both adaptive
    ],
)
def test_same_matches_as_kornia(weights_dir, features, name, frontend, conf):
    from supergf.matching.lightglue import LightGlueMatcher

    glue = LightGlueMatcher.from_pretrained(name, **conf)
    features = features(frontend)
    for n0, n1 in FOUNTAIN_PAIRS + [("corridor", "0004.jpg")]:
        f0, f1 = features[n0], features[n1]
        expected, expected_scores = kornia_match(glue, f0, f1)
        matches, scores = glue.match(f0.keypoints.numpy(), f0.descriptors.numpy(), f0.image_size,
                                     f1.keypoints.numpy(), f1.descriptors.numpy(), f1.image_size)
        assert matches.dtype == np.int64 and scores.dtype == np.float32 and matches.shape == expected.shape
        if "corridor" not in (n0, n1):
            assert (expected >= 0).sum() > 150, f"{n0}-{n1}: too few matches for a meaningful comparison"
        # float reordering may flip a point that sits exactly on a pruning or match threshold, no more
        assert (matches != expected).sum() <= max(1, len(expected) // 500), f"{n0}-{n1}"
        np.testing.assert_allclose(scores[matches == expected], expected_scores[matches == expected], atol=2e-3)


@pytest.mark.parametrize(
    "name, frontend",
    [("lighterglue", "xfeat"), pytest.param("lightglue", "aliked", marks=pytest.mark.slow)],
)
def test_bf16_keeps_the_fp32_matches(weights_dir, features, name, frontend):
    """bf16 (weights converted once, rows padded to BF16_ROWS) runs on any CPU; its matches are
    the fp32 path's but for a few near a threshold."""
    from supergf.matching.lightglue import LightGlueMatcher

    fp32, bf16 = (LightGlueMatcher.from_pretrained(name, precision=p) for p in ("fp32", "bf16"))
    assert (fp32.precision, bf16.precision) == ("fp32", "bf16")
    features = features(frontend)
    for n0, n1 in FOUNTAIN_PAIRS + [("corridor", "0004.jpg")]:
        args = [a for n in (n0, n1) for a in (features[n].keypoints.numpy(), features[n].descriptors.numpy(),
                                              features[n].image_size)]
        (expected, _), (matches, scores) = fp32.match(*args), bf16.match(*args)
        assert matches.dtype == np.int64 and scores.dtype == np.float32 and matches.shape == expected.shape
        kept = ((matches == expected) & (expected >= 0)).sum()
        assert kept >= 0.9 * (expected >= 0).sum() and (matches >= 0).sum() <= 1.1 * (expected >= 0).sum() + 2
    empty = bf16.match(np.zeros((0, 2), np.float32), np.zeros((0, fp32.descriptor_dim), np.float32), (640, 480),
                       *args[3:])
    assert empty[0].shape == (0,)


@pytest.mark.parametrize(
    "name, frontend, precision, conf",
    [
        ("lighterglue", "xfeat", "bf16", {}),
        ("lighterglue", "xfeat", "fp32", {}),
        ("lighterglue", "xfeat", "bf16", {"depth_confidence": 0.95}),
        pytest.param("lightglue", "aliked", "bf16", {}, marks=pytest.mark.slow),  # 4 heads, both adaptive
    ],
)
def test_a_batch_of_pairs_gives_each_pair_its_own_matches(weights_dir, features, name, frontend, precision, conf):
    """Pairs of different sizes in one batch, among them pairs with 0 and 1 keypoints, one that
    pruning may empty (the corridor's few keypoints) and, with early stopping, pairs leaving the
    batch at different layers: each gets what it gets alone."""
    from supergf.matching.lightglue import LightGlueMatcher

    glue = LightGlueMatcher.from_pretrained(name, precision=precision, **conf)
    features = features(frontend)

    def prepared(name: str, count: int | None = None):
        f = features[name]
        return glue.prepare(f.keypoints.numpy()[:count], f.descriptors.numpy()[:count], f.image_size)

    pairs = [(prepared("0004.jpg"), prepared("0005.jpg")), (prepared("0000.jpg", 300), prepared("0003.jpg")),
             (prepared("corridor"), prepared("0004.jpg")), (prepared("0005.jpg", 0), prepared("0004.jpg")),
             (prepared("0004.jpg"), prepared("0003.jpg", 1)), (prepared("0003.jpg", 700), prepared("0000.jpg", 130))]
    batched = glue.match_prepared_batch(pairs)
    assert len(batched) == len(pairs)
    for (image0, image1), (matches, scores) in zip(pairs, batched):
        alone, alone_scores = glue.match_prepared(image0, image1)
        assert matches.shape == (image0.size,) and np.array_equal(matches, alone)
        np.testing.assert_allclose(scores, alone_scores, atol=1e-5)  # the GEMMs of more rows may sum in another order
    assert (batched[0][0] >= 0).sum() > 150 and (batched[5][0] >= 0).sum() > 0
    assert glue.match_prepared_batch([]) == []


def test_prepared_images_are_reused_unchanged(weights_dir, features):
    from supergf.matching.lightglue import LightGlueMatcher

    glue = LightGlueMatcher.from_pretrained("lighterglue")
    prepared = {n: glue.prepare(x.keypoints.numpy(), x.descriptors.numpy(), x.image_size)
                for n, x in features("xfeat").items()}
    first = glue.match_prepared(prepared["0004.jpg"], prepared["0005.jpg"])
    glue.match_prepared(prepared["0004.jpg"], prepared["0000.jpg"])
    again = glue.match_prepared(prepared["0004.jpg"], prepared["0005.jpg"])
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])


def test_pair_workers_keep_order_and_restore_threads():
    threads = torch.get_num_threads()
    with pair_workers(2) as map_:
        assert torch.get_num_threads() == 1
        squares = list(map_(lambda x: (torch.arange(x) ** 2).sum().item(), range(50)))
    assert squares == [sum(i * i for i in range(x)) for x in range(50)]
    assert torch.get_num_threads() == threads


def test_pair_workers_raise_the_first_error_and_restore_threads():
    threads = torch.get_num_threads()

    def fail_at_7(x):
        if x == 7:
            raise ValueError("pair 7")
        return x

    with pytest.raises(ValueError, match="pair 7"):
        with pair_workers(2) as map_:
            list(map_(fail_at_7, range(100)))
    assert torch.get_num_threads() == threads
