"""fit-vlad: a VLAD vocabulary of the user's database, used through extract --global-weights."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from supergf.cli.main import main
from supergf.io.h5 import H5Reader
from supergf.models.global_model import load_global_model
from supergf.retrieval.vocabulary import VocabularyError, fit_vlad


@pytest.fixture
def db_images(tmp_path, corridor_dir):
    folder = tmp_path / "db"
    folder.mkdir()
    for i in range(0, 40, 5):
        shutil.copy2(corridor_dir / "ref" / f"{i:07d}.jpg", folder / f"{i:07d}.jpg")
    return folder


@pytest.mark.shared
def test_fitted_vocabulary_describes_like_the_preset(tmp_path, db_images, weights_dir):
    path = fit_vlad(db_images, tmp_path / "vocab.safetensors", global_preset="vlad-xfeat", progress=False)
    model = load_global_model("vlad-xfeat", weights=path)
    centroids = model.head.centroids.float().numpy()
    assert centroids.shape == (64, 64) and bool(model.head.fitted)
    assert np.allclose(np.linalg.norm(centroids, axis=1), 1, atol=0.2)  # k-means of unit descriptors
    again = fit_vlad(db_images, tmp_path / "again.safetensors", global_preset="vlad-xfeat", progress=False)
    assert np.array_equal(load_global_model("vlad-xfeat", weights=again).head.centroids.numpy(),
                          model.head.centroids.numpy())  # seeded


@pytest.mark.shared
def test_fit_vlad_then_extract_from_the_command_line(tmp_path, db_images, weights_dir, capsys):
    vocab = tmp_path / "vocab.safetensors"
    assert main(["fit-vlad", "--images", str(db_images), "--out", str(vocab)]) == 0
    assert "--global-weights" in capsys.readouterr().out
    assert main(["extract", "--images", str(db_images), "--frontend", "xfeat", "--out", str(tmp_path / "f.h5"),
                 "--global", "vlad-xfeat", "--global-weights", str(vocab), "--global-out", str(tmp_path / "g.h5")]) == 0
    with H5Reader(tmp_path / "g.h5") as reader:
        descriptors = np.stack([reader.get(n, "global_descriptor") for n in reader.names()])
    assert descriptors.shape == (8, 4096)
    assert np.allclose(np.linalg.norm(descriptors, axis=1), 1, atol=1e-3)
    assert len({d.tobytes() for d in descriptors}) == 8


@pytest.mark.shared
def test_a_word_reaches_fit_vlad_and_its_settings_are_recorded(tmp_path, db_images, weights_dir, capsys):
    from supergf.pipeline.run import Run

    args = ["fit-vlad", "--images", str(db_images), "--out"]
    assert main([*args, str(tmp_path / "few.safetensors"), "extract.max_keypoints=4"]) == 2
    assert "fewer than the 64 centres" in capsys.readouterr().err
    assert main([*args, str(tmp_path / "vocab" / "v.safetensors"), "--max-keypoints", "512"]) == 0
    recorded = Run.load(tmp_path / "vocab")
    assert recorded.config.extract.max_keypoints == 512 and recorded.config.extract.global_preset == "vlad-xfeat"
    assert recorded.artifacts["vocabulary"] == "v.safetensors"


def test_fit_vlad_refuses_a_head_that_is_not_vlad(tmp_path):
    with pytest.raises(VocabularyError, match="not VLAD"):
        fit_vlad(tmp_path, tmp_path / "v.safetensors", global_preset="netvlad-xfeat")


@pytest.mark.shared
def test_too_few_descriptors_for_the_vocabulary(tmp_path, db_images, weights_dir):
    with pytest.raises(VocabularyError, match="fewer than the 64 centres"):
        fit_vlad(db_images, tmp_path / "v.safetensors", global_preset="vlad-xfeat", max_keypoints=4, progress=False)


class _Features:
    """Just enough of H5Reader: each image's scores and descriptors (D x N, as hloc stores them)."""

    def __init__(self, descriptors: dict[str, np.ndarray]):
        self.descriptors = descriptors

    def get(self, name, key=None):
        group = {"descriptors": self.descriptors[name].T, "scores": np.ones(len(self.descriptors[name]))}
        return group if key is None else group[key]


@pytest.mark.parametrize("cap", [7, 1000])
def test_descriptor_sample_is_one_uniform_draw_read_image_by_image(monkeypatch, cap):
    from supergf.retrieval import vocabulary

    rng = np.random.default_rng(3)
    per_image = {f"{i}.jpg": rng.normal(size=(n, 4)).astype(np.float32) for i, n in enumerate([5, 0, 9, 3])}
    monkeypatch.setattr(vocabulary, "MAX_DESCRIPTORS", cap)
    sample = vocabulary._sample_descriptors(_Features(per_image), list(per_image), np.random.default_rng(0))
    everything = np.concatenate(list(per_image.values()))
    expected = everything[np.random.default_rng(0).choice(17, cap, replace=False)] if cap < 17 else everything
    assert np.array_equal(sample, expected)


def test_a_vocabulary_holding_nan_is_blamed_on_itself(tmp_path, capsys):
    from supergf.models.base import ModelFileError

    model = load_global_model("vlad-xfeat", allow_untrained=True)
    model.head.centroids.data[0, 0] = float("nan")
    path = tmp_path / "nan.safetensors"
    model.head.save_pretrained(path)
    with pytest.raises(ModelFileError, match=r"nan.safetensors: \['centroids'\] hold NaN or inf; fit or train"):
        load_global_model("vlad-xfeat", weights=path)
