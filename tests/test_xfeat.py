"""XFeat frontend: strict loading, accuracy under a known homography, batching and edge cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from supergf.features import get_frontend
from supergf.features.xfeat import XFeat
from supergf.io.images import read_image, resize_max
from supergf.matching.nn import nn_match
from supergf.weights import WeightsError

# A mild viewpoint change: scale ~0.9, a little rotation/shear and perspective.
HOMOGRAPHY = np.array([[0.9, 0.08, 30.0], [-0.06, 0.95, 20.0], [1e-4, -5e-5, 1.0]])
# Measured on fountain-P11 0000 / 0005 at 640 px, 1024 keypoints: repeatability 0.52 / 0.43 and
# precision 0.76 / 0.73 with xfeat.pt; 0.30 / 0.19 and 0.04 / 0.00 with its values shuffled.
MIN_REPEATABILITY = 0.35
MIN_PRECISION = 0.6
PIXEL_TOLERANCE = 3.0


@pytest.fixture(scope="module")
def xfeat(weights_dir) -> XFeat:
    return XFeat.from_pretrained(weights_dir / "xfeat.pt")


@pytest.fixture(scope="module")
def fountain_images(strecha_dir) -> list[np.ndarray]:
    return [resize_max(read_image(strecha_dir / "images" / f"{i:04d}.jpg"), 640) for i in (0, 5)]


def homography_metrics(frontend: XFeat, image: np.ndarray) -> tuple[float, float]:
    """(repeatability, mutual-NN precision) of `frontend` between `image` and its warp by HOMOGRAPHY."""
    height, width = image.shape[:2]
    warped = cv2.warpPerspective(image, HOMOGRAPHY, (width, height), flags=cv2.INTER_LINEAR)
    features0, features1 = frontend.extract([image, warped], max_keypoints=1024)
    projected = cv2.perspectiveTransform(features0.keypoints.double().numpy()[None], HOMOGRAPHY)[0]
    keypoints1 = features1.keypoints.double().numpy()
    visible = (projected >= 0).all(1) & (projected[:, 0] <= width - 1) & (projected[:, 1] <= height - 1)
    distances = np.linalg.norm(projected[:, None] - keypoints1[None], axis=-1)
    repeatability = float((distances[visible].min(1) < PIXEL_TOLERANCE).mean())
    matches, _ = nn_match(features0.descriptors, features1.descriptors, mutual=True)
    matched = matches.numpy() >= 0
    errors = np.linalg.norm(projected[matched] - keypoints1[matches.numpy()[matched]], axis=1)
    return repeatability, float((errors < PIXEL_TOLERANCE).mean())


def shuffled_copy(weights_dir) -> XFeat:
    """XFeat whose every float tensor holds its own values in a random order: a broken network."""
    broken = XFeat.from_pretrained(weights_dir / "xfeat.pt")
    generator = torch.Generator().manual_seed(0)
    state = {
        key: value.flatten()[torch.randperm(value.numel(), generator=generator)].view_as(value)
        if value.is_floating_point()
        else value
        for key, value in broken.net.state_dict().items()
    }
    broken.net.load_state_dict(state)
    return broken


def test_loads_strictly_through_registry(weights_dir, monkeypatch):
    monkeypatch.setenv("SUPERGF_WEIGHTS_DIR", str(weights_dir))
    frontend = get_frontend("xfeat")
    assert isinstance(frontend, XFeat)
    assert (frontend.name, frontend.descriptor_dim, frontend.dense_dim) == ("xfeat", 64, 64)
    assert not frontend.net.training


@pytest.mark.parametrize("change", ["missing key", "extra key", "wrong shape"])
def test_wrong_checkpoint_is_rejected_naming_the_file(weights_dir, tmp_path, change):
    state = torch.load(weights_dir / "xfeat.pt", map_location="cpu", weights_only=True)
    if change == "missing key":
        del state["keypoint_head.3.bias"]
    elif change == "extra key":
        state["extra.weight"] = torch.zeros(1)
    else:
        state["block1.0.layer.0.weight"] = torch.zeros(8, 1, 3, 3)
    path = tmp_path / "not_xfeat.pt"
    torch.save(state, path)
    with pytest.raises(WeightsError, match="not_xfeat.pt.*not an XFeat checkpoint"):
        XFeat.from_pretrained(path)


def test_network_equals_kornia_reference(xfeat, weights_dir, fountain_images):
    """kornia 0.9.2 ships an independent XFeat implementation: the same file must give the same maps."""
    import kornia.feature

    reference = kornia.feature.XFeatModel()
    reference.load_state_dict(torch.load(weights_dir / "xfeat.pt", map_location="cpu", weights_only=True))
    image = torch.from_numpy(fountain_images[1][:416].copy()).float().mean(-1)[None, None] / 255
    with torch.inference_mode():
        descriptors, logits, reliability = reference.eval()(image)
        dense, our_reliability, our_logits = xfeat.net(image)
    assert torch.allclose(dense, torch.nn.functional.normalize(descriptors, dim=1), atol=1e-5)
    assert torch.allclose(our_logits, logits, atol=1e-4)
    assert torch.allclose(our_reliability, reliability, atol=1e-5)


def test_not_a_state_dict_is_rejected(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([torch.zeros(3)], path)
    with pytest.raises(WeightsError, match="list.pt"):
        XFeat.from_pretrained(path)


@pytest.mark.parametrize("index", [0, 1])
def test_homography_repeatability_and_precision(xfeat, fountain_images, index):
    repeatability, precision = homography_metrics(xfeat, fountain_images[index])
    assert repeatability > MIN_REPEATABILITY
    assert precision > MIN_PRECISION


def test_thresholds_catch_a_broken_network(weights_dir, fountain_images):
    broken = shuffled_copy(weights_dir)
    for image in fountain_images:
        repeatability, precision = homography_metrics(broken, image)
        assert repeatability < MIN_REPEATABILITY and precision < MIN_PRECISION


def test_outputs_follow_the_contract(xfeat, fountain_images):
    image = fountain_images[0][:427, :633]  # neither side a multiple of 32
    (features,) = xfeat.extract([image], max_keypoints=500)
    assert features.image_size == (633, 427)
    assert features.num_keypoints == 500
    assert features.keypoints.dtype == torch.float32 and features.descriptors.shape == (500, 64)
    assert (features.keypoints >= -0.5).all() and (features.keypoints[:, 0] <= 633 - 0.5).all()
    assert (features.keypoints[:, 1] <= 427 - 0.5).all()
    assert torch.allclose(features.descriptors.norm(dim=1), torch.ones(500), atol=1e-5)
    assert (features.scores[:-1] >= features.scores[1:]).all() and (features.scores > 0).all()
    assert features.dense is None


def test_batch_equals_one_by_one(xfeat, fountain_images):
    images = [fountain_images[0][:256, :320], fountain_images[1][100:356, 200:520], fountain_images[0][:200, :232]]
    batched = xfeat.extract(images, max_keypoints=500)
    for image, together in zip(images, batched):
        (alone,) = xfeat.extract([image], max_keypoints=500)
        assert torch.equal(alone.keypoints, together.keypoints)
        assert torch.allclose(alone.descriptors, together.descriptors, atol=1e-5)
        assert torch.allclose(alone.scores, together.scores, atol=1e-6)


def test_flat_image_gives_empty_outputs(xfeat):
    gray = np.full((240, 320, 3), 128, dtype=np.uint8)
    (features,) = xfeat.extract([gray], max_keypoints=1024, dense=True)
    assert features.keypoints.shape == (0, 2)
    assert features.scores.shape == (0,)
    assert features.descriptors.shape == (0, 64)
    assert features.dense.shape == (64, 28, 40)  # 240 rows -> 224 for the network
    assert features.to_hloc()["descriptors"].shape == (64, 0)


def test_dense_map_for_odd_size(xfeat, rng):
    image = rng.integers(0, 256, size=(479, 641, 3), dtype=np.uint8)
    (features,) = xfeat.extract([image], max_keypoints=100, dense=True)
    # The network sees 640 x 448 (multiples of 32); its 1/8 map is 80 x 56 cells over the whole image.
    assert features.dense.shape == (64, 56, 80)
    assert features.dense_stride == 8
    assert torch.allclose(features.dense.norm(dim=0), torch.ones(56, 80), atol=1e-5)
    assert features.image_size == (641, 479)


def test_tiny_image_and_empty_list(xfeat, rng):
    image = rng.integers(0, 256, size=(20, 25, 3), dtype=np.uint8)
    (features,) = xfeat.extract([image], max_keypoints=10, dense=True)
    assert features.image_size == (25, 20)
    assert features.dense.shape == (64, 4, 4)
    assert features.num_keypoints <= 10
    assert xfeat.extract([]) == []


def test_bf16_network_finds_the_fp32_keypoints_with_the_same_descriptors(xfeat, weights_dir, fountain_images):
    bf16 = XFeat.from_pretrained(weights_dir / "xfeat.pt", precision="bf16")
    assert bf16.precision == "bf16" and bf16.net.keypoint_head[-1].weight.dtype == torch.float32
    image = fountain_images[0][:480, :640]
    # a budget above the detections: the keypoint head runs in fp32, so the sets are the same
    (exact,), (fast,) = xfeat.extract([image], max_keypoints=20000, dense=True), bf16.extract([image], max_keypoints=20000, dense=True)
    index = {tuple(point): i for i, point in enumerate(exact.keypoints.tolist())}
    assert len(index) == fast.num_keypoints == exact.num_keypoints > 1000
    order = torch.tensor([index[tuple(point)] for point in fast.keypoints.tolist()])
    cosine = torch.nn.functional.cosine_similarity(exact.descriptors[order], fast.descriptors, dim=1)
    assert cosine.min() > 0.99 and cosine.mean() > 0.9995
    assert (exact.scores[order] - fast.scores).abs().max() < 0.03
    assert fast.descriptors.dtype == fast.dense.dtype == torch.float32
    cells = torch.nn.functional.cosine_similarity(exact.dense, fast.dense, dim=0)
    assert cells.min() > 0.98 and cells.mean() > 0.999
