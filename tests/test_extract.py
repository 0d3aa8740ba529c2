"""The extract stage end to end: hloc layout, resize, bad inputs, and kill-and-resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import cv2
import h5py
import numpy as np
import pytest
import torch

from supergf.cli.main import main
from supergf.features.extract import extract_features
from supergf.io.h5 import ArtifactError, list_entries, read_entry


def scene_image(seed: int, size=(240, 320)) -> np.ndarray:
    """A textured picture with corners and blobs, so every detector finds points."""
    rng = np.random.default_rng(seed)
    image = np.full((*size, 3), 128, np.uint8)
    for _ in range(40):
        x, y = rng.integers(0, size[1]), rng.integers(0, size[0])
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), color, -1)
        else:
            cv2.circle(image, (x, y), int(rng.integers(3, 20)), color, -1)
    return cv2.GaussianBlur(image, (3, 3), 0)


def large_scenes(root, count: int = 3):
    """`count` 640x480 scene images 0.png, 1.png, ... in a new folder `root`."""
    root.mkdir()
    for i in range(count):
        cv2.imwrite(str(root / f"{i}.png"), scene_image(i, size=(480, 640)))
    return root


def record_input_shapes(monkeypatch, *frontends) -> list:
    """The (H, W) of every image the frontends' `extract` is given, in call order."""
    shapes = []
    for frontend in frontends:
        original = frontend.extract
        monkeypatch.setattr(frontend, "extract", lambda self, images, _original=original, **kw:
                            shapes.extend(im.shape[:2] for im in images) or _original(self, images, **kw))
    return shapes


@pytest.fixture
def image_dir(tmp_path):
    root = tmp_path / "images"
    (root / "sub").mkdir(parents=True)
    for i in range(6):
        folder = root / "sub" if i % 2 else root
        cv2.imwrite(str(folder / f"{i:02d}.jpg"), scene_image(i))
    return root


def test_hloc_layout_in_original_pixels(image_dir, tmp_path):
    out = tmp_path / "f.h5"
    result = extract_features(image_dir, out, frontend="sift", resize_max=160, max_keypoints=300, progress=False)
    assert result.extracted == 6 and not result.failed and os.fspath(result) == str(out)
    assert sorted(list_entries(out)) == ["00.jpg", "02.jpg", "04.jpg", "sub/01.jpg", "sub/03.jpg", "sub/05.jpg"]
    group = read_entry(out, "sub/01.jpg")
    n = group["keypoints"].shape[0]
    assert 0 < n <= 300
    assert group["descriptors"].shape == (128, n) and group["scores"].shape == (n,)
    assert tuple(group["image_size"]) == (320, 240)
    # keypoints refer to the original 320x240 image although the frontend saw 160x120
    assert group["keypoints"][:, 0].max() > 200 and group["keypoints"].min() >= -0.5


def test_resize_keeps_keypoints_on_the_same_structures(image_dir, tmp_path):
    full = extract_features(image_dir, tmp_path / "a.h5", frontend="sift", progress=False)
    half = extract_features(image_dir, tmp_path / "b.h5", frontend="sift", resize_max=160, progress=False)
    kp_full = read_entry(full, "00.jpg")["keypoints"]
    kp_half = read_entry(half, "00.jpg")["keypoints"]
    nearest = np.linalg.norm(kp_half[:, None] - kp_full[None], axis=-1).min(1)
    assert np.median(nearest) < 2.0


def test_fp16_option(image_dir, tmp_path):
    out = extract_features(image_dir, tmp_path / "f.h5", frontend="sift", fp16=True, progress=False)
    with h5py.File(out) as f:
        assert f["00.jpg"]["descriptors"].dtype == np.float16
        assert f["00.jpg"]["keypoints"].dtype == np.float32


def test_bad_images_are_reported_and_the_rest_processed(image_dir, tmp_path, capsys):
    (image_dir / "empty.jpg").write_bytes(b"")
    (image_dir / "text.png").write_text("not an image")
    good = (image_dir / "00.jpg").read_bytes()
    (image_dir / "cut.jpg").write_bytes(good[: len(good) // 3])
    cv2.imwrite(str(image_dir / "gray.png"), cv2.cvtColor(scene_image(9), cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(image_dir / "deep.png"), (scene_image(8).astype(np.uint16) * 257))
    (tmp_path / "list.txt").write_text("00.jpg\nmissing.jpg\nempty.jpg\ntext.png\ncut.jpg\ngray.png\ndeep.png\n")
    out = tmp_path / "f.h5"
    status = main(["extract", "--images", str(image_dir), "--image-list", str(tmp_path / "list.txt"),
                   "--frontend", "sift", "--out", str(out)])
    assert status == 1
    err = capsys.readouterr().err
    for name, reason in [("missing.jpg", "not found"), ("empty.jpg", "empty"), ("text.png", "not an image"),
                         ("cut.jpg", "truncated")]:
        assert any(name in line and reason in line for line in err.splitlines()), (name, err)
    assert sorted(list_entries(out)) == ["00.jpg", "deep.png", "gray.png"]


def test_unknown_global_preset_is_one_line_error(image_dir, tmp_path, capsys):
    status = main(["extract", "--images", str(image_dir), "--frontend", "sift", "--out", str(tmp_path / "f.h5"),
                   "--global", "no-such-preset", "--global-out", str(tmp_path / "g.h5")])
    assert status == 2
    assert "no-such-preset" in capsys.readouterr().err


def _extract_command(image_dir, out):
    return [sys.executable, "-m", "supergf.cli.main", "extract", "--images", str(image_dir), "--frontend", "sift",
            "--out", str(out), "--checkpoint-every", "1", "--batch-size", "1"]


def _assert_valid_or_absent(out, names):
    if out.exists():
        for name in list_entries(out):
            group = read_entry(out, name)
            assert set(group) == {"keypoints", "descriptors", "scores", "image_size"}
            assert group["descriptors"].shape[1] == group["keypoints"].shape[0]
        assert set(list_entries(out)) <= set(names)


def test_sigkill_at_any_moment_then_resume_equals_a_clean_run(tmp_path):
    image_dir = tmp_path / "many"
    image_dir.mkdir()
    names = [f"{i:02d}.png" for i in range(24)]
    for i, name in enumerate(names):
        cv2.imwrite(str(image_dir / name), scene_image(i, size=(480, 640)))
    # The clean run is a fresh process too: float results can depend on a process's thread
    # settings, which other tests in this process may have changed.
    clean = tmp_path / "clean.h5"
    subprocess.run(_extract_command(image_dir, clean), check=True, capture_output=True)

    out = tmp_path / "killed.h5"
    parts = tmp_path / "killed.h5.parts"
    # Kill once during start-up, then each time a few more checkpoints have landed.
    for wait_for_parts in [0, 3, 7, 12]:
        log = tmp_path / "run.log"
        with open(log, "w") as log_file:
            proc = subprocess.Popen(_extract_command(image_dir, out), stdout=log_file, stderr=log_file)
            deadline = time.monotonic() + 60
            while len(list(parts.glob("*.h5"))) < wait_for_parts and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            if wait_for_parts == 0:
                time.sleep(0.3)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        assert proc.returncode == -signal.SIGKILL, f"the run ended before it was killed:\n{log.read_text()}"
        _assert_valid_or_absent(out, names)
    subprocess.run(_extract_command(image_dir, out), check=True, capture_output=True)
    assert sorted(list_entries(out)) == sorted(list_entries(clean))
    for name in names:
        a, b = read_entry(clean, name), read_entry(out, name)
        for key in a:
            if key == "descriptors":
                # two fresh processes have differed by up to 7.4e-5 here (OpenCV's threaded SIFT)
                np.testing.assert_allclose(a[key], b[key], rtol=0, atol=2e-4)
            else:
                np.testing.assert_array_equal(a[key], b[key])


def test_one_pass_writes_local_and_global_features(image_dir, tmp_path, monkeypatch):
    from supergf.features.sift import SIFT

    calls = []
    original = SIFT.extract
    monkeypatch.setattr(SIFT, "extract", lambda self, images, **kw: calls.append(len(images)) or original(self, images, **kw))
    result = extract_features(image_dir, tmp_path / "f.h5", frontend="sift", global_preset="gem-sift",
                              global_out=tmp_path / "g.h5", progress=False)
    assert sum(calls) == 6  # the frontend ran once per image for both outputs
    assert sorted(list_entries(result.global_path)) == sorted(list_entries(result.path))
    desc = read_entry(result.global_path, "sub/03.jpg")["global_descriptor"]
    assert desc.shape == (128,) and abs(np.linalg.norm(desc) - 1) < 1e-4
    other = read_entry(result.global_path, "00.jpg")["global_descriptor"]
    assert not np.allclose(desc, other)


def test_small_images_are_upscaled_to_an_xfeat_heads_resolution_and_kept_for_sift(tmp_path, monkeypatch, weights_dir):
    from supergf.features.sift import SIFT
    from supergf.features.xfeat import XFeat

    root = tmp_path / "small"
    root.mkdir()
    for i in range(2):
        cv2.imwrite(str(root / f"{i}.png"), cv2.resize(scene_image(i), (160, 120), interpolation=cv2.INTER_AREA))
    cv2.imwrite(str(root / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    shapes = record_input_shapes(monkeypatch, SIFT, XFeat)

    def extract(name, preset, **kwargs):
        shapes.clear()
        return extract_features(root, tmp_path / f"{name}.h5", frontend=preset.split("-")[1], global_preset=preset,
                                global_out=tmp_path / f"{name}-global.h5", progress=False, **kwargs)

    upscaled = extract("xfeat", "gem-xfeat")
    assert shapes == [(240, 320)] * 2  # gem-xfeat's resolution is 320x240
    assert "too small (1x1 px" in upscaled.failed["dot.png"]  # upscaling does not rescue a degenerate image
    group = read_entry(upscaled, "0.png")
    assert tuple(group["image_size"]) == (160, 120)  # keypoints stay in the original pixels
    assert group["keypoints"].max(0)[0] < 160 and group["keypoints"].max(0)[1] < 120
    extract("xfeat-kept", "gem-xfeat", upscale_to=0)
    assert shapes == [(120, 160)] * 2
    with pytest.raises(ArtifactError, match="upscale_to"):  # a resume never mixes the two settings
        extract("xfeat", "gem-xfeat", upscale_to=0)
    extract("sift", "gem-sift")
    assert shapes == [(120, 160)] * 2  # SIFT keeps small images by default (docs/results.md)
    extract("sift-upscaled", "gem-sift", upscale_to=320)
    assert shapes == [(240, 320)] * 2


def test_untrained_preset_refuses_without_allow_untrained(image_dir, tmp_path, capsys):
    args = ["extract", "--images", str(image_dir), "--frontend", "sift", "--out", str(tmp_path / "f.h5"),
            "--global", "supergf-dense-sift-paper", "--global-out", str(tmp_path / "g.h5")]
    assert main(args) == 2
    assert "no trained weights" in capsys.readouterr().err
    assert not (tmp_path / "g.h5").exists()
    with pytest.warns(UserWarning, match="RANDOM"):
        assert main([*args, "--allow-untrained"]) == 0
    assert read_entry(tmp_path / "g.h5", "00.jpg")["global_descriptor"].shape == (1024,)


def test_global_preset_for_another_frontend_is_refused(image_dir, tmp_path):
    from supergf.errors import SupergfError

    with pytest.raises(SupergfError, match="--frontend sift"):
        extract_features(image_dir, tmp_path / "f.h5", frontend="dsift", global_preset="gem-sift",
                         global_out=tmp_path / "g.h5", progress=False)


def test_rerun_with_other_global_weights_refuses_instead_of_keeping_stale_descriptors(image_dir, tmp_path):
    from supergf.models.base import head_class
    from supergf.models.registry import get_preset

    spec = get_preset("supergf-sparse-sift")
    weights = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        path = tmp_path / f"w{seed}.safetensors"
        head_class(spec.head)(**spec.head_kwargs).save_pretrained(path)
        weights.append(path)
    kwargs = dict(frontend="sift", global_preset=spec.name, global_out=tmp_path / "g.h5", max_keypoints=64,
                  progress=False)
    extract_features(image_dir, tmp_path / "f.h5", global_weights=weights[0], **kwargs)
    assert extract_features(image_dir, tmp_path / "f.h5", global_weights=weights[0], **kwargs).extracted == 0
    before = read_entry(tmp_path / "g.h5", "00.jpg")["global_descriptor"]
    with pytest.raises(ArtifactError, match=r"g\.h5 holds entries made by .*delete"):
        extract_features(image_dir, tmp_path / "f.h5", global_weights=weights[1], **kwargs)
    np.testing.assert_array_equal(read_entry(tmp_path / "g.h5", "00.jpg")["global_descriptor"], before)


def test_rerun_with_another_keypoint_budget_refuses(image_dir, tmp_path):
    extract_features(image_dir, tmp_path / "f.h5", frontend="sift", max_keypoints=100, progress=False)
    with pytest.raises(ArtifactError, match="max_keypoints=100"):
        extract_features(image_dir, tmp_path / "f.h5", frontend="sift", max_keypoints=50, progress=False)


def test_global_keypoints_flag_sets_what_a_sparse_head_reads(image_dir, tmp_path, capsys):
    from supergf.features.base import LocalFeatures
    from supergf.models.base import head_class
    from supergf.models.global_model import load_global_model
    from supergf.models.registry import get_preset

    spec = get_preset("supergf-sparse-sift")
    torch.manual_seed(0)
    weights = head_class(spec.head)(**spec.head_kwargs).save_pretrained(tmp_path / "w.safetensors")
    args = ["extract", "--images", str(image_dir), "--frontend", "sift", "--max-keypoints", "64",
            "--out", str(tmp_path / "f.h5"), "--global", spec.name, "--global-out", str(tmp_path / "g.h5"),
            "--global-weights", str(weights), "--precision", "fp32"]  # the fp32 head below
    assert main([*args, "--global-keypoints", "16"]) == 0
    local = read_entry(tmp_path / "f.h5", "00.jpg")
    assert local["keypoints"].shape[0] > 16  # matching keeps the whole extraction budget
    features = LocalFeatures(keypoints=torch.from_numpy(local["keypoints"]), scores=torch.from_numpy(local["scores"]),
                             descriptors=torch.from_numpy(local["descriptors"]).T,
                             image_size=tuple(int(v) for v in local["image_size"]))
    model = load_global_model(spec.name, weights=weights, keypoints=16)
    np.testing.assert_allclose(read_entry(tmp_path / "g.h5", "00.jpg")["global_descriptor"],
                               model.describe([features.strongest(16)])[0], atol=1e-5)
    assert main([*args, "--global-keypoints", "32"]) != 0
    assert "keypoints=16, not by" in capsys.readouterr().err


def test_a_larger_resize_max_adds_a_pass_at_the_heads_resolution(tmp_path, monkeypatch):
    from supergf.features.sift import SIFT

    root = large_scenes(tmp_path / "large")
    shapes = record_input_shapes(monkeypatch, SIFT)

    def extract(name, **kwargs):
        shapes.clear()
        return extract_features(root, tmp_path / f"{name}.h5", frontend="sift", max_keypoints=256, progress=False,
                                **kwargs)

    head = dict(global_preset="gem-sift")  # trained at 320x240
    one_pass = extract("one-pass", global_out=tmp_path / "one-pass-global.h5", **head)
    assert shapes == [(240, 320)] * 3
    two_pass = extract("two-pass", resize_max=640, global_out=tmp_path / "two-pass-global.h5", **head)
    assert sorted(shapes) == [(240, 320)] * 3 + [(480, 640)] * 3
    local_only = extract("local-only", resize_max=640)
    for name in ("0.png", "1.png", "2.png"):
        np.testing.assert_array_equal(read_entry(two_pass.global_path, name)["global_descriptor"],
                                      read_entry(one_pass.global_path, name)["global_descriptor"])
        np.testing.assert_array_equal(read_entry(two_pass, name)["keypoints"], read_entry(local_only, name)["keypoints"])
    same_size = extract("same-size", resize_max=640, global_resize_max=640, global_out=tmp_path / "g640.h5", **head)
    assert shapes == [(480, 640)] * 3  # the head at the local features' size: one pass again
    assert not np.allclose(read_entry(same_size.global_path, "0.png")["global_descriptor"],
                           read_entry(one_pass.global_path, "0.png")["global_descriptor"])


def test_a_multi_scale_head_joins_one_pass_per_scale(tmp_path, monkeypatch):
    from supergf.features.sift import SIFT

    root = large_scenes(tmp_path / "large")
    shapes = record_input_shapes(monkeypatch, SIFT)
    kwargs = dict(frontend="sift", max_keypoints=256, global_preset="gem-sift", progress=False)
    single = {side: extract_features(root, tmp_path / f"{side}.h5", global_out=tmp_path / f"{side}-g.h5",
                                     global_resize_max=side, **kwargs).global_path for side in (320, 480)}
    shapes.clear()
    joined = extract_features(root, tmp_path / "j.h5", global_out=tmp_path / "j-g.h5", global_scales=(1.0, 1.5), **kwargs)
    assert sorted(shapes) == [(240, 320)] * 3 + [(360, 480)] * 3  # the local pass serves the first scale
    for name in ("0.png", "1.png", "2.png"):
        expected = sum(read_entry(path, name)["global_descriptor"] for path in single.values())
        np.testing.assert_allclose(read_entry(joined.global_path, name)["global_descriptor"],
                                   expected / np.linalg.norm(expected), atol=1e-5)
    with pytest.raises(ArtifactError, match=r"resize_max=320\+480"):  # a resume with one pass never mixes the two
        extract_features(root, tmp_path / "j.h5", global_out=tmp_path / "j-g.h5", **kwargs)


def test_a_small_image_is_upscaled_in_each_scaled_pass(tmp_path, monkeypatch, weights_dir):
    from supergf.features.xfeat import XFeat
    from supergf.models.registry import get_preset

    root = tmp_path / "small"
    root.mkdir()
    cv2.imwrite(str(root / "0.png"), cv2.resize(scene_image(0), (160, 120), interpolation=cv2.INTER_AREA))
    shapes = record_input_shapes(monkeypatch, XFeat)
    preset = get_preset("netvlad-xfeat")
    assert preset.scales == (1.0, 2 ** 0.5)
    extract_features(root, tmp_path / "f.h5", frontend="xfeat", global_preset=preset.name,
                     global_out=tmp_path / "g.h5", progress=False)
    assert shapes == [(240, 320), (340, 453)]  # 320 and sqrt(2) x 320, the longer side upscaled to each


def test_a_batch_of_one_pass_and_two_pass_images_gives_what_each_image_alone_gives(tmp_path):
    root = tmp_path / "mixed"
    root.mkdir()
    for i, size in enumerate([(150, 200), (480, 640), (150, 200), (480, 640), (480, 640)]):
        cv2.imwrite(str(root / f"{i}.png"), scene_image(i, size=size))
    kwargs = dict(frontend="sift", max_keypoints=256, resize_max=640, global_preset="gem-sift", progress=False)
    together = extract_features(root, tmp_path / "all.h5", global_out=tmp_path / "all-g.h5", batch_size=4, **kwargs)
    for i in range(5):
        (tmp_path / f"list{i}.txt").write_text(f"{i}.png\n")
        alone = extract_features(root, tmp_path / f"{i}.h5", image_list=tmp_path / f"list{i}.txt",
                                 global_out=tmp_path / f"{i}-g.h5", **kwargs)
        np.testing.assert_allclose(read_entry(together.global_path, f"{i}.png")["global_descriptor"],
                                   read_entry(alone.global_path, f"{i}.png")["global_descriptor"], atol=1e-6)
        np.testing.assert_array_equal(read_entry(together, f"{i}.png")["keypoints"], read_entry(alone, f"{i}.png")["keypoints"])


def test_a_resumed_two_pass_extraction_equals_a_clean_one(tmp_path):
    root = large_scenes(tmp_path / "large")
    (tmp_path / "first.txt").write_text("0.png\n2.png\n")
    kwargs = dict(frontend="sift", max_keypoints=256, resize_max=640, global_preset="gem-sift", progress=False)
    extract_features(root, tmp_path / "r.h5", image_list=tmp_path / "first.txt", global_out=tmp_path / "r-g.h5", **kwargs)
    resumed = extract_features(root, tmp_path / "r.h5", global_out=tmp_path / "r-g.h5", **kwargs)
    clean = extract_features(root, tmp_path / "c.h5", global_out=tmp_path / "c-g.h5", **kwargs)
    assert (resumed.extracted, resumed.skipped) == (1, 2)
    for i in range(3):
        for made, again, key in [(resumed.global_path, clean.global_path, "global_descriptor"), (resumed, clean, "keypoints")]:
            np.testing.assert_array_equal(read_entry(made, f"{i}.png")[key], read_entry(again, f"{i}.png")[key])


def test_a_noisy_image_is_blurred_before_the_frontend_and_a_clean_one_is_not(tmp_path):
    from supergf.io.images import DENOISE_ABOVE, denoised, noise_sigma

    rng = np.random.default_rng(3)
    clean = scene_image(0)
    noisy = np.clip(clean + rng.normal(0, 25, clean.shape), 0, 255).astype(np.uint8)
    assert noise_sigma(noisy) > DENOISE_ABOVE > noise_sigma(clean)
    given, blurred = tmp_path / "given", tmp_path / "blurred"
    for root, images in ((given, (clean, noisy)), (blurred, (clean, denoised(noisy, DENOISE_ABOVE)))):
        root.mkdir()
        for name, image in zip(("clean.png", "noisy.png"), images):
            cv2.imwrite(str(root / name), image)
    kwargs = dict(frontend="sift", max_keypoints=256, progress=False)
    default = extract_features(given, tmp_path / "default.h5", **kwargs)
    off = extract_features(given, tmp_path / "off.h5", denoise_above=0, **kwargs)
    reference = extract_features(blurred, tmp_path / "reference.h5", denoise_above=0, **kwargs)
    np.testing.assert_array_equal(read_entry(default, "noisy.png")["keypoints"], read_entry(reference, "noisy.png")["keypoints"])
    np.testing.assert_array_equal(read_entry(default, "clean.png")["keypoints"], read_entry(off, "clean.png")["keypoints"])
    unblurred, blurred_keypoints = (read_entry(f, "noisy.png")["keypoints"] for f in (off, default))
    assert unblurred.shape != blurred_keypoints.shape or not np.array_equal(unblurred, blurred_keypoints)
    for made in (default, off):  # the noise before any blur, a pose signal whether or not the image is blurred
        assert float(read_entry(made, "noisy.png")["noise_sigma"]) == pytest.approx(noise_sigma(noisy))
        assert float(read_entry(made, "clean.png")["noise_sigma"]) == pytest.approx(noise_sigma(clean))
    with pytest.raises(ArtifactError, match=f"denoise_above={DENOISE_ABOVE:g}"):
        extract_features(given, tmp_path / "default.h5", denoise_above=0, **kwargs)  # a resume never mixes the two
    args = ["extract", "--images", str(given), "--frontend", "sift", "--max-keypoints", "256"]
    assert main([*args, "--out", str(tmp_path / "cli-off.h5"), "--denoise-above", "0"]) == 0
    np.testing.assert_array_equal(read_entry(tmp_path / "cli-off.h5", "noisy.png")["keypoints"],
                                  read_entry(off, "noisy.png")["keypoints"])


def test_local_features_from_before_noise_sigma_was_recorded_are_refused_on_resume(image_dir, tmp_path):
    """A file whose producer lacks `records=noise_sigma` has entries without it: refused, never mixed."""
    made = extract_features(image_dir, tmp_path / "f.h5", frontend="sift", max_keypoints=64, progress=False)
    with h5py.File(made, "r+") as f:
        producer = f.attrs["supergf_producer"]
        assert producer.endswith(" records=noise_sigma")
        f.attrs["supergf_producer"] = producer.removesuffix(" records=noise_sigma")
    with pytest.raises(ArtifactError, match="records=noise_sigma"):
        extract_features(image_dir, tmp_path / "f.h5", frontend="sift", max_keypoints=64, progress=False)


def test_each_pass_is_blurred_by_its_own_noise(tmp_path, monkeypatch):
    from supergf.features.sift import SIFT
    from supergf.io.images import DENOISE_ABOVE, denoised, noise_sigma, read_image, resize_max

    rng = np.random.default_rng(4)
    clean = scene_image(1, size=(480, 640))
    grey_noise = rng.normal(0, 16, clean.shape[:2])[..., None]  # the same in every channel
    root = tmp_path / "images"
    root.mkdir()
    cv2.imwrite(str(root / "noisy.png"), np.clip(clean + grey_noise, 0, 255).astype(np.uint8))
    noisy = read_image(root / "noisy.png")
    head_image = resize_max(noisy, 320)  # the area resize averages the noise away
    assert noise_sigma(noisy) > DENOISE_ABOVE > noise_sigma(head_image)
    seen = []
    original = SIFT.extract
    monkeypatch.setattr(SIFT, "extract", lambda self, images, **kw: seen.extend(images) or original(self, images, **kw))
    extract_features(root, tmp_path / "f.h5", frontend="sift", max_keypoints=256, resize_max=640,
                     global_preset="gem-sift", global_out=tmp_path / "g.h5", progress=False)
    local, head = seen
    np.testing.assert_array_equal(local, denoised(noisy, DENOISE_ABOVE))
    assert local.shape == noisy.shape and not np.array_equal(local, noisy)
    np.testing.assert_array_equal(head, head_image)


def noisy_copy(image: np.ndarray, sigma: float, seed: int = 5) -> np.ndarray:
    """The image with grey Gaussian noise of `sigma` grey levels, the same in every channel."""
    noise = np.random.default_rng(seed).normal(0, sigma, image.shape[:2])[..., None]
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def test_an_xfeat_heads_pass_blurs_a_noisy_image_before_upscaling_it_and_a_downscaled_one_never():
    from supergf.features.extract import PassInputs
    from supergf.io.images import DENOISE_ABOVE, HEAD_DENOISE_ABOVE, HEAD_DENOISE_SIGMA, noise_sigma, resize_max
    from supergf.models.global_model import load_global_model

    model = load_global_model("supergf-dense-xfeat")
    passes = PassInputs.of("xfeat", model, resize_max=None, global_resize_max=None, upscale_to=None,
                           denoise_above=DENOISE_ABOVE)
    assert (passes.head_sides, passes.head_denoise_above) == ((320, 453), HEAD_DENOISE_ABOVE)
    clean = scene_image(0, size=(120, 160))
    noisy = noisy_copy(clean, 8)
    assert DENOISE_ABOVE > noise_sigma(noisy) > HEAD_DENOISE_ABOVE > noise_sigma(clean)
    assert noise_sigma(resize_max(noisy, 320, min_side=320)) < HEAD_DENOISE_ABOVE  # upscaled, it reads clean

    local, heads, _ = passes.prepare(noisy)
    np.testing.assert_array_equal(local, resize_max(noisy, 320, min_side=320))  # matching keeps its own rule
    blurred = cv2.GaussianBlur(noisy, (0, 0), HEAD_DENOISE_SIGMA)
    for head, side in zip(heads, (320, 453)):
        np.testing.assert_array_equal(head, resize_max(blurred, side, min_side=side))
    local, heads, _ = passes.prepare(clean)
    assert heads[0] is None  # the local pass serves the first head pass
    np.testing.assert_array_equal(heads[1], resize_max(clean, 453, min_side=453))

    large = noisy_copy(scene_image(1, size=(480, 640)), 8)
    assert DENOISE_ABOVE > noise_sigma(large) > HEAD_DENOISE_ABOVE
    local, heads, _ = passes.prepare(large)
    for head, side in zip(heads, (320, 453)):
        np.testing.assert_array_equal(local if head is None else head, resize_max(large, side))

    at_its_side = noisy_copy(scene_image(3), 8)  # 320x240: the first pass reads it at its own size
    assert noise_sigma(at_its_side) > HEAD_DENOISE_ABOVE
    local, heads, _ = passes.prepare(at_its_side)
    np.testing.assert_array_equal(local, at_its_side)
    np.testing.assert_array_equal(heads[0], cv2.GaussianBlur(at_its_side, (0, 0), HEAD_DENOISE_SIGMA))

    never = PassInputs.of("xfeat", model, resize_max=None, global_resize_max=None, upscale_to=None, denoise_above=0)
    _, heads, _ = never.prepare(noisy)
    assert never.head_denoise_above is None and heads[0] is None
    np.testing.assert_array_equal(heads[1], resize_max(noisy, 453, min_side=453))


def test_a_sift_heads_pass_keeps_the_frontends_blur_and_shares_the_local_pass():
    from supergf.features.extract import PassInputs
    from supergf.io.images import DENOISE_ABOVE, denoised, noise_sigma
    from supergf.models.global_model import load_global_model

    passes = PassInputs.of("sift", load_global_model("gem-sift"), resize_max=None, global_resize_max=None,
                           upscale_to=None, denoise_above=DENOISE_ABOVE)
    assert passes.head_denoise_above is None and passes.head_denoise_label == ""
    for size in ((240, 320), (120, 160)):  # at the head's side, and smaller (SIFT images are not upscaled)
        noisy = noisy_copy(scene_image(0, size=size), 25)
        assert noise_sigma(noisy) > DENOISE_ABOVE
        local, heads, _ = passes.prepare(noisy)
        np.testing.assert_array_equal(local, denoised(noisy, DENOISE_ABOVE))
        assert heads == (None,)


def test_extract_describes_a_noisy_small_image_as_its_blurred_copy_and_records_the_rule(tmp_path, weights_dir):
    from supergf.io.images import HEAD_DENOISE_ABOVE, HEAD_DENOISE_SIGMA

    noisy = noisy_copy(scene_image(2, size=(120, 160)), 8)
    given, blurred = tmp_path / "given", tmp_path / "blurred"
    for root, image in ((given, noisy), (blurred, cv2.GaussianBlur(noisy, (0, 0), HEAD_DENOISE_SIGMA))):
        root.mkdir()
        cv2.imwrite(str(root / "0.png"), image)
    kwargs = dict(frontend="xfeat", global_preset="supergf-dense-xfeat", progress=False)
    made = extract_features(given, tmp_path / "f.h5", global_out=tmp_path / "g.h5", **kwargs)
    reference = extract_features(blurred, tmp_path / "r.h5", global_out=tmp_path / "rg.h5", denoise_above=0, **kwargs)
    off = extract_features(given, tmp_path / "o.h5", global_out=tmp_path / "og.h5", denoise_above=0, **kwargs)
    default, blurred_first, unblurred = (read_entry(f.global_path, "0.png")["global_descriptor"] for f in (made, reference, off))
    np.testing.assert_allclose(default, blurred_first, atol=1e-5)
    assert not np.allclose(default, unblurred, atol=1e-3)
    rule = f" head_denoise_above={HEAD_DENOISE_ABOVE:g}"
    with h5py.File(made.global_path, "r+") as f:  # as a file made before the rule records it
        assert f"{rule};" in f.attrs["supergf_producer"]
        f.attrs["supergf_producer"] = f.attrs["supergf_producer"].replace(rule, "")
    with pytest.raises(ArtifactError, match=rule):  # a resume never mixes descriptors made without it
        extract_features(given, tmp_path / "f.h5", global_out=tmp_path / "g.h5", **kwargs)


def test_the_producers_name_bf16_and_a_resume_in_another_precision_is_refused(image_dir, tmp_path):
    from supergf.io.h5 import H5Reader

    xfeat = dict(frontend="xfeat", max_keypoints=256, progress=False)
    extract_features(image_dir, tmp_path / "x.h5", precision="bf16", **xfeat)
    with H5Reader(tmp_path / "x.h5") as reader:
        assert " precision=bf16 " in reader.producer
    assert extract_features(image_dir, tmp_path / "x.h5", precision="bf16", **xfeat).extracted == 0
    with pytest.raises(ArtifactError, match=r"x\.h5 holds entries made by .*settings that differ: precision"):
        extract_features(image_dir, tmp_path / "x.h5", precision="fp32", **xfeat)
    extract_features(image_dir, tmp_path / "x32.h5", precision="fp32", **xfeat)
    with H5Reader(tmp_path / "x32.h5") as reader:  # fp32, the files made before the setting: not named
        assert "precision" not in reader.producer
    # SIFT has no bf16 path: its features are the same in both; the sparse SIFT head's descriptors are not
    sift = dict(frontend="sift", max_keypoints=64, global_preset="supergf-sparse-sift", global_out=tmp_path / "g.h5",
                progress=False)
    extract_features(image_dir, tmp_path / "s.h5", precision="bf16", **sift)
    with H5Reader(tmp_path / "s.h5") as local, H5Reader(tmp_path / "g.h5") as descriptors:
        assert "precision" not in local.producer and " precision=bf16; " in descriptors.producer
    with pytest.raises(ArtifactError, match=r"g\.h5 holds entries made by .*settings that differ: precision"):
        extract_features(image_dir, tmp_path / "s.h5", precision="fp32", **sift)


def test_an_unknown_precision_is_refused_naming_the_flag():
    from supergf.features.extract import ExtractSettings
    from supergf.precision import PrecisionError

    with pytest.raises(PrecisionError, match=r"unknown precision 'fp16'.*--precision"):
        ExtractSettings(precision="fp16")


def test_a_head_without_a_bf16_path_reads_fp32_features(image_dir, tmp_path, weights_dir):
    from supergf.io.h5 import H5Reader

    kwargs = dict(frontend="xfeat", max_keypoints=256, progress=False)
    extract_features(image_dir, tmp_path / "n.h5", global_preset="netvlad-xfeat", global_out=tmp_path / "g.h5",
                     precision="bf16", **kwargs)
    extract_features(image_dir, tmp_path / "x.h5", precision="fp32", **kwargs)
    with H5Reader(tmp_path / "n.h5") as local, H5Reader(tmp_path / "g.h5") as descriptors:
        assert "precision" not in local.producer and "precision" not in descriptors.producer
    for name in ("00.jpg", "sub/01.jpg"):
        np.testing.assert_array_equal(read_entry(tmp_path / "n.h5", name)["descriptors"],
                                      read_entry(tmp_path / "x.h5", name)["descriptors"])
