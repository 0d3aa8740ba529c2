"""Unit tests of the sift, dsift and aliked frontends: contract, conventions, batching, edge cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from supergf.features import get_frontend
from supergf.features.dsift import grid_centres
from supergf.features.sift import rootsift
from supergf.io.images import read_image, resize_max


@pytest.fixture(scope="module")
def photo(strecha_dir) -> np.ndarray:
    """A real photo, 320 x 213."""
    return resize_max(read_image(strecha_dir / "images" / "0005.jpg"), 320)


@pytest.fixture(scope="module")
def aliked(weights_dir):
    return get_frontend("aliked")


@pytest.fixture(scope="module")
def dsift():
    return get_frontend("dsift")


def blob_image(height: int = 200, width: int = 260, sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian blobs at known sub-pixel centres (pixel centres at integers): (image RGB uint8, centres (N, 2))."""
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(20, width - 19, 24.0), np.arange(20, height - 19, 24.0)), -1)
    centres = grid.reshape(-1, 2) + rng.uniform(-3, 3, (grid.size // 2, 2))
    ys, xs = np.mgrid[0:height, 0:width]
    d2 = (xs[None] - centres[:, 0, None, None]) ** 2 + (ys[None] - centres[:, 1, None, None]) ** 2
    image = np.clip(30 + 200 * np.exp(-d2 / (2 * sigma**2)).sum(0), 0, 255).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=-1), centres


def offsets_to_nearest(keypoints: np.ndarray, centres: np.ndarray, radius: float = 2.0) -> np.ndarray:
    """(M, 2) keypoint minus nearest centre, for the keypoints within `radius` of one."""
    diff = keypoints[:, None] - centres[None]
    dist = np.linalg.norm(diff, axis=-1)
    nearest = dist.argmin(1)
    close = dist[np.arange(len(keypoints)), nearest] < radius
    return diff[np.arange(len(keypoints)), nearest][close]


# ---------------------------------------------------------------- contract, all three


@pytest.fixture(params=["sift", "dsift", "aliked"])
def frontend(request):
    if request.param == "aliked":
        return request.getfixturevalue("aliked")
    return get_frontend(request.param)


def test_flat_image_gives_empty_but_shaped_features(frontend):
    features = frontend.extract([np.full((96, 130, 3), 128, np.uint8)])[0]
    assert features.keypoints.shape == (0, 2)
    assert features.scores.shape == (0,)
    assert features.descriptors.shape == (0, frontend.descriptor_dim)
    assert features.image_size == (130, 96)


def test_odd_size_grayscale_like_input(frontend, photo):
    gray = cv2.cvtColor(photo[:197, :261], cv2.COLOR_RGB2GRAY)
    image = np.repeat(gray[..., None], 3, axis=-1)
    features = frontend.extract([image], max_keypoints=300)[0]
    assert features.image_size == (261, 197)
    assert 50 <= features.num_keypoints <= 300
    assert features.descriptors.shape == (features.num_keypoints, frontend.descriptor_dim)
    assert (features.keypoints >= -0.5).all()
    assert (features.keypoints[:, 0] <= 260.5).all() and (features.keypoints[:, 1] <= 196.5).all()
    assert torch.allclose(features.descriptors.norm(dim=1), torch.ones(features.num_keypoints), atol=1e-4)
    assert (features.scores[:-1] >= features.scores[1:]).all(), "keypoints are returned best first"


def test_max_keypoints_is_a_cap(frontend, photo):
    few = frontend.extract([photo], max_keypoints=50)[0]
    many = frontend.extract([photo], max_keypoints=5000)[0]
    assert few.num_keypoints == 50 < many.num_keypoints
    assert torch.equal(few.keypoints, many.keypoints[:50])


def test_no_images_give_no_features(frontend):
    assert frontend.extract([]) == []


# ---------------------------------------------------------------- sift


def test_rootsift_is_the_root_of_the_l1_normalised_histogram():
    histogram = torch.tensor([[4.0, 0.0, 12.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    out = rootsift(histogram)
    assert torch.allclose(out[0], torch.tensor([0.5, 0.0, 0.75**0.5, 0.0]))
    assert torch.equal(out[1], torch.zeros(4)), "an empty histogram stays zero, not NaN"


@pytest.mark.parametrize("use_rootsift", [True, False])
def test_sift_descriptors_are_unit_l2(photo, use_rootsift):
    features = get_frontend("sift", rootsift=use_rootsift).extract([photo])[0]
    assert features.num_keypoints > 200
    assert torch.allclose(features.descriptors.norm(dim=1), torch.ones(features.num_keypoints), atol=1e-5)
    assert (features.descriptors >= 0).all()


def test_sift_rootsift_differs_from_plain_sift(photo):
    root = get_frontend("sift", rootsift=True).extract([photo])[0]
    plain = get_frontend("sift", rootsift=False).extract([photo])[0]
    assert torch.equal(root.keypoints, plain.keypoints)
    assert torch.allclose(root.descriptors, rootsift(plain.descriptors), atol=1e-5)
    assert not torch.allclose(root.descriptors, plain.descriptors, atol=1e-2)


def test_sift_keypoints_have_pixel_centres_at_integers():
    image, centres = blob_image()
    features = get_frontend("sift").extract([image])[0]
    offsets = offsets_to_nearest(features.keypoints.numpy(), centres)
    assert len(offsets) >= 0.9 * len(centres)
    assert np.abs(np.median(offsets, axis=0)).max() < 0.05
    # OpenCV's default first-octave upscale is off by a quarter pixel: the test sees that bias
    default = cv2.SIFT_create().detect(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    bias = np.median(offsets_to_nearest(cv2.KeyPoint_convert(default), centres), axis=0)
    assert np.all(np.abs(bias - 0.25) < 0.1)


def test_sift_dense_map_is_the_dense_sift_map(photo):
    sift = get_frontend("sift").extract([photo], dense=True)[0]
    dsift = get_frontend("dsift").extract([photo], dense=True)[0]
    torch.testing.assert_close(sift.dense, dsift.dense)
    assert sift.num_keypoints > 0 and get_frontend("sift").extract([photo])[0].dense is None


# ---------------------------------------------------------------- dsift


def test_dsift_dense_map_shape_and_norm(dsift, photo):
    image = photo[:203, :317]
    features = dsift.extract([image], dense=True)[0]
    assert features.dense.shape == (128, 203 // 8, 317 // 8)
    assert features.dense_stride == 8
    assert torch.allclose(features.dense.norm(dim=0), torch.ones(203 // 8, 317 // 8), atol=1e-4)
    assert dsift.extract([image], dense=False)[0].dense is None


def test_dsift_sparse_output_is_the_dense_map_at_cell_centres(dsift, photo):
    features = dsift.extract([photo], max_keypoints=100_000, dense=True)[0]
    cells = ((features.keypoints - 3.5) / 8).round().long()
    assert torch.equal(cells * 8 + 3.5, features.keypoints)
    assert torch.equal(features.descriptors, features.dense[:, cells[:, 1], cells[:, 0]].T)
    assert features.num_keypoints == features.dense.shape[1] * features.dense.shape[2], "every cell is textured"


def test_dsift_grid_centres():
    centres = grid_centres(17, 24)
    assert centres.tolist() == [[3.5, 3.5], [11.5, 3.5], [19.5, 3.5], [3.5, 11.5], [11.5, 11.5], [19.5, 11.5]]


def spatial_mass(dense: torch.Tensor) -> torch.Tensor:
    """RootSIFT (128, h, w) -> (4, 4, h, w) gradient mass of each spatial bin (summed over the 8 angles)."""
    return (dense**2).reshape(8, 4, 4, *dense.shape[1:]).sum(0)


def test_dsift_windows_are_centred_on_the_cells(dsift):
    """A mirror-symmetric image gives mirrored descriptor windows only if each window is centred on its cell."""
    rng = np.random.default_rng(1)
    half = cv2.GaussianBlur((rng.random((64, 48, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    symmetric = np.ascontiguousarray(np.concatenate([half, half[:, ::-1]], axis=1))
    mass = spatial_mass(dsift.extract([symmetric], dense=True)[0].dense)
    assert (mass - mass.flip(1).flip(3)).abs().max() < 1e-5
    # the same image moved by one pixel is not symmetric about the grid: the check can fail
    moved = spatial_mass(dsift.extract([np.roll(symmetric, 1, axis=1)], dense=True)[0].dense)
    assert (moved - moved.flip(1).flip(3))[..., 1:-1].abs().max() > 0.02


def test_dsift_batch_equals_one_by_one(dsift, photo):
    images = [photo, np.ascontiguousarray(photo[::-1]), photo[:100, :150]]
    batched = dsift.extract(images, dense=True)
    for image, together in zip(images, batched):
        alone = dsift.extract([image], dense=True)[0]
        assert torch.allclose(alone.dense, together.dense, atol=1e-6)
        assert torch.equal(alone.keypoints, together.keypoints)


def test_dsift_rejects_images_smaller_than_its_window(dsift):
    with pytest.raises(ValueError, match="16x16"):
        dsift.extract([np.zeros((12, 40, 3), np.uint8)])


# ---------------------------------------------------------------- aliked


def test_aliked_weights_come_from_the_hub_cache_without_download(aliked):
    import torch.hub
    from pathlib import Path

    assert (Path(torch.hub.get_dir()) / "checkpoints" / "aliked-n16.pth").is_file()
    assert not aliked.model.training


def test_aliked_matches_kornias_own_forward(aliked, photo):
    ours = aliked.extract([photo], max_keypoints=100_000)[0]
    theirs = aliked.model(torch.from_numpy(photo).permute(2, 0, 1)[None].float() / 255)[0]
    above = theirs.keypoint_scores > aliked.detection_threshold
    order = theirs.keypoint_scores[above].argsort(descending=True, stable=True)
    assert torch.allclose(ours.keypoints, theirs.keypoints[above][order], atol=1e-4)
    assert torch.allclose(ours.descriptors, theirs.descriptors[above][order], atol=1e-4)


def test_aliked_scores_are_the_score_map_at_the_keypoints(aliked, photo):
    """Reading kornia's score map with pixel centres at integers gives back each keypoint's score."""
    features = aliked.extract([photo])[0]
    with torch.inference_mode():
        _, score_map = aliked.model.extract_dense_map(torch.from_numpy(photo).permute(2, 0, 1)[None].float() / 255)
    xy = features.keypoints.numpy()
    sampled = cv2.remap(score_map[0, 0].numpy(), xy[:, 0:1], xy[:, 1:2], cv2.INTER_LINEAR)[:, 0]
    assert np.allclose(sampled, features.scores.numpy(), atol=2e-3)
    half_pixel_off = cv2.remap(score_map[0, 0].numpy(), xy[:, 0:1] + 0.5, xy[:, 1:2] + 0.5, cv2.INTER_LINEAR)[:, 0]
    assert not np.allclose(half_pixel_off, features.scores.numpy(), atol=2e-3)


def test_aliked_keypoints_move_with_the_image(aliked, photo):
    """A crop by (32, 64) px moves interior keypoints by that much, up to the network's own ~0.1 px wobble.

    Keypoints scaled as if kornia's [-1, 1] spanned W rather than W - 1 pixel centres are off by ~0.5 px.
    """
    full = aliked.extract([photo[:192, :288]], max_keypoints=100_000)[0].keypoints
    crop = aliked.extract([photo[64:192, 32:288]], max_keypoints=100_000)[0].keypoints

    def median_distance(keypoints: torch.Tensor) -> float:
        moved = keypoints + torch.tensor([32.0, 64.0])
        interior = (moved[:, 0] > 48) & (moved[:, 0] < 270) & (moved[:, 1] > 80) & (moved[:, 1] < 175)
        assert interior.sum() > 30
        return torch.cdist(moved[interior], full).min(dim=1).values.median().item()

    assert median_distance(crop) < 0.25
    assert median_distance(crop * 256 / 255) > 0.4


def test_aliked_batch_equals_one_by_one(aliked, photo):
    images = [photo, np.ascontiguousarray(photo[:, ::-1]), photo[:150, :200]]
    batched = aliked.extract(images, dense=True)
    for image, together in zip(images, batched):
        alone = aliked.extract([image], dense=True)[0]
        assert torch.allclose(alone.keypoints, together.keypoints, atol=1e-4)
        assert torch.allclose(alone.descriptors, together.descriptors, atol=1e-4)
        assert torch.allclose(alone.dense, together.dense, atol=1e-4)


def test_aliked_dense_map_needs_one_full_cell(aliked):
    tiny = np.zeros((5, 40, 3), np.uint8)
    assert aliked.extract([tiny])[0].keypoints.shape == (0, 2)
    with pytest.raises(ValueError, match="8x8"):
        aliked.extract([tiny], dense=True)


def test_aliked_dense_map_shape_and_norm(aliked, photo):
    image = photo[:203, :317]
    with_dense = aliked.extract([image], dense=True)[0]
    assert with_dense.dense.shape == (128, 203 // 8, 317 // 8)
    assert torch.allclose(with_dense.dense.norm(dim=0), torch.ones(203 // 8, 317 // 8), atol=1e-4)
    sparse_only = aliked.extract([image], dense=False)[0]
    assert sparse_only.dense is None
    assert torch.equal(sparse_only.keypoints, with_dense.keypoints)
