"""SuperGF heads, baselines, weight files, presets and the one-pass GlobalModel."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from supergf.cli.main import main as cli_main
from supergf.errors import SupergfError
from supergf.features import FRONTENDS, LocalFeatures
from supergf.models.base import GlobalHead, ModelFileError
from supergf.models.gem_head import GeMHead
from supergf.models.global_model import UntrainedModelError, load_global_model
from supergf.models.inputs import SparseBatch
from supergf.models.netvlad import NetVLAD
from supergf.models.registry import PRESETS, get_preset
from supergf.models.supergf_dense import SuperGFDense
from supergf.models.supergf_pair import SuperGFPair
from supergf.models.supergf_sparse import SlotReadout, SuperGFSparse, slot_means
from supergf.models.vlad import VLAD

SMALL = {"dim": 32, "depth": 2, "heads": 4, "mlp_dim": 64, "out_dim": 48}


def small_dense() -> SuperGFDense:
    torch.manual_seed(0)
    return SuperGFDense(in_dim=16, **SMALL).eval()


def small_sparse(attention_norm: str = "slot") -> SuperGFSparse:
    torch.manual_seed(0)
    model = SuperGFSparse(desc_dim=16, slots=8, iterations=3, attention_norm=attention_norm, **SMALL).eval()
    # Give the positional encoding weight, so padding and ordering bugs could show.
    torch.nn.init.normal_(model.positional.mlp[-1].weight, std=0.5)
    return model


def random_features(n: int, *, dim: int = 16, size: tuple[int, int] = (640, 480), seed: int = 0) -> LocalFeatures:
    g = torch.Generator().manual_seed(seed)
    return LocalFeatures(
        keypoints=torch.rand(n, 2, generator=g) * torch.tensor(size, dtype=torch.float32),
        scores=torch.rand(n, generator=g),
        descriptors=torch.nn.functional.normalize(torch.randn(n, dim, generator=g), dim=-1),
        image_size=size,
    )


def assert_unit_rows(x: torch.Tensor) -> None:
    assert torch.isfinite(x).all()
    torch.testing.assert_close(x.norm(dim=-1), torch.ones(x.shape[0]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("hw", [(60, 80), (30, 40), (7, 13), (1, 1)])
def test_dense_shapes_at_any_size(hw):
    out = small_dense()(torch.randn(2, 16, *hw))
    assert out.shape == (2, 48)
    assert_unit_rows(out)


def test_dense_paper_config_at_640x480():
    model = SuperGFDense(in_dim=64).eval()
    assert model.position.shape[-2:] == (30, 40)
    with torch.no_grad():
        out = model(torch.randn(1, 64, 60, 80))
    assert out.shape == (1, 1024)
    assert_unit_rows(out)


def test_dense_batch_equals_one_by_one_and_is_deterministic():
    model = small_dense()
    maps = torch.randn(3, 16, 20, 24)
    with torch.no_grad():
        batched = model(maps)
        single = torch.cat([model(m[None]) for m in maps])
        torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(model(maps), batched, atol=0, rtol=0)


def centred_dense(token_centring: float) -> SuperGFDense:
    return SuperGFDense(in_dim=16, **SMALL, token_centring=token_centring).load_body_from(small_dense()).eval()


def test_token_centring_leaves_an_image_of_the_training_mean_response_alone_and_removes_offsets():
    image = torch.randn(1, 16, 12, 16)
    centred = centred_dense(1.0)
    centred.fit_token_means([image])  # the training mean response is this image's own
    with torch.no_grad():
        torch.testing.assert_close(centred.tokens(image), small_dense().tokens(image))
        before = centred.tokens(image)
        offset = torch.randn(SMALL["dim"])  # a shift of every response of a channel, as a change of light gives
        centred.tokenizer.bias += offset
        torch.testing.assert_close(centred.tokens(image), before, atol=1e-5, rtol=1e-5)
        half = centred_dense(0.5)
        half.fit_token_means([image])
        half.tokenizer.bias += offset
        shifted = small_dense()
        shifted.tokenizer.bias += offset / 2
        torch.testing.assert_close(half.tokens(image), shifted.tokens(image), atol=1e-5, rtol=1e-5)


def test_token_means_are_the_mean_over_images_of_each_image_s_mean_response_and_save_with_the_head(tmp_path):
    head = centred_dense(0.5)
    batches = [torch.randn(3, 16, 12, 16), torch.randn(1, 16, 6, 8)]
    head.fit_token_means(iter(batches))
    with torch.no_grad():
        per_image = torch.cat([small_dense().tokenizer(b).mean(dim=(2, 3)) for b in batches])
    torch.testing.assert_close(head.token_means, per_image.mean(dim=0))
    loaded = SuperGFDense.from_pretrained(head.save_pretrained(tmp_path / "centred.safetensors"))
    torch.testing.assert_close(loaded.token_means.float(), head.token_means, atol=1e-2, rtol=1e-3)
    assert "token_means" not in small_dense().state_dict()  # files of heads without centring are unchanged
    with pytest.raises(ValueError, match="more than token_centring"):
        head.load_body_from(SuperGFDense(in_dim=16, **{**SMALL, "dim": 64}))


def test_dense_rejects_wrong_channels():
    with pytest.raises(ValueError, match="16-d local descriptors, got 8-d"):
        small_dense()(torch.randn(1, 8, 10, 10))


@pytest.mark.parametrize("attention_norm", ["slot", "image"])
def test_sparse_batch_with_padding_equals_one_by_one(attention_norm):
    model = small_sparse(attention_norm)
    sizes = [(640, 480), (480, 640), (101, 37), (1, 1)]
    features = [random_features(n, size=size, seed=n) for n, size in zip((5, 40, 0, 1), sizes)]
    with torch.no_grad():
        batched = model(SparseBatch.from_features(features))
        single = torch.cat([model(SparseBatch.from_features([f])) for f in features])
    assert batched.shape == (4, 48)
    assert_unit_rows(batched)
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-4)


def test_sparse_is_invariant_to_keypoint_order():
    model = small_sparse()
    f = random_features(50)
    order = torch.randperm(50, generator=torch.Generator().manual_seed(1))
    shuffled = LocalFeatures(f.keypoints[order], f.scores[order], f.descriptors[order], f.image_size)
    with torch.no_grad():
        a, alpha = model.forward_with_attention(SparseBatch.from_features([f]))
        b, alpha_shuffled = model.forward_with_attention(SparseBatch.from_features([shuffled]))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(alpha[..., order], alpha_shuffled, atol=1e-5, rtol=1e-4)


def test_sparse_attention_maps_are_normalised_and_zero_on_padding():
    model = small_sparse()
    batch = SparseBatch.from_features([random_features(10), random_features(3, seed=2)])
    _, alpha = model.forward_with_attention(batch)
    assert alpha.shape == (2, 8, 10)
    assert (alpha[1, :, 3:] == 0).all()
    torch.testing.assert_close(alpha.sum(-1), torch.ones(2, 8), atol=1e-5, rtol=0)


def test_image_attention_norm_spreads_the_slot_count_over_the_image():
    model = small_sparse("image")
    batch = SparseBatch.from_features([random_features(10), random_features(3, seed=2)])
    _, alpha = model.forward_with_attention(batch)
    assert (alpha[1, :, 3:] == 0).all()
    torch.testing.assert_close(alpha.sum(dim=(1, 2)), torch.full((2,), 8.0), atol=1e-4, rtol=0)


@pytest.mark.parametrize("attention_norm, sees_counts", [("slot", False), ("image", True)])
def test_only_image_attention_norm_sees_how_often_a_descriptor_repeats(attention_norm, sees_counts):
    from supergf.models.slot_attention import SlotClustering

    torch.manual_seed(0)
    clustering = SlotClustering(in_dim=16, dim=32, slots=2, iterations=1, mlp_dim=64, attention_norm=attention_norm)
    a, b = F.normalize(torch.randn(2, 16), dim=1)
    group_a, group_b = a + 0.05 * torch.randn(10, 16), b + 0.05 * torch.randn(10, 16)
    clustering.initialise(torch.cat([group_a, group_b]))
    once = torch.cat([group_a, group_b])[None]
    thrice = torch.cat([group_a, group_b, group_b, group_b])[None]  # the same descriptors, b's repeated
    with torch.no_grad():
        clusters_once, _ = clustering(once, torch.ones(1, 20, dtype=torch.bool))
        clusters_thrice, _ = clustering(thrice, torch.ones(1, 40, dtype=torch.bool))
    # slot: equal up to rounding (7e-4 measured); image: the repeated cluster weighs 3x (0.7 apart)
    assert torch.allclose(clusters_once, clusters_thrice, atol=1e-2) is not sees_counts


def test_unknown_attention_norm_is_refused():
    with pytest.raises(ValueError, match="slot"):
        SuperGFSparse(desc_dim=16, slots=8, iterations=1, attention_norm="keypoint", **SMALL)


@pytest.mark.parametrize("attention_norm", ["slot", "image"])
def test_sparse_zero_and_one_keypoint_give_finite_descriptors(attention_norm):
    model = small_sparse(attention_norm)
    with torch.no_grad():
        for n in (0, 1):
            assert_unit_rows(model(SparseBatch.from_features([random_features(n)])))


def test_sparse_gradients_reach_every_parameter():
    model = small_sparse().train()
    descriptors, alpha = model.forward_with_attention(SparseBatch.from_features([random_features(20)]))
    (descriptors.sum() + alpha.square().sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_sparse_batch_rejects_mixed_descriptor_dims():
    with pytest.raises(ValueError, match="descriptor dims differ"):
        SparseBatch.from_features([random_features(3, dim=16), random_features(3, dim=8)])


def test_bf16_autocast_keeps_the_descriptors_of_kmeans_started_heads():
    """The k-means starts threshold and centre near-equal numbers; the tokenizer, GeM and whitening
    run in fp32 under autocast so that bf16 training sees the descriptors fp32 inference gives."""
    from supergf.training.cache import CachedFeatures
    from supergf.training.trainer import initialise_vocabulary

    torch.manual_seed(0)
    centres = F.normalize(torch.randn(16, 64), dim=1)
    maps = (centres[torch.randint(0, 16, (32, 12, 16))] + 0.2 * torch.randn(32, 12, 16, 64)).permute(0, 3, 1, 2)
    maps = F.normalize(maps, dim=1)
    features = CachedFeatures("dense", dense=maps.half())
    head = SuperGFDense(in_dim=64, dim=64, depth=1, heads=2, mlp_dim=128, out_dim=64, whiten=True)
    initialise_vocabulary(head, features, seed=0)
    with torch.no_grad():
        head.whitening.centre(head.eval().pooled(maps))
        fp32 = head(maps)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = head(maps).float()
    # 0.9999 here; with these three in bf16 too it was 0.996 (and 0.91 on the tiny town's dense SIFT)
    assert (fp32 * bf16).sum(dim=1).min() > 0.999


def test_baselines_on_dense_and_sparse_inputs():
    descriptors = torch.cat([random_features(200, seed=s).descriptors for s in range(3)])
    sparse = SparseBatch.from_features([random_features(30), random_features(0)])
    dense = torch.randn(2, 16, 6, 8)
    heads = [
        GeMHead(in_dim=16),
        NetVLAD(in_dim=16, clusters=8).initialise(descriptors),
        VLAD(in_dim=16, clusters=8, input_kind="sparse").fit(descriptors),
    ]
    for head in heads:
        for inputs in (dense, sparse):
            out = head(inputs)
            assert out.shape == (2, head.out_dim)
            assert torch.isfinite(out).all()
        assert_unit_rows(head(dense))


def test_vlad_refuses_before_fit_and_needs_enough_descriptors():
    with pytest.raises(RuntimeError, match="call fit"):
        VLAD(in_dim=16, clusters=8)(torch.randn(1, 16, 4, 4))
    with pytest.raises(ValueError, match="at least 8 descriptors"):
        VLAD(in_dim=16, clusters=8).fit(torch.randn(5, 16))


def test_vlad_matches_hand_computed_single_cluster():
    vlad = VLAD(in_dim=2, clusters=1)
    vlad.centroids.copy_(torch.tensor([[1.0, 0.0]]))
    vlad.fitted.fill_(True)
    tokens = torch.tensor([[[0.0, 1.0], [0.0, -1.0], [1.0, 0.0]]])  # residuals (-1,1), (-1,-1), (0,0)
    out = vlad(SparseBatch(tokens, torch.ones(1, 3), tokens, torch.ones(1, 3, dtype=torch.bool)))
    torch.testing.assert_close(out, torch.tensor([[-1.0, 0.0]]))


@pytest.mark.parametrize("make", [small_dense, small_sparse, lambda: VLAD(in_dim=16, clusters=4).fit(torch.randn(50, 16))])
def test_save_load_round_trip(tmp_path, make):
    model = make()
    path = model.save_pretrained(tmp_path / "head.safetensors")
    loaded = type(model).from_pretrained(path)
    assert loaded.config == model.config
    for name, tensor in model.state_dict().items():
        expected = tensor.half().to(tensor.dtype) if tensor.is_floating_point() else tensor
        torch.testing.assert_close(loaded.state_dict()[name], expected, atol=0, rtol=0)
    assert isinstance(GlobalHead.from_pretrained(path), type(model))


def test_saving_the_same_head_again_gives_the_same_bytes(tmp_path):
    """safetensors orders the metadata by hash, differently from call to call (6 orders in 20
    saves when measured); a retrained file must reproduce the registered sha256."""
    model = small_dense()
    files = {model.save_pretrained(tmp_path / f"{i}.safetensors").read_bytes() for i in range(12)}
    assert len(files) == 1
    assert type(model).from_pretrained(tmp_path / "0.safetensors").config == model.config


def test_loading_rejects_wrong_files_with_the_file_and_fix(tmp_path):
    not_safetensors = tmp_path / "xfeat.pt"
    not_safetensors.write_bytes(b"\x80\x04 a torch pickle")
    with pytest.raises(ModelFileError, match=r"xfeat\.pt is not a safetensors file"):
        SuperGFDense.from_pretrained(not_safetensors)

    bare = tmp_path / "bare.safetensors"
    save_file({"w": torch.zeros(2)}, str(bare))
    with pytest.raises(ModelFileError, match="no SuperGF metadata.*save_pretrained"):
        SuperGFDense.from_pretrained(bare)

    sparse_file = small_sparse().save_pretrained(tmp_path / "sparse.safetensors")
    with pytest.raises(ModelFileError, match="holds a SuperGFSparse, not a SuperGFDense"):
        SuperGFDense.from_pretrained(sparse_file)

    with pytest.raises(ModelFileError, match="does not exist"):
        SuperGFDense.from_pretrained(tmp_path / "missing.safetensors")


def test_loading_rejects_wrong_shapes(tmp_path):
    small_dense().save_pretrained(tmp_path / "a.safetensors")
    tensors = {k: v.half() for k, v in SuperGFDense(in_dim=8, **SMALL).state_dict().items()}
    from safetensors import safe_open

    with safe_open(str(tmp_path / "a.safetensors"), framework="pt") as f:
        metadata = f.metadata()
    save_file(tensors, str(tmp_path / "b.safetensors"), metadata=metadata)
    with pytest.raises(ModelFileError, match=r"b\.safetensors does not fit SuperGFDense.*tokenizer\.weight"):
        SuperGFDense.from_pretrained(tmp_path / "b.safetensors")


@pytest.mark.filterwarnings("ignore:preset .* RANDOM weights")
def test_every_preset_names_a_known_frontend_and_builds():
    for preset in PRESETS.values():
        assert preset.frontend in FRONTENDS, preset.name
        if "-paper" not in preset.name:  # paper sizes: built elsewhere
            assert load_global_model(preset.name, allow_untrained=True).dim == preset.out_dim


def test_presets_have_the_brief_input_dims_and_resolutions():
    dims = {
        "supergf-dense-xfeat": 64, "supergf-sparse-xfeat": 64, "supergf-dense-sift": 128, "supergf-sparse-sift": 128,
        "supergf-dense-superpoint": 128, "supergf-sparse-superpoint": 256, "supergf-dense-aliked": 128,
        "supergf-sparse-aliked": 128,
    }
    for name, dim in dims.items():
        assert get_preset(name).in_dim == dim and get_preset(name).resolution == (320, 240)
        assert get_preset(name + "-paper").in_dim == dim and get_preset(name + "-paper").resolution == (640, 480)


def test_one_sift_pass_gives_the_dense_sift_heads_input(rng):
    """The keypoints for matching and the dense-SIFT map for the global head come from one pass."""
    from supergf.features import get_frontend

    model = load_global_model("supergf-dense-sift")
    image = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    (features,) = get_frontend(model.frontend).extract([image], max_keypoints=256, dense=model.uses_dense)
    assert len(features.keypoints) > 0
    (descriptor,) = model.describe_passes([[features]])
    assert descriptor.shape == (model.dim,) and np.isclose(np.linalg.norm(descriptor), 1.0, atol=1e-3)


def test_untrained_preset_refuses():
    with pytest.raises(UntrainedModelError, match="no trained weights yet.*allow_untrained=True"):
        load_global_model("supergf-dense-xfeat-paper")
    with pytest.raises(KeyError, match="supergf models"):
        load_global_model("supergf-dense-nonsense")
    assert load_global_model("gem-xfeat").dim == 64  # GeM with p=3 needs no training


def test_describe_passes_joins_the_unit_descriptors_of_each_pass():
    with pytest.warns(UserWarning, match="RANDOM weights"):  # fitted below
        model = load_global_model("vlad-xfeat", allow_untrained=True, scales=(1.0, 1.5))
    model.head.fit(torch.nn.functional.normalize(torch.randn(500, 64, generator=torch.Generator().manual_seed(0)), dim=-1))
    passes = [[random_features(50, dim=64, seed=seed + 10 * p) for seed in range(3)] for p in range(2)]
    joined = model.describe_passes(passes)
    expected = model.describe(passes[0]) + model.describe(passes[1])
    np.testing.assert_allclose(joined, expected / np.linalg.norm(expected, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(model.describe_passes(passes[:1]), model.describe(passes[0]), atol=1e-6)
    assert not np.allclose(joined, model.describe(passes[0]), atol=1e-3)


def test_the_trained_xfeat_heads_read_two_scales_and_the_others_one():
    two = {name for name, preset in PRESETS.items() if preset.scales != (1.0,)}
    assert two == {"supergf-sparse-xfeat", "supergf-dense-xfeat", "supergf-pair-xfeat", "netvlad-xfeat"}
    assert all(PRESETS[name].scales == (1.0, 2 ** 0.5) for name in two)
    assert load_global_model("gem-xfeat").scales == (1.0,)
    assert load_global_model("gem-xfeat", scales=(1.0, 0.5)).scales == (1.0, 0.5)
    for bad in ((), (1.0, -1.0), (float("nan"),)):
        with pytest.raises(SupergfError, match="--global-scales"):
            load_global_model("gem-xfeat", scales=bad)


def test_global_model_describes_mixed_dense_sizes_in_order():
    with pytest.warns(UserWarning, match="RANDOM weights"):
        model = load_global_model("supergf-dense-xfeat-paper", allow_untrained=True)
    assert (model.frontend, model.uses_dense, model.dim, model.resolution) == ("xfeat", True, 1024, (640, 480))
    maps = [torch.randn(64, 60, 80), torch.randn(64, 30, 40), torch.randn(64, 60, 80)]
    features = [random_features(4, dim=64) for _ in maps]
    for f, m in zip(features, maps):
        f.dense = m
    out = model.describe(features)
    assert out.shape == (3, 1024) and out.dtype == "float32"
    single = model.describe([features[1]])
    torch.testing.assert_close(torch.from_numpy(out[1:2]), torch.from_numpy(single), atol=1e-5, rtol=1e-4)
    features[0].dense = None
    with pytest.raises(ValueError, match="dense=True"):
        model.describe(features)
    assert model.describe([]).shape == (0, 1024)


def test_global_model_sparse_with_explicit_weights(tmp_path):
    preset = get_preset("supergf-sparse-xfeat")
    torch.manual_seed(0)
    head = SuperGFSparse(**preset.head_kwargs)
    sample = [SparseBatch.from_features([random_features(n, dim=64, seed=n) for n in (40, 90)])]
    head.fit_slot_readout(sample)  # the preset's "slots" readout is fitted, never random
    path = head.save_pretrained(tmp_path / "trained.safetensors")
    model = load_global_model(preset.name, weights=path)
    out = model.describe([random_features(n, dim=64, seed=n) for n in (0, 12, 300)])
    assert out.shape == (3, preset.out_dim)
    assert_unit_rows(torch.from_numpy(out))
    with pytest.raises(ModelFileError, match="preset supergf-dense-xfeat is SuperGFDense"):
        load_global_model("supergf-dense-xfeat", weights=path)


def test_strongest_keeps_the_highest_scores_best_first():
    features = random_features(50, seed=3)
    best = features.strongest(10)
    order = features.scores.argsort(descending=True)[:10]
    torch.testing.assert_close(best.scores, features.scores[order])
    torch.testing.assert_close(best.descriptors, features.descriptors[order])
    for count in (None, 0, 50, 80):
        assert features.strongest(count) is features
    assert random_features(0).strongest(10).num_keypoints == 0


def test_sparse_presets_carry_a_keypoint_budget_and_dense_ones_none():
    assert get_preset("supergf-sparse-xfeat").keypoints == 1024  # measured best (docs/models.md)
    assert get_preset("supergf-sparse-sift").keypoints == 512  # the training budget
    assert get_preset("supergf-sparse-xfeat-paper").keypoints is None
    assert load_global_model("supergf-dense-xfeat").keypoints is None


def test_sparse_global_model_reads_only_its_keypoint_budget(tmp_path):
    preset = get_preset("supergf-sparse-xfeat")
    torch.manual_seed(0)
    path = SuperGFSparse(**preset.head_kwargs).save_pretrained(tmp_path / "trained.safetensors")
    many = [random_features(n, dim=64, seed=n) for n in (2048, 700, 3)]
    model = load_global_model(preset.name, weights=path)
    assert model.keypoints == 1024 and "keypoints=1024" in model.identity
    expected = model.describe([f.strongest(1024) for f in many])
    np.testing.assert_allclose(model.describe(many), expected, atol=1e-6)
    everything = load_global_model(preset.name, weights=path, keypoints=0)
    assert everything.keypoints is None and "keypoints" not in everything.identity
    assert not np.allclose(everything.describe(many[:1]), expected[:1], atol=1e-3)
    assert load_global_model(preset.name, weights=path, keypoints=64).identity.endswith("keypoints=64")


def test_models_command_lists_presets(capsys):
    assert cli_main(["models"]) == 0
    table = capsys.readouterr().out
    for name in ("supergf-dense-xfeat", "supergf-sparse-superpoint", "netvlad-xfeat", "vlad-aliked"):
        assert name in table
    pair_row = next(line.split() for line in table.splitlines() if line.startswith("supergf-pair-xfeat "))
    assert pair_row[1:10] == ["SuperGFPair", "xfeat", "both", "64", "2048", "320x240", "1,1.41", "1024", "yes"]


@pytest.mark.shared
def test_training_free_vlad_recognises_places_on_the_real_corridor_set(corridor_dir):
    """Query i should retrieve a reference within i +- 2 (chance: about 5 in 111)."""
    from supergf.features import get_frontend
    from supergf.io.images import read_image

    sift = get_frontend("sift")
    queries, refs = (
        sift.extract([read_image(p) for p in sorted((corridor_dir / side).glob("*.jpg"))], max_keypoints=1024)
        for side in ("query", "ref")
    )
    vlad = VLAD(in_dim=128, clusters=32).fit(torch.cat([f.descriptors for f in refs]))
    gem = GeMHead(in_dim=128, input_kind="sparse")

    def recall_at_1(head) -> float:
        similarity = head(SparseBatch.from_features(queries)) @ head(SparseBatch.from_features(refs)).T
        return ((similarity.argmax(dim=1) - torch.arange(len(queries))).abs() <= 2).float().mean().item()

    vlad_recall, gem_recall = recall_at_1(vlad), recall_at_1(gem)
    assert vlad_recall > 0.3  # measured 0.48 with this seed; chance is about 0.045
    assert vlad_recall > gem_recall


def test_sparse_head_learns_to_retrieve_with_the_paper_losses():
    """A few AdamW steps on AP + decorrelation loss make noisy views of 6 places retrievable."""
    from supergf.losses import ap_loss, attention_decorrelation_loss

    places = [random_features(24, seed=100 + i) for i in range(6)]

    def noisy_views(seed: int) -> SparseBatch:
        g = torch.Generator().manual_seed(seed)
        return SparseBatch.from_features([
            LocalFeatures(p.keypoints + torch.randn(24, 2, generator=g) * 4, p.scores,
                          p.descriptors + 0.15 * torch.randn(24, 16, generator=g), p.image_size)
            for p in places
        ])

    model = small_sparse()
    labels = torch.eye(6)
    held_out = (noisy_views(-1), noisy_views(-2))

    def held_out_loss() -> float:
        with torch.no_grad():
            return ap_loss(model(held_out[0]) @ model(held_out[1]).T, labels).item()

    before = held_out_loss()
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for step in range(12):
        queries, alpha = model.forward_with_attention(noisy_views(2 * step))
        database = model(noisy_views(2 * step + 1))
        loss = ap_loss(queries @ database.T, labels) + 0.1 * attention_decorrelation_loss(alpha)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    # At initialisation every image gets nearly the same descriptor: all pairs share one AP bin (measured 0.80 -> 0.49).
    assert held_out_loss() < 0.75 * before


def test_whitening_fit_centres_and_whitens_the_sample():
    from supergf.models.whitening import Whitening

    torch.manual_seed(0)
    common = torch.rand(16) * 5
    pooled = common + torch.randn(400, 16) @ torch.diag(torch.linspace(0.1, 2.0, 16))
    whitening = Whitening(16)
    whitening.fit(pooled, shrink=0.0)
    out = whitening(pooled)
    torch.testing.assert_close(out.mean(0), torch.zeros(16), atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.cov(out.T), torch.eye(16), atol=1e-3, rtol=0)
    before = F.normalize(pooled, dim=1) @ F.normalize(pooled, dim=1).T
    after = F.normalize(out, dim=1) @ F.normalize(out, dim=1).T
    assert before.mean() > 0.75 and after.mean().abs() < 0.05  # the common component is gone


def test_whitening_centre_only_subtracts_the_mean():
    from supergf.models.whitening import Whitening

    pooled = torch.rand(64, 16) * 3 + 1
    whitening = Whitening(16)
    whitening.centre(pooled)
    torch.testing.assert_close(whitening(pooled), pooled - pooled.mean(dim=0))


def test_whitened_head_saves_and_loads(tmp_path):
    head = SuperGFDense(in_dim=8, dim=16, depth=1, heads=2, mlp_dim=32, out_dim=16, whiten=True).eval()
    head.whitening.fit(torch.rand(64, 16))
    x = torch.rand(2, 8, 6, 8)
    loaded = SuperGFDense.from_pretrained(head.save_pretrained(tmp_path / "w.safetensors"))
    torch.testing.assert_close(loaded(x), head(x), atol=2e-3, rtol=0)  # fp16 file


def test_shipped_weights_match_the_registry_and_load_strictly():
    from supergf.models.registry import SHIPPED
    from supergf.weights import sha256_of

    assert SHIPPED, "no preset ships weights"
    total = 0
    for name, sha in ((name, weights.sha256) for name, weights in SHIPPED.items()):
        spec = get_preset(name)
        assert sha256_of(spec.weight_file) == sha
        total += spec.weight_file.stat().st_size
        model = load_global_model(name)
        if spec.head.startswith("SuperGF"):  # exported with the closed-form whitening, not the centring
            weight = model.head.whitening.linear.weight.float()
            assert not torch.allclose(weight, torch.eye(*weight.shape))
        if spec.input_kind == "dense":
            inputs = torch.rand(2, spec.in_dim, 30, 40)
        else:
            inputs = SparseBatch.from_features([random_features(n, dim=spec.in_dim, seed=n) for n in (50, 7)])
        with torch.no_grad():
            desc = model.head(inputs)
        assert desc.shape == (2, spec.out_dim) and torch.allclose(desc.norm(dim=1), torch.ones(2), atol=1e-3)
    assert total <= 40e6  # the package budget for all shipped heads


def test_the_pair_preset_averages_the_shipped_sparse_and_dense_heads_cosines():
    pair, sparse, dense = (load_global_model(f"supergf-{kind}-xfeat") for kind in ("pair", "sparse", "dense"))
    assert (pair.dim, get_preset(pair.preset.name).out_dim, pair.keypoints) == (2048, 2048, sparse.keypoints)
    assert pair.uses_dense and pair.reads_keypoints and get_preset("supergf-pair-xfeat").trained
    assert pair.identity.endswith(f"weights={sparse.weights}+{dense.weights} keypoints=1024")
    features = [random_features(n, dim=64, size=(320, 240), seed=n) for n in (1500, 300, 40)]
    for i, f in enumerate(features):
        f.dense = torch.randn(64, 30, 40, generator=torch.Generator().manual_seed(i))
    joined, alone_sparse, alone_dense = pair.describe(features), sparse.describe(features), dense.describe(features)
    assert_unit_rows(torch.from_numpy(joined))
    np.testing.assert_allclose(joined @ joined.T, (alone_sparse @ alone_sparse.T + alone_dense @ alone_dense.T) / 2,
                               atol=1e-5)


def test_the_pair_preset_has_no_file_and_no_training_of_its_own(tmp_path):
    path = small_dense().save_pretrained(tmp_path / "head.safetensors")
    with pytest.raises(ModelFileError, match="joins the heads of supergf-sparse-xfeat and supergf-dense-xfeat.*drop weights="):
        load_global_model("supergf-pair-xfeat", weights=path)
    from supergf.training.config import ConfigError, TrainConfig

    with pytest.raises(ConfigError, match="supergf-pair-xfeat joins the trained heads .* train those presets"):
        TrainConfig(preset="supergf-pair-xfeat")
    with pytest.raises(ValueError, match="joins a sparse and a dense head"):
        SuperGFPair(sparse=small_dense(), dense=small_dense())


def small_slots_from(gem: SuperGFSparse, slot_dim: int = 8) -> SuperGFSparse:
    """A "slots" head on gem's clustering, its readout fitted to random images."""
    head = SuperGFSparse(**{**gem.config, "readout": "slots", "slot_dim": slot_dim, "whiten": True}).eval()
    head.load_body_from(gem)
    sample = (SparseBatch.from_features([random_features(n, seed=100 + i + n) for n in (20, 35, 60)]) for i in range(8))
    head.fit_slot_readout(sample)
    return head


def test_slot_readout_keeps_each_slot_in_place_and_zeroes_an_image_without_keypoints():
    head = small_slots_from(small_sparse())
    batch = SparseBatch.from_features([random_features(30, seed=1), random_features(0, seed=2)])
    with torch.no_grad():
        clusters, alpha = head.clusters(batch)
        slots = head.slot_readout(clusters, alpha.sum(dim=-1) > 0).view(2, 8, 8)
    components = head.slot_readout.components
    torch.testing.assert_close(components @ components.T, torch.eye(8), atol=1e-5, rtol=0)
    assert torch.equal(slots[1], torch.zeros_like(slots[1]))
    torch.testing.assert_close(slots[0].norm(dim=-1), torch.full((8,), 8**-0.5), atol=1e-5, rtol=0)  # equal shares
    projected = F.normalize(clusters[0] @ components.T - head.slot_readout.offsets, dim=-1) * 8**-0.5
    torch.testing.assert_close(slots[0], projected, atol=1e-5, rtol=0)  # slot k stays in block k


def test_slot_readout_centres_each_slot_on_its_own_mean_over_the_images_that_attend_to_it():
    generator = torch.Generator().manual_seed(3)
    offsets = torch.randn(3, 6, generator=generator) * 10  # each slot's vectors far from the others'
    clusters = offsets + torch.randn(40, 3, 6, generator=generator)
    attended = torch.ones(40, 3, dtype=torch.bool)
    attended[:25, 1] = False  # slot 1: only the last 15 images attend to it
    attended[:, 2] = False  # slot 2: no image does
    means = slot_means(clusters, attended).float()
    torch.testing.assert_close(means[0], clusters[:, 0].mean(dim=0))
    torch.testing.assert_close(means[1], clusters[25:, 1].mean(dim=0))
    torch.testing.assert_close(means[2], clusters[attended].mean(dim=0))  # no image: the overall mean
    readout = SlotReadout(slots=3, dim=6, slot_dim=2)
    readout.fit(clusters, attended)
    torch.testing.assert_close(readout.offsets, means @ readout.components.T, atol=1e-4, rtol=0)
    residuals = (clusters - means)[attended]
    principal = torch.linalg.svd(residuals, full_matrices=False)[2][:2]
    torch.testing.assert_close((readout.components @ principal.T).abs(), torch.eye(2), atol=1e-4, rtol=0)
    # the slots' offsets are gone (variance ~1, the noise's): a shared mean would leave them (~100)
    assert (residuals @ readout.components.T).var(dim=0).max() < 3


def test_slots_readout_descriptors_are_unit_and_ignore_keypoint_order():
    head = small_slots_from(small_sparse())
    features = random_features(40, seed=5)
    order = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    shuffled = LocalFeatures(features.keypoints[order], features.scores[order], features.descriptors[order],
                             features.image_size)
    with torch.no_grad():
        out = head(SparseBatch.from_features([features, shuffled, random_features(0, seed=6)]))
    assert out.shape == (3, SMALL["out_dim"])
    assert_unit_rows(out)  # no keypoint at all: the whitening's constant, still a unit row
    torch.testing.assert_close(out[0], out[1], atol=1e-5, rtol=0)
    assert not hasattr(head, "encoder")  # the "slots" readout builds no encoder


def test_slots_readout_whitening_decorrelates_its_sample_down_to_out_dim():
    head = small_slots_from(small_sparse())
    batches = [SparseBatch.from_features([random_features(n, seed=100 + i + n) for n in (20, 35, 60)]) for i in range(8)]
    with torch.no_grad():
        whitened = torch.cat([head.whitened(head.pooled(b)) for b in batches])
    assert head.whitening.linear.weight.shape == (SMALL["out_dim"], 8 * 8)
    covariance = torch.cov(whitened.T)
    off_diagonal = covariance - torch.diag(covariance.diagonal())
    assert off_diagonal.abs().max() < 1e-3 and whitened.mean(dim=0).abs().max() < 1e-4
    with pytest.raises(ValueError, match="no centring-only state"):
        head.whitening.centre(whitened)


def test_a_clustering_moves_only_between_readouts_of_one_body():
    gem = small_sparse()
    head = small_slots_from(gem)
    for name, tensor in gem.clustering.state_dict().items():
        assert torch.equal(head.clustering.state_dict()[name], tensor)
    other = SuperGFSparse(**{**gem.config, "dim": 16, "readout": "slots", "whiten": True})
    with pytest.raises(ValueError, match="differs"):
        other.load_body_from(gem)
    with pytest.raises(ValueError, match="readout"):
        SuperGFSparse(desc_dim=16, readout="vlad")
    with pytest.raises(ValueError, match="whiten=True"):
        SuperGFSparse(desc_dim=16, readout="slots", whiten=False)
    with pytest.raises(ValueError, match="raise slot_dim"):
        SuperGFSparse(desc_dim=16, slots=8, slot_dim=4, out_dim=48, readout="slots", whiten=True)


def test_the_sparse_xfeat_presets_read_slots_of_one_length_and_the_others_the_papers_gem():
    lengths = set()
    for name in ("supergf-sparse-xfeat", "supergf-sparse-xfeat-paper-sized"):
        kwargs = get_preset(name).head_kwargs
        assert kwargs["readout"] == "slots"
        lengths.add(kwargs["slots"] * kwargs["slot_dim"])
    assert lengths == {4096}
    for name in ("supergf-sparse-sift", "supergf-sparse-sift-paper", "supergf-sparse-xfeat-paper"):
        assert get_preset(name).head_kwargs.get("readout", "gem") == "gem"


def test_the_paper_presets_are_exactly_the_papers_architecture_and_sizes():
    sizes = {"dim": 512, "depth": 3, "heads": 8, "mlp_dim": 1024, "out_dim": 1024, "whiten": False}
    papers = [preset for name, preset in PRESETS.items() if name.endswith("-paper")]
    assert {p.name for p in papers} >= {"supergf-sparse-xfeat-paper", "supergf-dense-xfeat-paper"}
    for preset in papers:
        kwargs = {k: v for k, v in preset.head_kwargs.items() if k not in ("in_dim", "desc_dim")}
        extra = {"slots": 512, "iterations": 6} if preset.head == "SuperGFSparse" else {}
        assert kwargs == {**sizes, **extra}, preset.name
        assert (preset.resolution, preset.scales, preset.keypoints) == ((640, 480), (1.0,), None), preset.name


def test_only_the_dense_xfeat_presets_centre_their_tokens_and_the_file_holds_fitted_means():
    for name in ("supergf-dense-xfeat", "supergf-dense-xfeat-paper-sized"):
        assert get_preset(name).head_kwargs["token_centring"] == 0.5
    for name in ("supergf-dense-sift", "supergf-dense-sift-paper", "supergf-dense-xfeat-paper"):
        assert "token_centring" not in get_preset(name).head_kwargs
    means = load_global_model("supergf-dense-xfeat").head.token_means
    assert torch.isfinite(means).all() and means.abs().max() > 0


def test_models_json_lists_every_preset_with_its_passes_and_each_shipped_file_its_provenance(capsys):
    import json

    from supergf.cli.main import main
    from supergf.models.registry import SHIPPED, WEIGHTS_DIR
    from supergf.training.config import shipped_configs
    from supergf.weights import sha256_of

    assert main(["models", "--json"]) == 0
    entries = {entry["name"]: entry for entry in json.loads(capsys.readouterr().out)}
    assert set(entries) == set(PRESETS)
    assert entries["supergf-dense-xfeat"]["passes"] == {
        "resolution": [320, 240], "scales": [1.0, 2 ** 0.5], "upscale": True, "head_denoise_above": 4.0,
        "upscale_side": 320}
    assert entries["supergf-dense-sift"]["passes"]["upscale_side"] is None
    shipped = {name: entry["weights"] for name, entry in entries.items() if entry["weights"]}
    assert set(shipped) == set(SHIPPED) == {path.stem for path in WEIGHTS_DIR.glob("*.safetensors")}
    configs = set(shipped_configs())
    for name, weights in shipped.items():
        assert sha256_of(WEIGHTS_DIR / weights["file"]) == weights["sha256"], name
        provenance = weights["provenance"]
        assert set(provenance["configs"]) <= configs and len(provenance["commit"]) == 40, name
        assert provenance["command"].endswith(f"supergf train --config {provenance['configs'][-1]}"), name
        assert set(provenance["figures"]["eval_real"]) == {"corridor", "corridor-night", "corridor-tiny",
                                                           "photos-night"}, name


@pytest.fixture(scope="module")
def fountain_xfeat(weights_dir, strecha_dir) -> list[LocalFeatures]:
    """XFeat features (with dense maps) of two fountain photos at the shipped heads' 320 px."""
    from supergf.features import get_frontend
    from supergf.io.images import read_image, resize_max

    images = [resize_max(read_image(path), 320) for path in sorted((strecha_dir / "images").glob("*.jpg"))[:2]]
    return get_frontend("xfeat", precision="fp32").extract(images, max_keypoints=2048, dense=True)


@pytest.mark.parametrize("preset", ["supergf-sparse-xfeat", "supergf-dense-xfeat", "supergf-pair-xfeat"])
def test_a_bf16_head_gives_the_fp32_descriptor(fountain_xfeat, preset):
    fp32, bf16 = load_global_model(preset, precision="fp32"), load_global_model(preset, precision="bf16")
    assert (fp32.precision, bf16.precision) == ("fp32", "bf16")
    first, second = fp32.describe(fountain_xfeat), bf16.describe(fountain_xfeat)
    assert second.dtype == np.float32
    assert_unit_rows(torch.from_numpy(second))
    assert (first * second).sum(axis=1).min() > 0.999
    # the two photos stay as far apart as in fp32
    assert abs(float(first[0] @ first[1]) - float(second[0] @ second[1])) < 0.01


def test_a_bf16_head_keeps_its_pooling_and_whitening_in_fp32():
    head = load_global_model("supergf-pair-xfeat", precision="bf16").head
    sparse, dense = head.sparse, head.dense
    assert sparse.clustering.to_k.weight.dtype == torch.bfloat16 and sparse.slot_readout.components.dtype == torch.bfloat16
    assert dense.encoder.norm.weight.dtype == torch.bfloat16
    assert {sparse.whitening.linear.weight.dtype, dense.whitening.linear.weight.dtype, dense.gem.p.dtype,
            dense.tokenizer.weight.dtype, dense.token_means.dtype} == {torch.float32}


def test_a_head_without_a_bf16_path_computes_in_fp32_whatever_the_precision():
    model = load_global_model("netvlad-xfeat", precision="bf16")
    assert model.precision == "fp32"
    assert {p.dtype for p in model.head.parameters()} == {torch.float32}
