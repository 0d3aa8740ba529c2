"""Reading images of any common kind into RGB uint8, with errors that say what is wrong; writing JPEGs;
the camera an image's EXIF names."""

from __future__ import annotations

import io
import logging
import os
import posixpath
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageFile, ImageOps

from supergf.errors import SupergfError
from supergf.io.text import read_text

log = logging.getLogger(__name__)

EXIF_ORIENTATION = 0x0112  # values 5-8 turn the image by 90 degrees
# EXIF tags of the camera (exif_camera): IFD0's make and model, the Exif IFD's focal lengths.
_EXIF_IFD, _MAKE, _MODEL = 0x8769, 0x010F, 0x0110
_FOCAL_LENGTH, _FOCAL_35MM, _PIXEL_X_DIMENSION = 0x920A, 0xA405, 0xA002
_FOCAL_PLANE_X_RESOLUTION, _FOCAL_PLANE_RESOLUTION_UNIT = 0xA20E, 0xA210
_RESOLUTION_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, micrometre
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}
# Image formats a folder may hold that are not read (animations, HEIF and the like): named when skipped.
UNSUPPORTED_SUFFIXES = {".gif", ".heic", ".heif", ".avif", ".jp2", ".jxl"}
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


def as_rgb8(image: np.ndarray, name: str) -> np.ndarray:
    """An in-memory image as `read_image` returns a file: RGB uint8 (H, W, 3), C-contiguous. Gray
    (H, W) and (H, W, 1) arrays are converted, RGBA's alpha is dropped, any strides are accepted;
    other shapes and dtypes raise ImageReadError naming `name`."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ImageReadError(name, f"a {image.dtype} array; give uint8 values 0-255")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ImageReadError(name, f"an array of shape {image.shape}; give (H, W, 3) RGB, (H, W, 4) RGBA or (H, W) "
                                   "gray (a (3, H, W) array: transpose it to (H, W, 3))")
    if image.size == 0:
        raise ImageReadError(name, f"an empty array of shape {image.shape}; give an image")
    if image.shape[2] != 3:
        image = np.repeat(image, 3, axis=2) if image.shape[2] == 1 else image[..., :3]
    return np.ascontiguousarray(image)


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
    """Image paths relative to `root`: those named in `image_list` (one per line, normalised:
    `a//b.jpg` is `a/b.jpg`), else all under root, following symlinked folders; what the walk
    skips (links to nothing, a folder linked inside itself, files of unsupported formats, folders
    named like images) is logged as a warning with counts and names."""
    root = Path(root)
    if not root.is_dir():
        raise SupergfError(f"{root}: no such folder of images; check the path")
    if image_list is not None:
        if not Path(image_list).is_file():
            raise SupergfError(f"{image_list}: no such image list; give a text file naming one image per line")
        lines = read_text(Path(image_list)).splitlines()
        return _listed_names(Path(image_list), [line.split()[0] for line in lines
                                                if line.strip() and not line.startswith("#")])
    names, skipped = _walk(root)
    for reason, paths in skipped.items():
        log.warning("%s: skipped %d %s, e.g. %s", root, len(paths), reason, ", ".join(sorted(paths)[:3]))
    return sorted(names)


def _listed_names(image_list: Path, names: list[str]) -> list[str]:
    """Names of an image list, normalised; a name leading out of the image folder, or naming an
    image another line names, is refused."""
    seen: dict[str, str] = {}
    for name in names:
        normal = posixpath.normpath(name)
        if posixpath.isabs(normal) or normal == ".." or normal.startswith("../"):
            raise SupergfError(f"{image_list}: {name!r} leads outside the image folder; name images relative to it")
        if normal in seen:
            raise SupergfError(f"{image_list}: {seen[normal]!r} and {name!r} name the same image; list it once")
        seen[normal] = name
    return list(seen)


def _walk(root: Path) -> tuple[list[str], dict[str, list[str]]]:
    """Image names under root and, by reason, what was skipped."""
    names: list[str] = []
    skipped: dict[str, list[str]] = {}
    visited = {os.path.realpath(root)}
    for folder, dirs, files in os.walk(root, followlinks=True):
        here = Path(folder)
        for d in list(dirs):
            path = here / d
            if os.path.realpath(path) in visited:
                skipped.setdefault("folder link(s) to a folder already listed (a loop?)", []).append(str(path))
                dirs.remove(d)
            else:
                visited.add(os.path.realpath(path))
                if path.suffix.lower() in IMAGE_SUFFIXES:
                    skipped.setdefault("folder(s) named like an image", []).append(str(path))
        for f in files:
            path = here / f
            suffix = path.suffix.lower()
            if suffix in IMAGE_SUFFIXES and path.is_file():
                names.append(path.relative_to(root).as_posix())
            elif suffix in IMAGE_SUFFIXES:
                skipped.setdefault("link(s) to nothing", []).append(str(path))
            elif suffix in UNSUPPORTED_SUFFIXES:
                skipped.setdefault(f"image(s) of a format not read ({', '.join(sorted(UNSUPPORTED_SUFFIXES))}; "
                                   "convert them to JPEG or PNG)", []).append(str(path))
    return names, skipped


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


@dataclass(frozen=True)
class ExifCamera:
    """What an image's EXIF says about its camera: make, model and focal length in pixels of the
    upright image (None where the EXIF gives no way to it)."""

    make: str = ""
    model: str = ""
    focal_px: float | None = None


def exif_camera(path: str | os.PathLike) -> ExifCamera:
    """The camera of the image at `path` from its EXIF. The focal length in pixels comes from
    FocalLengthIn35mmFilm (the 36 mm side of a 35 mm frame spread over the longer image side), else
    from FocalLength (mm) times FocalPlaneXResolution (sensor pixels per ResolutionUnit), scaled from
    the sensor's width (PixelXDimension) to the file's. No EXIF gives an empty ExifCamera."""
    try:
        with Image.open(path) as im:
            exif, width, height = im.getexif(), *im.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ImageReadError(path, f"not a readable image ({err})") from None
    tags = {**exif, **exif.get_ifd(_EXIF_IFD)}
    text = (str(tags.get(tag, "")).strip("\x00 ") for tag in (_MAKE, _MODEL))
    return ExifCamera(*text, _exif_focal_px(tags, width, height))


def _exif_focal_px(tags: dict, width: int, height: int) -> float | None:
    focal_35 = _positive(tags.get(_FOCAL_35MM))
    if focal_35 is not None:
        return focal_35 / 36.0 * max(width, height)
    focal_mm, per_unit = _positive(tags.get(_FOCAL_LENGTH)), _positive(tags.get(_FOCAL_PLANE_X_RESOLUTION))
    unit_mm = _RESOLUTION_UNIT_MM.get(tags.get(_FOCAL_PLANE_RESOLUTION_UNIT, 2))
    if focal_mm is None or per_unit is None or unit_mm is None:
        return None
    sensor_width = _positive(tags.get(_PIXEL_X_DIMENSION)) or width
    return focal_mm * per_unit / unit_mm * width / sensor_width


def _positive(value) -> float | None:
    """An EXIF number (int or rational) as a float, None when absent, zero, negative or not finite."""
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if np.isfinite(number) and number > 0 else None
