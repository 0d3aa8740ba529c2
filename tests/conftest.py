"""Shared fixtures. ../shared is found through SUPERGF_SHARED_DIR (set by `make test`);
tests that need it skip loudly when it is missing."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
STRECHA = SHARED / "data" / "strecha_fountain-P11"
CORRIDOR = SHARED / "data" / "corridor"
TEXTURES = SHARED / "textures"


def pytest_report_header(config):
    if not SHARED.is_dir():
        return f"WARNING: {SHARED} is missing: every test that needs shared weights or data will be SKIPPED"
    return f"shared data: {SHARED}; weights: {os.environ.get('SUPERGF_WEIGHTS_DIR', 'not set')}"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"SKIPPED LOUDLY: {path} is missing (no ../shared); this test needs it")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def strecha_dir() -> Path:
    return _require(STRECHA)


@pytest.fixture(scope="session")
def corridor_dir() -> Path:
    return _require(CORRIDOR)


@pytest.fixture(scope="session")
def textures_dir() -> Path:
    return _require(TEXTURES)


@pytest.fixture(scope="session")
def weights_dir() -> Path:
    env = os.environ.get("SUPERGF_WEIGHTS_DIR")
    if not env:
        pytest.skip("SKIPPED LOUDLY: SUPERGF_WEIGHTS_DIR is not set (no ../shared/weights); this test needs it")
    return _require(Path(env))


@pytest.fixture(scope="session")
def served_town(tmp_path_factory) -> tuple[Path, Path]:
    """A rendered tiny town and a finished SIFT run over it, shared by the service tests."""
    from _serving import town_run

    return town_run(tmp_path_factory.mktemp("served-town"))


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    """Tests never touch the network: any download attempt fails the test."""
    import urllib.request

    def refuse(*args, **kwargs):
        raise AssertionError("a test tried to download something")

    monkeypatch.setattr(urllib.request, "urlretrieve", refuse)
    monkeypatch.setattr(urllib.request, "urlopen", refuse)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope="session")
def _private_torch_hub(tmp_path_factory):
    """Keep the torch hub cache of a test run private, so tests never see or alter the user's."""
    os.environ["TORCH_HOME"] = str(tmp_path_factory.mktemp("torch_home"))
    yield
