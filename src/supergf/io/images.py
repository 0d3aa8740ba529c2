"""Reading images of any common kind into RGB uint8, with errors that say what is wrong; writing JPEGs."""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageFile, ImageOps

from supergf.errors import SupergfError
from supergf.io.text import read_text

EXIF_ORIENTATION = 0x0112  # values 5-8 turn the image by 90 degrees
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}
# Noise above which a frontend's input is blurred, in grey levels (docs/localization.md, noisy images):
# 147 of each town's 150 night frames read over 10 at 640 px, its day and dusk frames at most 7.4,
# and every image of the real checks at most 9.5 as the heads read them (320 px).
DENOISE_ABOVE = 10.0
DENOISE_SIGMA = 1.5  # px, of the Gaussian blur
# A global head's pass that reads an image at its own size or upscaled blurs it first, in its own
# pixels, above this noise: upscaling magnifies the noise that downscaling would average away.
# The night queries of the real-image checks read 4.2-7.2 at their own size, the day corridor at most 0.6
# (docs/retrieval.md, noisy images).
HEAD_DENOISE_ABOVE = 4.0
HEAD_DENOISE_SIGMA = 1.0  # px of the image's own size
# The pose confidence's noise signal is read on the image downscaled to at most this longer side, the
# size its weight was fitted at (docs/localization.md): a larger image of the same camera reads noisier.
NOISE_SIGNAL_SIDE = 640
# Immerkaer's noise mask: zero on planes and ramps; on white noise of std s its response has std 6 s.
_NOISE_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)
_NOISE_BLOCK = 16
_MAD_TO_STD = 1.0 / 0.6745  # a Gaussian's standard deviation over its median absolute value


class ImageReadError(SupergfError, RuntimeError):
    def __init__(self, path: str | os.PathLike, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason


def read_image(path: str | os.PathLike) -> np.ndarray:
    """The image at `path` as RGB uint8 (H, W, 3), upright: an EXIF orientation is applied, as
    photo viewers (and OpenCV, which hloc reads with) do.

    Grayscale, RGBA (alpha dropped), palette, 16-bit and CMYK images are converted. Missing,
    empty, truncated, non-image and too large files (PIL's decompression-bomb limit) raise
    ImageReadError with the reason; so does any other failure of the decoder on a broken file.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "file not found")
    if path.stat().st_size == 0:
        raise ImageReadError(path, "file is empty (0 bytes)")
    return _decode(path, path)


def decode_image(data: bytes, label: str = "upload") -> np.ndarray:
    """The encoded image `data` (the bytes of a JPEG, PNG, ... file) as RGB uint8 (H, W, 3), as
    `read_image` reads a file; ImageReadError names `label` and the reason. No file is touched."""
    if not data:
        raise ImageReadError(label, "empty (0 bytes)")
    return _decode(io.BytesIO(data), label)


def _decode(source, label) -> np.ndarray:
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with Image.open(source) as im:
            im.load()
            return _to_rgb8(ImageOps.exif_transpose(im))
    except Image.UnidentifiedImageError:
        raise ImageReadError(label, "not an image (unknown format)") from None
    except Image.DecompressionBombError as err:
        raise ImageReadError(label, f"too large to decode safely ({err}); downscale the file") from None
    except (OSError, SyntaxError, ValueError) as err:
        raise ImageReadError(label, f"corrupt or truncated image ({err})") from None
    except Exception as err:  # a decoder crashing on a hostile file is that file's failure, not the run's
        raise ImageReadError(label, f"cannot decode ({type(err).__name__}: {err})") from None


def _to_rgb8(im: Image.Image) -> np.ndarray:
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        array = np.asarray(im, dtype=np.float64)
        top = 65535.0 if array.max() > 255 else 255.0
        gray = np.clip(array / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=-1)
    if im.mode == "F":
        array = np.asarray(im, dtype=np.float64)
        span = max(array.max() - array.min(), 1e-12)
        gray = ((array - array.min()) / span * 255.0 + 0.5).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=-1)
    return np.array(im.convert("RGB"))  # a writable copy: torch.from_numpy needs one


def write_jpeg(path: str | os.PathLike, image: np.ndarray, quality: int = 95) -> None:
    """Write an RGB uint8 (H, W, 3) image as a JPEG; a failed write raises SupergfError naming the file."""
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise SupergfError(f"{path}: could not write the image (disk full or read-only?)")


def resize_max(image: np.ndarray, max_side: int | None, *, min_side: int | None = None) -> np.ndarray:
    """Downscale so that the longer side is at most `max_side` (area interpolation); with `min_side`,
    upscale an image whose longer side is shorter than that to it (bicubic)."""
    h, w = image.shape[:2]
    size = resized_size((w, h), max_side, min_side=min_side)
    if size == (w, h):
        return image
    interpolation = cv2.INTER_AREA if size[0] < w else cv2.INTER_CUBIC
    return cv2.resize(image, size, interpolation=interpolation)


def resized_size(size: tuple[int, int], max_side: int | None, *, min_side: int | None = None) -> tuple[int, int]:
    """(W, H) of an image of `size` (W, H) after resize_max."""
    w, h = size
    if max_side and max(h, w) > max_side:
        target = max_side
    elif min_side and max(h, w) < min_side:
        target = min(min_side, max_side or min_side)
    else:
        return (w, h)
    scale = target / max(h, w)
    return (max(1, round(w * scale)), max(1, round(h * scale)))


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(W, H) of the image at `path` as read_image returns it (EXIF orientation applied), from its
    header alone (ImageReadError if it is not an image)."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            return (h, w) if im.getexif().get(EXIF_ORIENTATION) in (5, 6, 7, 8) else (w, h)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ImageReadError(path, f"not a readable image ({err})") from None


def list_images(root: str | os.PathLike, image_list: str | os.PathLike | None = None) -> list[str]:
    """Image paths relative to `root`: those named in `image_list` (one per line), else all under root."""
    root = Path(root)
    if not root.is_dir():
        raise SupergfError(f"{root}: no such folder of images; check the path")
    if image_list is not None:
        if not Path(image_list).is_file():
            raise SupergfError(f"{image_list}: no such image list; give a text file naming one image per line")
        lines = read_text(Path(image_list)).splitlines()
        return [line.split()[0] for line in lines if line.strip() and not line.startswith("#")]
    return sorted(
        str(p.relative_to(root)) for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    )


def write_image_list(path: str | os.PathLike, names: list[str]) -> Path:
    """An image list for `list_images`: one name per line."""
    path = Path(path)
    path.write_text("".join(name + "\n" for name in names))
    return path


def noise_sigma(image: np.ndarray) -> float:
    """Estimated standard deviation of the pixel noise of an RGB uint8 image's grey version (the
    channels' mean, which XFeat reads), in grey levels (0-255).

    The median absolute response of Immerkaer's mask per 16x16 block; the 10th percentile of the
    blocks, so that texture, which fills few blocks of a photograph, is not read as noise. It reads
    white noise of the grey image about 10 % low, and noise independent in the three channels at
    about half its per-channel deviation. 0 for an image smaller than one block.
    """
    gray = image.astype(np.float32).mean(axis=2)
    response = np.abs(cv2.filter2D(gray, -1, _NOISE_MASK)[1:-1, 1:-1])
    rows, cols = (side // _NOISE_BLOCK for side in response.shape)
    if rows == 0 or cols == 0:
        return 0.0
    blocks = response[: rows * _NOISE_BLOCK, : cols * _NOISE_BLOCK].reshape(rows, _NOISE_BLOCK, cols, _NOISE_BLOCK)
    medians = np.median(blocks.transpose(0, 2, 1, 3).reshape(rows * cols, -1), axis=1)
    return float(np.percentile(medians, 10)) * _MAD_TO_STD / 6.0


def noise_signal(image: np.ndarray, noise: float | None = None) -> float:
    """`noise_sigma` of the image downscaled to at most NOISE_SIGNAL_SIDE; `noise`: the image's own
    estimate, when already made (used as it is when no downscaling is needed)."""
    if max(image.shape[:2]) > NOISE_SIGNAL_SIDE:
        return noise_sigma(resize_max(image, NOISE_SIGNAL_SIDE))
    return noise_sigma(image) if noise is None else noise


def denoised(image: np.ndarray, above: float | None, noise: float | None = None, *,
             sigma: float = DENOISE_SIGMA) -> np.ndarray:
    """The image blurred (Gaussian of `sigma` px) when its `noise_sigma` (or `noise`, when already
    estimated) exceeds `above`, else the image itself; None or 0: never."""
    if not above or (noise_sigma(image) if noise is None else noise) <= above:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigma)
