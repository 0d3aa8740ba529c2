"""Starting intrinsics of uncalibrated images: the EXIF focal length in pixels, COLMAP's prior
without it, one camera per (size, make, model, focal) group, and one for all with single_camera."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from supergf.io.images import ExifCamera, exif_camera
from supergf.localization.inputs import LocalizationError
from supergf.localization.intrinsics import initial_cameras, read_exif

EXIF_IFD, MAKE, MODEL = 0x8769, 0x010F, 0x0110
FOCAL, FOCAL_35MM, PIXEL_X, PLANE_X, PLANE_UNIT = 0x920A, 0xA405, 0xA002, 0xA20E, 0xA210


def _jpeg(path, size=(60, 40), ifd0=None, exif_ifd=None):
    exif = Image.Exif()
    exif.update(ifd0 or {})
    exif.get_ifd(EXIF_IFD).update(exif_ifd or {})
    Image.fromarray(np.zeros((size[1], size[0], 3), np.uint8)).save(path, exif=exif)
    return path


def test_exif_35mm_equivalent_spreads_36_mm_over_the_longer_side(tmp_path):
    camera = exif_camera(_jpeg(tmp_path / "a.jpg", ifd0={MAKE: "Canon", MODEL: "EOS 5D"}, exif_ifd={FOCAL_35MM: 72}))
    assert camera == ExifCamera("Canon", "EOS 5D", 72 / 36 * 60)


def test_exif_focal_length_with_the_focal_plane_resolution(tmp_path):
    # 4.2 mm at 500 px/mm of the sensor (unit 4: mm), the sensor 120 px wide and the file 60 px
    tags = {FOCAL: IFDRational(42, 10), PLANE_X: IFDRational(500, 1), PLANE_UNIT: 4, PIXEL_X: 120}
    assert exif_camera(_jpeg(tmp_path / "a.jpg", exif_ifd=tags)).focal_px == pytest.approx(4.2 * 500 * 60 / 120)
    inch = {FOCAL: IFDRational(50, 1), PLANE_X: IFDRational(2540, 1), PLANE_UNIT: 2}  # 100 px/mm
    assert exif_camera(_jpeg(tmp_path / "b.jpg", exif_ifd=inch)).focal_px == pytest.approx(5000.0)


def test_exif_without_pixels_gives_no_focal(tmp_path):
    assert exif_camera(_jpeg(tmp_path / "a.jpg", exif_ifd={FOCAL: IFDRational(50, 1)})).focal_px is None  # no sensor
    assert exif_camera(_jpeg(tmp_path / "b.jpg", exif_ifd={FOCAL_35MM: 0})).focal_px is None
    Image.new("RGB", (8, 8)).save(tmp_path / "c.png")
    assert exif_camera(tmp_path / "c.png") == ExifCamera()


def test_without_exif_the_camera_is_colmaps_prior():
    cameras = initial_cameras({"a.jpg": (640, 480)}, {"a.jpg": ExifCamera()})
    camera = cameras.cameras["a.jpg"]
    assert camera.model == "SIMPLE_RADIAL" and np.allclose(camera.params, [768.0, 320.0, 240.0, 0.0])
    assert cameras.guessed == {"a.jpg"}


def test_images_share_a_camera_by_size_make_model_and_focal(tmp_path):
    for name, ifd0 in (("a.jpg", {MAKE: "A"}), ("b.jpg", {MAKE: "A"}), ("c.jpg", {MAKE: "B"}), ("d.jpg", {MAKE: "A"})):
        _jpeg(tmp_path / name, size=(80, 40) if name == "d.jpg" else (60, 40), ifd0=ifd0, exif_ifd={FOCAL_35MM: 36})
    _jpeg(tmp_path / "e.jpg")  # no EXIF focal length
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"]
    sizes = {n: (80, 40) if n == "d.jpg" else (60, 40) for n in names}
    cameras = initial_cameras(sizes, read_exif(tmp_path, names))
    assert len(set(cameras.groups.values())) == 4  # a and b share; c another make, d another size, e no EXIF
    assert cameras.groups["a.jpg"] == cameras.groups["b.jpg"] and cameras.cameras["a.jpg"] is cameras.cameras["b.jpg"]
    assert cameras.cameras["a.jpg"].params[0] == 60.0 and cameras.cameras["d.jpg"].params[0] == 80.0
    assert cameras.guessed == {"e.jpg"} and cameras.cameras["e.jpg"].params[0] == pytest.approx(72.0)


def test_single_camera_shares_one_camera_of_the_exif_focal(tmp_path):
    _jpeg(tmp_path / "a.jpg", ifd0={MAKE: "A"}, exif_ifd={FOCAL_35MM: 36})
    _jpeg(tmp_path / "b.jpg", ifd0={MAKE: "B"})
    exif = read_exif(tmp_path, ["a.jpg", "b.jpg"])
    cameras = initial_cameras({"a.jpg": (60, 40), "b.jpg": (60, 40)}, exif, single_camera=True)
    assert len(set(cameras.groups.values())) == 1 and cameras.cameras["b.jpg"].params[0] == 60.0
    assert not cameras.guessed
    with pytest.raises(LocalizationError, match="--single-camera: the images have 2 sizes"):
        initial_cameras({"a.jpg": (60, 40), "b.jpg": (40, 60)}, exif, single_camera=True)
