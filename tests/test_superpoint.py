"""SuperPoint frontend: both published weight layouts load strictly and run; wrong files are rejected.

The published weights are not available here, so the state dicts are built with random values in
the published layouts (key names and shapes as released upstream), independently of our module.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from supergf.features import get_frontend
from supergf.features.superpoint import SuperPoint, SuperPointNet
from supergf.io.images import read_image, resize_max
from supergf.weights import WeightsError

# Magic Leap superpoint_v1.pth: plain convs with bias.
V1_CONVS = {
    "conv1a": (64, 1, 3),
    "conv1b": (64, 64, 3),
    "conv2a": (64, 64, 3),
    "conv2b": (64, 64, 3),
    "conv3a": (128, 64, 3),
    "conv3b": (128, 128, 3),
    "conv4a": (128, 128, 3),
    "conv4b": (128, 128, 3),
    "convPa": (256, 128, 3),
    "convPb": (65, 256, 1),
    "convDa": (256, 128, 3),
    "convDb": (256, 256, 1),
}
# rpautrat superpoint_v6_from_tf.pth: blocks of conv (with bias) and BatchNorm.
V6_BLOCKS = {
    "backbone.0.0": (64, 1, 3),
    "backbone.0.1": (64, 64, 3),
    "backbone.1.0": (64, 64, 3),
    "backbone.1.1": (64, 64, 3),
    "backbone.2.0": (128, 64, 3),
    "backbone.2.1": (128, 128, 3),
    "backbone.3.0": (128, 128, 3),
    "backbone.3.1": (128, 128, 3),
    "detector.0": (256, 128, 3),
    "detector.1": (65, 256, 1),
    "descriptor.0": (256, 128, 3),
    "descriptor.1": (256, 256, 1),
}


def conv(generator, c_out, c_in, k) -> dict[str, torch.Tensor]:
    std = (2.0 / (c_in * k * k)) ** 0.5
    return {
        "weight": torch.randn(c_out, c_in, k, k, generator=generator) * std,
        "bias": torch.randn(c_out, generator=generator) * 0.01,
    }


def v1_state(seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {f"{name}.{p}": t for name, shape in V1_CONVS.items() for p, t in conv(generator, *shape).items()}


def v6_state(seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for name, (c_out, c_in, k) in V6_BLOCKS.items():
        state.update({f"{name}.conv.{p}": t for p, t in conv(generator, c_out, c_in, k).items()})
        state[f"{name}.bn.weight"] = 1 + 0.1 * torch.randn(c_out, generator=generator)
        state[f"{name}.bn.bias"] = 0.1 * torch.randn(c_out, generator=generator)
        state[f"{name}.bn.running_mean"] = 0.1 * torch.randn(c_out, generator=generator)
        state[f"{name}.bn.running_var"] = 0.5 + torch.rand(c_out, generator=generator)
        state[f"{name}.bn.num_batches_tracked"] = torch.tensor(1000)
    return state


LAYOUTS = {"v1": v1_state, "v6": v6_state}


@pytest.fixture(scope="module")
def fountain(strecha_dir) -> np.ndarray:
    return resize_max(read_image(strecha_dir / "images" / "0003.jpg"), 500)


@pytest.fixture
def saved(tmp_path):
    def save(state: dict[str, torch.Tensor], name: str = "superpoint.pth"):
        path = tmp_path / name
        torch.save(state, path)
        return path

    return save


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_published_layout_loads_every_tensor(layout, saved):
    state = LAYOUTS[layout]()
    net = SuperPointNet.from_pretrained(saved(state))
    loaded = net.state_dict()
    assert len(loaded) == len(state)
    # The first conv and the descriptor's last conv hold exactly the file's values.
    first = "conv1a.weight" if layout == "v1" else "backbone.0.0.conv.weight"
    last = "convDb.bias" if layout == "v1" else "descriptor.1.conv.bias"
    assert torch.equal(loaded["backbone.0.0.conv.weight"], state[first])
    assert torch.equal(loaded["descriptor.1.conv.bias"], state[last])
    assert any("bn" in key for key in loaded) == (layout == "v6")


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_extract_end_to_end_with_random_weights(layout, saved, fountain):
    frontend = SuperPoint.from_pretrained(saved(LAYOUTS[layout]()))
    image = fountain[:331, :497]  # neither side a multiple of 8
    (features,) = frontend.extract([image], max_keypoints=300, dense=True)
    assert features.image_size == (497, 331)
    assert features.num_keypoints == 300
    assert features.descriptors.shape == (300, 256)
    assert torch.allclose(features.descriptors.norm(dim=1), torch.ones(300), atol=1e-5)
    keypoints = features.keypoints
    assert (keypoints >= 4).all() and (keypoints[:, 0] < 497 - 4).all() and (keypoints[:, 1] < 331 - 4).all()
    assert torch.equal(keypoints, keypoints.round())  # pixel-accurate detections, no sub-pixel shift
    assert (features.scores > 0.005).all() and (features.scores[:-1] >= features.scores[1:]).all()
    # The 128-channel encoder output covers the image padded to 504 x 336.
    assert features.dense.shape == (128, 42, 63) and features.dense_stride == 8


def test_batch_equals_one_by_one(saved, fountain):
    frontend = SuperPoint.from_pretrained(saved(v6_state()))
    small = fountain[:120, :160]
    images = [small, np.ascontiguousarray(small[::-1]), fountain[:96, :104]]
    batched = frontend.extract(images, max_keypoints=200)
    for image, together in zip(images, batched):
        (alone,) = frontend.extract([image], max_keypoints=200)
        assert torch.equal(alone.keypoints, together.keypoints)
        assert torch.allclose(alone.descriptors, together.descriptors, atol=1e-5)


def test_flat_image_and_registry(saved, monkeypatch):
    path = saved(v6_state(), name="superpoint_v6_from_tf.pth")
    monkeypatch.setenv("SUPERGF_WEIGHTS_DIR", str(path.parent))
    frontend = get_frontend("superpoint", detection_threshold=0.99)
    assert (frontend.name, frontend.descriptor_dim, frontend.dense_dim) == ("superpoint", 256, 128)
    (features,) = frontend.extract([np.full((64, 80, 3), 90, dtype=np.uint8)], max_keypoints=100, dense=True)
    assert features.keypoints.shape == (0, 2) and features.scores.shape == (0,)
    assert features.descriptors.shape == (0, 256)
    assert features.dense.shape == (128, 8, 10)


def test_unknown_layout_is_rejected(saved):
    path = saved({"encoder.weight": torch.zeros(3)}, name="other.pth")
    with pytest.raises(WeightsError, match="other.pth is not a SuperPoint checkpoint"):
        SuperPoint.from_pretrained(path)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_partial_file_is_rejected(layout, saved):
    state = LAYOUTS[layout]()
    dropped = "convDb.weight" if layout == "v1" else "descriptor.1.bn.running_var"
    del state[dropped]
    with pytest.raises(WeightsError, match=f"partial.pth looks like a SuperPoint {layout}.*{dropped.split('.')[0]}"):
        SuperPoint.from_pretrained(saved(state, name="partial.pth"))


def test_wrong_shape_is_rejected(saved):
    state = v1_state()
    state["convPb.weight"] = torch.zeros(64, 256, 1, 1)
    with pytest.raises(WeightsError, match="wrong.pth looks like a SuperPoint v1"):
        SuperPoint.from_pretrained(saved(state, name="wrong.pth"))


def test_missing_weights_are_fetched_from_upstream(monkeypatch, tmp_path):
    monkeypatch.setenv("SUPERGF_WEIGHTS_DIR", str(tmp_path))
    with pytest.raises(AssertionError, match="tried to download"):
        SuperPoint(variant="v6")  # not found locally: the download is attempted (and refused in tests)
    with pytest.raises(ValueError, match="unknown SuperPoint variant"):
        SuperPoint(variant="v2")
