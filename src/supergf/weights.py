"""Finding pretrained weight files.

Lookup order: an explicit path -> $SUPERGF_WEIGHTS_DIR -> the torch hub cache -> a download from
the upstream address into the torch hub cache. Every file found by name is checked against its
published sha256; a mismatch is an error naming both hashes.
"""

from __future__ import annotations

import hashlib
import os
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import torch

from supergf.errors import SupergfError

ENV_VAR = "SUPERGF_WEIGHTS_DIR"


@dataclass(frozen=True)
class WeightFile:
    filename: str
    sha256: str | None
    url: str
    license: str
    # The name kornia's loaders look for in the hub cache, when it differs from `filename`.
    hub_name: str | None = None


KNOWN_WEIGHTS: dict[str, WeightFile] = {
    w.filename: w
    for w in [
        WeightFile(
            "xfeat.pt",
            "0f5187fd7bedd26c7fe6acc9685444493a165a35ecc087b33c2db3627f3ea10b",
            "https://github.com/verlab/accelerated_features/raw/main/weights/xfeat.pt",
            "Apache-2.0",
        ),
        WeightFile(
            "xfeat-lighterglue.pt",
            "766102df37f11189efe5b0811d1f47c72b22629b79bfabfcfff9d2a2f84654b8",
            "https://github.com/verlab/accelerated_features/raw/main/weights/xfeat-lighterglue.pt",
            "Apache-2.0",
        ),
        WeightFile(
            "aliked-n16.pth",
            "5be8704840ed662d9d8c561bf7279c222092674e7eb05fd0feab94899e9d82f2",
            "https://github.com/Shiaoming/ALIKED/raw/main/models/aliked-n16.pth",
            "BSD-3-Clause",
        ),
        WeightFile(
            "aliked-t16.pth",
            "56782336919db220144a884e710e2b6af13b3b8f8da15b915a239078ab471085",
            "https://github.com/Shiaoming/ALIKED/raw/main/models/aliked-t16.pth",
            "BSD-3-Clause",
        ),
        WeightFile(
            "aliked_lightglue.pth",
            "d975e965b105311a6143194852297dff4f02aea5cc2e10cecfed966ca0e22503",
            "https://github.com/cvg/LightGlue/releases/download/v0.1_arxiv/aliked_lightglue.pth",
            "Apache-2.0",
            hub_name="aliked_lightglue_v0-1_arxiv-pth",
        ),
        WeightFile(
            "superpoint_v1.pth",
            "52b6708629640ca883673b5d5c097c4ddad37d8048b33f09c8ca0d69db12c40e",
            "https://github.com/magicleap/SuperGluePretrainedNetwork/raw/master/models/weights/superpoint_v1.pth",
            "Magic Leap academic/non-commercial",
        ),
        WeightFile(
            "superpoint_v6_from_tf.pth",
            None,  # only its git blob is published, not a sha256
            "https://github.com/rpautrat/SuperPoint/raw/master/weights/superpoint_v6_from_tf.pth",
            "MIT",
        ),
    ]
}


class WeightsError(SupergfError, RuntimeError):
    pass


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def hub_checkpoint_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


def _verified(path: Path, expected: str | None) -> Path:
    if expected is not None:
        actual = sha256_of(path)
        if actual != expected:
            raise WeightsError(
                f"{path}: sha256 {actual} does not match the published {expected}; "
                "delete the file (or point to the right one) and retry"
            )
    return path


def find_weights(filename: str, explicit: str | os.PathLike | None = None, download: bool = True) -> Path:
    """Path of the weight file `filename`, found in the documented order."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_file():
            raise WeightsError(f"weights file {path} does not exist")
        return path
    known = KNOWN_WEIGHTS.get(filename)
    expected = known.sha256 if known else None
    candidates = []
    if os.environ.get(ENV_VAR):
        candidates.append(Path(os.environ[ENV_VAR]) / filename)
    candidates.append(hub_checkpoint_dir() / filename)
    if known and known.hub_name:
        candidates.append(hub_checkpoint_dir() / known.hub_name)
    for path in candidates:
        if path.is_file():
            return _verified(path, expected)
    if known is None or not download:
        where = ", ".join(str(c) for c in candidates)
        raise WeightsError(f"weights {filename!r} not found (looked in {where}); pass an explicit path or set {ENV_VAR}")
    return _download(known)


def _download(known: WeightFile) -> Path:
    target = hub_checkpoint_dir() / known.filename
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_suffix(target.suffix + ".partial")
    try:
        urllib.request.urlretrieve(known.url, partial)
    except OSError as err:
        raise WeightsError(
            f"could not download {known.filename} from {known.url} ({err}); "
            f"download it by hand and set {ENV_VAR} to its folder"
        ) from err
    try:
        _verified(partial, known.sha256)
    except WeightsError:
        partial.unlink(missing_ok=True)
        raise
    partial.replace(target)
    return target


def install_in_hub_cache(filename: str, hub_name: str | None = None) -> Path:
    """Make `filename` visible to loaders that only read the torch hub cache (kornia's).

    The found file is linked (or copied) into the cache under the name such a loader asks for.
    """
    source = find_weights(filename)
    target = hub_checkpoint_dir() / (hub_name or filename)
    if target.resolve() == source.resolve():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists() or target.is_symlink():
        target.unlink()
    try:
        target.symlink_to(source.resolve())
    except OSError:
        import shutil

        shutil.copyfile(source, target)
    return target


def load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from a torch pickle (weights_only) or a safetensors file."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise WeightsError(f"{path} is not a readable torch weights file ({err})") from err
    if not isinstance(state, dict):
        raise WeightsError(f"{path} holds a {type(state).__name__}, not a state dict")
    return state
