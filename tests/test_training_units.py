"""Training pieces on their own: config, schedule, tuple sampling, checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import sparse

from supergf.training.checkpoint import TrainState, load_checkpoint, save_checkpoint
from supergf.training.config import ConfigError, TrainConfig, load_config, shipped_configs
from supergf.errors import SupergfError
from supergf.training.data import query_probabilities, split_queries
from supergf.training.sampler import sample_step
from supergf.training.trainer import _ranked_lists, build_head, learning_rate


def test_shipped_config_with_overrides():
    assert "tiny.yaml" in shipped_configs()
    config = load_config("tiny.yaml", ["negatives=3", "resolution=[64, 48]", "head_overrides={dim: 32}"])
    assert config.negatives == 3 and config.resolution == (64, 48) and config.head_overrides == {"dim": 32}
    assert TrainConfig.from_json(config.to_json()) == config


def test_numbers_are_read_as_meant():
    # YAML 1.1 reads 1e-5 as a string; AdamW would fail far from the cause.
    config = load_config("tiny.yaml", ["lr=1e-5", "lr_min=0", "epochs=2.0"])
    assert config.lr == 1e-5 and isinstance(config.lr, float)
    assert config.lr_min == 0.0 and isinstance(config.lr_min, float)
    assert config.epochs == 2 and isinstance(config.epochs, int)


@pytest.mark.parametrize("bad", [["nonsense=1"], ["no_equals_sign"], ["lr=fast"], ["epochs=2.5"], ["ap_adaptive_range=maybe"]])
def test_bad_overrides_are_clear(bad):
    with pytest.raises(ConfigError):
        load_config("tiny.yaml", bad)


def test_missing_config_names_the_shipped_ones():
    with pytest.raises(ConfigError, match="tiny.yaml"):
        load_config("does-not-exist.yaml")


def test_learning_rate_decays_from_lr_to_lr_min():
    config = TrainConfig(epochs=2, steps_per_epoch=50, lr=1e-4, lr_min=1e-6)
    rates = [learning_rate(config, s) for s in range(101)]
    assert rates[0] == pytest.approx(1e-4) and rates[-1] == pytest.approx(1e-6)
    assert all(a >= b for a, b in zip(rates, rates[1:]))


def banded_labels(num_q: int, num_db: int) -> sparse.csr_matrix:
    """Query i sees db i fully, db i +- 1 half, db i +- 2 a little."""
    rows, cols, vals = [], [], []
    for q in range(num_q):
        for offset, value in [(0, 0.9), (-1, 0.4), (1, 0.4), (-2, 0.1), (2, 0.1)]:
            if 0 <= q + offset < num_db:
                rows.append(q), cols.append(q + offset), vals.append(value)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(num_q, num_db), dtype=np.float32)


@pytest.fixture
def data():
    labels = banded_labels(30, 40)
    paths = [Path(f"{i}.jpg") for i in range(70)]
    return split_queries(paths=paths, num_db=40, labels=labels, val_fraction=0.2, positive_threshold=0.5, seed=0)


def test_split_is_disjoint_and_seeded(data):
    assert len(data.val_queries) == 6 and len(data.train_queries) == 24
    assert not set(data.val_queries) & set(data.train_queries)


def test_tuples_follow_the_paper(data):
    config = TrainConfig(negatives=10, soft_negatives=2, queries_per_step=4, mining_pool=40)
    tuples = sample_step(data, config, step=3, descriptors=None)
    assert tuples.candidates.shape == (4, 13) and tuples.labels.shape == (4, 13)
    for q_img, cands, labels in zip(tuples.query_images, tuples.candidates, tuples.labels):
        q = q_img - data.num_db
        truth = data.labels.getrow(q).toarray().ravel()
        assert truth[cands[0]] >= 0.5 and labels[0] == truth[cands[0]]
        assert np.all((truth[cands[1:3]] > 0) & (truth[cands[1:3]] < 0.5))
        assert np.all(truth[cands[3:]] == 0) and np.all(labels[3:] == 0)
    again = sample_step(data, config, step=3, descriptors=None)
    np.testing.assert_array_equal(tuples.candidates, again.candidates)


def test_in_batch_lists_rank_every_candidate_of_the_step(data):
    config = TrainConfig(negatives=3, soft_negatives=2, queries_per_step=4, mining_pool=40, in_batch_lists=True)
    tuples = sample_step(data, config, step=1, descriptors=None)
    candidates, labels = _ranked_lists(config, data, tuples)
    step_candidates = np.unique(tuples.candidates)
    assert candidates.shape == labels.shape == (4, len(step_candidates))
    for q_img, row, row_labels in zip(tuples.query_images, candidates, labels):
        np.testing.assert_array_equal(row, step_candidates)
        truth = data.labels.getrow(q_img - data.num_db).toarray().ravel()
        np.testing.assert_allclose(row_labels, truth[row])


def test_unknown_whitening_mode_is_refused():
    with pytest.raises(ConfigError, match="closed-form"):
        load_config("tiny.yaml", ["whitening=pca"])


def test_a_negative_whitening_sample_is_refused():
    with pytest.raises(ConfigError, match="whitening_images=-5"):
        load_config("tiny.yaml", ["whitening_images=-5"])


def test_unknown_precision_is_refused():
    with pytest.raises(ConfigError, match="bf16"):
        load_config("tiny.yaml", ["precision=fp16"])


def test_unknown_device_is_refused():
    with pytest.raises(ConfigError, match="auto"):
        load_config("tiny.yaml", ["device=tpu"])


def test_auto_device_is_cuda_only_where_torch_sees_it(monkeypatch):
    from supergf.training.distributed import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ConfigError, match="device=cpu"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("auto") == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")


def test_hard_negatives_are_the_most_similar(data):
    config = TrainConfig(negatives=3, soft_negatives=2, queries_per_step=1, mining_pool=40)
    descriptors = torch.nn.functional.normalize(torch.randn(70, 8), dim=1)
    tuples = sample_step(data, config, step=0, descriptors=descriptors)
    q_img = tuples.query_images[0]
    truth = data.labels.getrow(q_img - data.num_db).toarray().ravel()
    negatives = np.flatnonzero(truth == 0)
    similarity = (descriptors[negatives] @ descriptors[q_img]).numpy()
    expected = set(negatives[np.argsort(-similarity)[:3]])
    assert set(tuples.candidates[0, 3:]) == expected


def test_a_pool_of_only_overlapping_images_falls_back_to_the_negatives():
    # 6 database images, both queries overlap the first 5: a random pool of 1 is mostly an overlapping one
    labels = sparse.csr_matrix(np.array([[0.6] * 5 + [0.0]] * 2, dtype=np.float32))
    small = split_queries(paths=[Path(f"{i}.jpg") for i in range(8)], num_db=6, labels=labels,
                          val_fraction=0.0, positive_threshold=0.5, seed=0)
    config = TrainConfig(negatives=2, soft_negatives=0, queries_per_step=2, mining_pool=1)
    for step in range(10):
        tuples = sample_step(small, config, step=step, descriptors=None)
        assert set(tuples.candidates[:, 1:].ravel()) == {5}  # their only S = 0 image, each time


def test_checkpoint_round_trip(tmp_path):
    config = load_config("tiny.yaml")
    head = build_head(config)
    optimizer = torch.optim.AdamW(head.parameters(), lr=1e-3)
    head(torch.randn(2, head.in_dim, 6, 8)).sum().backward()
    optimizer.step()
    path = save_checkpoint(tmp_path / "c.safetensors", config=config, state=TrainState(step=7, skipped_steps=1),
                           model=head, optimizer=optimizer, extra={"descriptors": torch.ones(3, 2)})
    head2 = build_head(config)
    optimizer2 = torch.optim.AdamW(head2.parameters(), lr=1e-3)
    state, extra = load_checkpoint(path, model=head2, optimizer=optimizer2)
    assert state == TrainState(step=7, skipped_steps=1)
    torch.testing.assert_close(extra["descriptors"], torch.ones(3, 2))
    for a, b in zip(head.state_dict().values(), head2.state_dict().values()):
        torch.testing.assert_close(a, b)
    first = next(iter(optimizer.state.values()))
    second = next(iter(optimizer2.state.values()))
    torch.testing.assert_close(first["exp_avg"], second["exp_avg"])


def test_netvlad_starts_from_a_kmeans_vocabulary_of_the_cached_features():
    from supergf.models.netvlad import NetVLAD
    from supergf.training.cache import CachedFeatures
    from supergf.training.trainer import initialise_vocabulary

    torch.manual_seed(0)
    centres = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
    # 20 dense maps whose every position is one of 4 directions: k-means must find them
    labels = torch.randint(0, 4, (20, 6, 5))
    maps = (centres[labels] + 0.01 * torch.randn(20, 6, 5, 8)).permute(0, 3, 1, 2).half()
    head = NetVLAD(in_dim=8, clusters=4)
    initialise_vocabulary(head, CachedFeatures("dense", dense=maps), seed=0)
    nearest = (head.centroids @ centres.T).max(dim=0).values
    assert torch.all(nearest > 0.99)
    torch.testing.assert_close(head.assign.weight, 200 * head.centroids)


def test_sparse_head_starts_with_one_cluster_template_per_descriptor_cluster():
    from supergf.models.supergf_sparse import SuperGFSparse
    from supergf.training.cache import CachedFeatures
    from supergf.training.trainer import initialise_vocabulary

    torch.manual_seed(0)
    centres = torch.nn.functional.normalize(torch.randn(4, 16), dim=1)
    labels = torch.randint(0, 4, (30, 12))
    descriptors = centres[labels] + 0.01 * torch.randn(30, 12, 16)
    features = CachedFeatures("sparse", keypoints=torch.rand(30, 12, 2), scores=torch.rand(30, 12),
                              descriptors=descriptors, mask=torch.ones(30, 12, dtype=torch.bool))
    head = SuperGFSparse(desc_dim=16, dim=32, slots=4, iterations=1, depth=1, heads=4, mlp_dim=32, out_dim=32)
    initialise_vocabulary(head, features, seed=0)
    clustering = head.clustering
    with torch.no_grad():
        keys = clustering.to_k(clustering.norm_input(descriptors))
        queries = clustering.to_q(clustering.norm_slots(clustering.templates))
        weights = (keys @ queries.T * clustering.scale).softmax(dim=-1)  # over slots, as in eq. 4
    assert weights.max(dim=-1).values.min() > 0.9
    taken_by = weights.argmax(dim=-1)
    for cluster in range(4):
        slots = taken_by[labels == cluster]
        assert (slots == slots[0]).all(), f"cluster {cluster} split over slots {slots.unique().tolist()}"
    assert len({int(taken_by[labels == c][0]) for c in range(4)}) == 4


def test_dense_head_tokenizer_starts_as_one_detector_per_descriptor_cluster():
    from supergf.models.supergf_dense import SuperGFDense
    from supergf.training.cache import CachedFeatures
    from supergf.training.trainer import initialise_vocabulary

    torch.manual_seed(0)
    centres = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
    labels = torch.randint(0, 4, (20, 6, 5))
    maps = (centres[labels] + 0.01 * torch.randn(20, 6, 5, 8)).permute(0, 3, 1, 2)
    head = SuperGFDense(in_dim=8, dim=4, depth=1, heads=2, mlp_dim=8, out_dim=8, tokenizer_stride=2)
    initialise_vocabulary(head, CachedFeatures("dense", dense=maps.half()), seed=0)
    with torch.no_grad():
        # a map made of one cluster everywhere: its interior token fires one channel, at about 1
        responses = torch.stack([torch.relu(head.tokenizer(c.view(1, 8, 1, 1).expand(1, 8, 6, 6)))[0, :, 1, 1]
                                 for c in centres])
    assert len(set(responses.argmax(dim=1).tolist())) == 4
    torch.testing.assert_close(responses.max(dim=1).values, torch.ones(4), atol=0.15, rtol=0)


def night_and_day_queries():
    """The `data` fixture's labels, with every third query in a query_night folder, the rest in query_day."""
    paths = [Path(f"db/{i}.jpg") for i in range(40)]
    paths += [Path(f"query_{'night' if i % 3 == 0 else 'day'}/{i}.jpg") for i in range(30)]
    return split_queries(paths=paths, num_db=40, labels=banded_labels(30, 40), val_fraction=0.2,
                         positive_threshold=0.5, seed=0)


def test_query_weights_draw_the_named_folders_more_often():
    data = night_and_day_queries()
    paths = data.paths
    data.train_probabilities = query_probabilities(data, {"query_night": 4.0}, source="town")
    config = TrainConfig(negatives=3, soft_negatives=2, queries_per_step=4, mining_pool=40)
    drawn = np.concatenate([sample_step(data, config, step=s, descriptors=None).query_images for s in range(200)])
    night = np.mean([paths[i].parent.name == "query_night" for i in drawn])
    share = np.mean([paths[i].parent.name == "query_night" for i in data.query_image(data.train_queries)])
    expected = 4 * share / (4 * share + (1 - share))
    assert abs(night - expected) < 0.05 and night > share + 0.2


def test_query_weights_of_zero_leave_fewer_queries_than_a_step_draws_from():
    data = night_and_day_queries()
    data.train_probabilities = query_probabilities(data, {"query_day": 0}, source="town")
    night = np.count_nonzero(data.train_probabilities)
    config = TrainConfig(negatives=3, soft_negatives=2, queries_per_step=night + 4, mining_pool=40)
    drawn = sample_step(data, config, step=0, descriptors=None).query_images
    assert len(drawn) == night + 4
    assert all(data.paths[i].parent.name == "query_night" for i in drawn)


@pytest.mark.parametrize("weights, message", [({"query_dusk": 2.0}, "query_dusk"), ({"query_night": -1}, ">= 0"),
                                              ({"query_night": 0, "query_day": 0}, "weight 0")])
def test_bad_query_weights_are_clear(weights, message):
    data = night_and_day_queries()
    with pytest.raises(SupergfError, match=message):
        query_probabilities(data, weights, source="town")


def _textured_image(width: int, height: int, seed: int) -> np.ndarray:
    import cv2

    noise = np.random.default_rng(seed).random((height // 8, width // 8)).astype(np.float32)
    gray = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.repeat((np.clip(gray, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=-1)


@pytest.fixture
def mixed_aspect_images(tmp_path) -> list[Path]:
    from PIL import Image

    paths = []
    for i, (w, h) in enumerate([(640, 360), (640, 480), (640, 480), (120, 90)]):
        paths.append(tmp_path / f"{i}.png")
        Image.fromarray(_textured_image(w, h, seed=i)).save(paths[-1])
    return paths


def test_sparse_cache_holds_what_extract_gives_a_global_head(mixed_aspect_images, tmp_path):
    from supergf.features import get_frontend
    from supergf.io.images import read_image, resize_max
    from supergf.models.inputs import SparseBatch
    from supergf.training.cache import build_cache

    cache = build_cache(mixed_aspect_images, tmp_path / "cache", frontend="sift", resolution=(320, 240),
                        max_keypoints=64, input_kind="sparse", progress=False)
    sift = get_frontend("sift")
    for i, path in enumerate(mixed_aspect_images):
        features = sift.extract([resize_max(read_image(path), 320)], max_keypoints=64)[0]
        expected = SparseBatch.from_features([features])
        n = features.num_keypoints
        assert n > 0 and int(cache.mask[i].sum()) == n
        # the 16:9 image keeps its aspect, and the small one is not upscaled (SIFT, as in extract)
        torch.testing.assert_close(cache.keypoints[i, :n].float(), expected.keypoints[0], atol=2e-3, rtol=0)
        torch.testing.assert_close(cache.descriptors[i, :n].float(), expected.descriptors[0], atol=2e-3, rtol=0)


def test_an_xfeat_cache_upscales_small_images_as_extract_does_and_a_sift_cache_keeps_them(tmp_path):
    from PIL import Image

    from supergf.models.registry import get_preset
    from supergf.training.cache import _frontend_input, cache_key

    small = _textured_image(120, 90, seed=0)
    xfeat_side, sift_side = get_preset("supergf-dense-xfeat").upscale_side, get_preset("supergf-dense-sift").upscale_side
    assert _frontend_input(small, 320, xfeat_side, None).shape == (240, 320, 3)
    assert _frontend_input(small, 320, sift_side, None) is small
    assert _frontend_input(small, 320, xfeat_side, (320, 180)).shape == (180, 320, 3)  # a dense cache's size
    path = tmp_path / "a.png"
    Image.fromarray(small).save(path)
    def key(upscale):
        return cache_key(frontend="xfeat", resolution=(320, 240), upscale=upscale, max_keypoints=64,
                         input_kind="sparse", paths=[path])

    assert key(False) != key(True)  # a cache of the other resize rule is never reused


@pytest.mark.parametrize("preset", ["supergf-sparse-xfeat", "supergf-sparse-xfeat-paper-sized"])
def test_the_slots_readout_stage_fits_on_the_second_stage_without_a_step(preset):
    slots, photos = load_config(f"{preset}-slots.yaml"), load_config(f"{preset}-photos.yaml")
    assert slots.preset == photos.preset == preset
    assert Path(slots.init_weights) == Path(photos.out_dir) / "best.safetensors"
    assert slots.dataset == photos.dataset and slots.epochs == 0
    assert photos.head_overrides == {"readout": "gem"} == load_config(f"{preset}.yaml").head_overrides


@pytest.mark.parametrize("preset", ["supergf-dense-xfeat", "supergf-dense-xfeat-paper-sized"])
def test_the_dense_whitening_stage_refits_the_second_stage_on_every_image_without_a_step(preset):
    whiten, photos = load_config(f"{preset}-whiten.yaml"), load_config(f"{preset}-photos.yaml")
    assert whiten.preset == photos.preset == preset
    assert Path(whiten.init_weights) == Path(photos.out_dir) / "best.safetensors"
    assert whiten.dataset == photos.dataset and whiten.epochs == 0
    assert photos.head_overrides == {"token_centring": 0} == load_config(f"{preset}.yaml").head_overrides
    assert whiten.whitening == "closed-form" and whiten.whitening_images >= 5585  # every image of the two datasets


def test_dense_cache_of_mixed_aspects_stacks_the_most_common_size(mixed_aspect_images, tmp_path, caplog):
    from supergf.training.cache import build_cache

    with caplog.at_level("WARNING"):
        cache = build_cache(mixed_aspect_images, tmp_path / "cache", frontend="sift", resolution=(320, 240),
                            max_keypoints=64, input_kind="dense", progress=False)
    assert cache.dense.shape[0] == 4 and cache.dense.shape[2:] == (30, 40)  # 320x240 at stride 8
    assert "2 of 4 images are not 320x240" in caplog.text


def test_second_stage_configs_start_from_their_first_stage():
    second = [name for name in shipped_configs() if load_config(name).init_weights]
    assert {"supergf-sparse-xfeat-photos.yaml", "supergf-dense-xfeat-photos.yaml", "netvlad-xfeat-photos.yaml"} <= set(second)
    for name in second:
        if name.endswith(("-slots.yaml", "-whiten.yaml")):  # the closed-form third stages (below)
            continue
        config, first = load_config(name), load_config(name.replace("-photos", ""))
        assert config.preset == first.preset
        assert Path(config.init_weights) == Path(first.out_dir) / "best.safetensors", name
        assert first.dataset in config.dataset, name


def test_a_reducing_whitening_is_fitted_to_twice_its_input_length_in_images():
    from supergf.models.supergf_sparse import SuperGFSparse
    from supergf.training.trainer import whitening_sample

    square = SuperGFSparse(desc_dim=16, dim=32, slots=8, out_dim=32, whiten=True)
    slots = SuperGFSparse(desc_dim=16, dim=32, slots=8, slot_dim=8, out_dim=32, whiten=True, readout="slots")
    assert len(whitening_sample(5000, 0, square)) == 1024
    assert len(whitening_sample(5000, 0, slots)) == 2 * 8 * 8
    picked = whitening_sample(100, 0, slots)
    assert sorted(picked.tolist()) == list(range(100))  # fewer images than that: every one
    assert len(whitening_sample(5000, 0, square, count=3000)) == 3000  # TrainConfig.whitening_images
    assert torch.equal(whitening_sample(5000, 0, square, count=1024), whitening_sample(5000, 0, square))
