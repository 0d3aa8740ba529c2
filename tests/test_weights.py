"""Weight lookup: explicit path -> $SUPERGF_WEIGHTS_DIR -> torch hub cache -> verified download."""

from __future__ import annotations

import hashlib
import shutil
import urllib.request

import pytest
import torch

from supergf import weights
from supergf.weights import KNOWN_WEIGHTS, WeightFile, WeightsError, find_weights, install_in_hub_cache


@pytest.fixture
def fake_known(tmp_path, monkeypatch):
    """A registered weight file 'toy.pt' whose upstream 'download' is a local copy."""
    source = tmp_path / "upstream" / "toy.pt"
    source.parent.mkdir()
    torch.save({"w": torch.arange(4.0)}, source)
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    monkeypatch.setitem(KNOWN_WEIGHTS, "toy.pt", WeightFile("toy.pt", digest, "https://example.invalid/toy.pt", "MIT"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "hub"))
    monkeypatch.delenv(weights.ENV_VAR, raising=False)
    return source, digest


def fake_download(source):
    def download(url, target):
        shutil.copyfile(source, target)

    return download


def test_explicit_path_wins(fake_known, tmp_path):
    own = tmp_path / "mine.pt"
    own.write_bytes(b"anything")
    assert find_weights("toy.pt", explicit=own) == own
    with pytest.raises(WeightsError, match="does not exist"):
        find_weights("toy.pt", explicit=tmp_path / "nope.pt")


def test_env_dir_then_hub_cache(fake_known, tmp_path, monkeypatch):
    source, _ = fake_known
    env_dir = tmp_path / "env"
    env_dir.mkdir()
    shutil.copy(source, env_dir / "toy.pt")
    monkeypatch.setenv(weights.ENV_VAR, str(env_dir))
    assert find_weights("toy.pt") == env_dir / "toy.pt"
    monkeypatch.delenv(weights.ENV_VAR)
    hub = weights.hub_checkpoint_dir()
    hub.mkdir(parents=True)
    shutil.copy(source, hub / "toy.pt")
    assert find_weights("toy.pt") == hub / "toy.pt"


def test_download_is_verified_and_cached(fake_known, monkeypatch):
    source, _ = fake_known
    monkeypatch.setattr(urllib.request, "urlretrieve", fake_download(source))
    path = find_weights("toy.pt")
    assert path == weights.hub_checkpoint_dir() / "toy.pt"
    assert torch.load(path, weights_only=True)["w"].tolist() == [0, 1, 2, 3]


def test_hash_mismatch_names_both_hashes(fake_known, tmp_path, monkeypatch):
    _, digest = fake_known
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not the published bytes")
    monkeypatch.setattr(urllib.request, "urlretrieve", fake_download(corrupt))
    wrong = hashlib.sha256(b"not the published bytes").hexdigest()
    with pytest.raises(WeightsError) as err:
        find_weights("toy.pt")
    assert digest in str(err.value) and wrong in str(err.value)
    assert not (weights.hub_checkpoint_dir() / "toy.pt").exists()


def test_no_download_when_disabled(fake_known):
    with pytest.raises(WeightsError, match="not found"):
        find_weights("toy.pt", download=False)


def test_install_in_hub_cache_links_under_the_asked_name(fake_known, monkeypatch):
    source, _ = fake_known
    monkeypatch.setenv(weights.ENV_VAR, str(source.parent))
    target = install_in_hub_cache("toy.pt", hub_name="toy_v0-pth")
    assert target.name == "toy_v0-pth" and target.read_bytes() == source.read_bytes()


def test_shared_weights_match_published_hashes(weights_dir, monkeypatch):
    monkeypatch.setenv(weights.ENV_VAR, str(weights_dir))
    for name in ["xfeat.pt", "xfeat-lighterglue.pt", "aliked-n16.pth", "aliked_lightglue.pth"]:
        assert find_weights(name, download=False).parent == weights_dir
