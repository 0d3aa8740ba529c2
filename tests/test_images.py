"""Reading images: every common kind is converted; every broken file is a clear, per-file error."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from supergf.io.images import (
    DENOISE_ABOVE, NOISE_SIGNAL_SIDE, ImageReadError, denoised, list_images, noise_sigma, noise_signal, read_image,
    resize_max, write_image_list,
)


@pytest.fixture
def photo(rng) -> np.ndarray:
    return (rng.random((48, 64, 3)) * 255).astype(np.uint8)


def test_rgb_jpeg_and_png(tmp_path, photo):
    Image.fromarray(photo).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), photo)
    Image.fromarray(photo).save(tmp_path / "a.jpg", quality=95)
    assert read_image(tmp_path / "a.jpg").shape == (48, 64, 3)


@pytest.mark.parametrize("mode", ["L", "RGBA", "CMYK", "P"])
def test_modes_are_converted_to_rgb8(tmp_path, photo, mode):
    path = tmp_path / ("a.jpg" if mode == "CMYK" else "a.png")
    Image.fromarray(photo).convert(mode).save(path)
    image = read_image(path)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert np.abs(image.astype(int) - photo.astype(int)).mean() < 60  # same picture, converted


def test_16_bit_png_is_scaled_not_clipped(tmp_path):
    ramp = np.tile(np.linspace(0, 65535, 64).astype(np.uint16), (32, 1))
    Image.fromarray(ramp).save(tmp_path / "deep.png")
    image = read_image(tmp_path / "deep.png")
    assert image.shape == (32, 64, 3)
    assert image[0, 0, 0] == 0 and image[0, -1, 0] == 255 and 100 < image[0, 32, 0] < 155


@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda p: None, "file not found"),
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_text("hello, I am text"), "not an image"),
    ],
)
def test_bad_files_raise_with_reason(tmp_path, make, reason):
    path = tmp_path / "bad.jpg"
    make(path)
    with pytest.raises(ImageReadError, match=reason) as err:
        read_image(path)
    assert "bad.jpg" in str(err.value)


def test_truncated_jpeg_is_rejected(tmp_path, photo):
    Image.fromarray(photo).save(tmp_path / "full.jpg", quality=95)
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="truncated"):
        read_image(tmp_path / "cut.jpg")


def test_resize_max_bounds_the_longer_side_only_downwards(photo):
    assert resize_max(photo, 32).shape == (24, 32, 3)
    assert resize_max(photo, 1000) is photo


def test_resize_max_upscales_to_min_side_and_never_past_max_side(photo):
    h, w = photo.shape[:2]
    up = resize_max(photo, 4 * w, min_side=2 * w)
    assert up.shape == (2 * h, 2 * w, 3)
    assert np.abs(up[::2, ::2].astype(int) - photo).mean() < 40  # the same picture, resampled
    assert resize_max(photo, w + 8, min_side=4 * w).shape[1] == w + 8
    assert resize_max(photo, None, min_side=w) is photo
    assert resize_max(photo, w // 2, min_side=2 * w).shape[1] == w // 2


def test_list_images_recurses_and_reads_lists(tmp_path, photo):
    (tmp_path / "sub").mkdir()
    Image.fromarray(photo).save(tmp_path / "sub" / "b.png")
    Image.fromarray(photo).save(tmp_path / "a.jpg")
    (tmp_path / "notes.txt").write_text("x")
    assert list_images(tmp_path) == ["a.jpg", "sub/b.png"]
    (tmp_path / "list.txt").write_text("sub/b.png PINHOLE 64 48 50 50 32 24\n\n# comment\n")
    assert list_images(tmp_path, tmp_path / "list.txt") == ["sub/b.png"]
    # a written list reads back as the names it was given, in their order
    assert list_images(tmp_path, write_image_list(tmp_path / "w.txt", ["sub/b.png", "a.jpg"])) == ["sub/b.png", "a.jpg"]
    assert (tmp_path / "w.txt").read_text() == "sub/b.png\na.jpg\n"


def _smooth_scene() -> np.ndarray:
    yy, xx = np.mgrid[0:240, 0:320]
    return 128 + 60 * np.sin(xx / 23.0) * np.cos(yy / 31.0)


@pytest.mark.parametrize("sigma", [3.0, 8.0, 15.0, 25.0])
def test_noise_sigma_reads_grey_white_noise_at_most_a_fifth_low(rng, sigma):
    noisy = np.clip(_smooth_scene() + rng.normal(0, sigma, (240, 320)), 0, 255).astype(np.uint8)
    estimate = noise_sigma(np.repeat(noisy[..., None], 3, axis=2))
    assert 0.8 * sigma < estimate < 1.05 * sigma


def test_noise_sigma_does_not_read_texture_in_part_of_the_image_as_noise(rng):
    scene = np.repeat(_smooth_scene()[..., None], 3, axis=2)
    scene[:120, :160] = rng.integers(0, 256, (120, 160, 3))  # a quarter of fine texture, no noise elsewhere
    assert noise_sigma(scene.astype(np.uint8)) < 1.0
    assert noise_sigma(np.zeros((10, 10, 3), np.uint8)) == 0.0  # under one block


def test_denoised_blurs_only_an_image_noisier_than_the_threshold(rng):
    clean = np.repeat(_smooth_scene()[..., None], 3, axis=2).astype(np.uint8)
    noisy = np.clip(clean + rng.normal(0, 20, clean.shape), 0, 255).astype(np.uint8)
    assert denoised(clean, DENOISE_ABOVE) is clean
    assert denoised(noisy, None) is noisy and denoised(noisy, 0) is noisy
    blurred = denoised(noisy, DENOISE_ABOVE)
    assert blurred.shape == noisy.shape and blurred.dtype == np.uint8
    assert noise_sigma(blurred) < DENOISE_ABOVE / 2
    assert np.abs(blurred.astype(float) - clean).mean() < np.abs(noisy.astype(float) - clean).mean() / 2


def test_the_noise_signal_is_read_at_the_confidence_fits_size(rng):
    """A larger image of the same noisy scene reads noisier; the signal downscales it to the fit's 640 px."""
    large = np.clip(128 + rng.normal(0, 20, (960, 1280, 3)), 0, 255).astype(np.uint8)
    small = resize_max(large, NOISE_SIGNAL_SIDE)
    assert noise_sigma(large) > 1.5 * noise_sigma(small)
    assert noise_signal(large) == noise_sigma(small)
    assert noise_signal(small) == noise_sigma(small) and noise_signal(small, noise=3.0) == 3.0
