"""What every global-descriptor head shares: its input kind and self-describing safetensors files.

A weight file holds the fp16 tensors plus, in its metadata, the class name and the constructor
keyword arguments as JSON, so `from_pretrained(path)` rebuilds the exact architecture before it
loads the tensors strictly. Among the models, this module is the only one that imports safetensors
(training checkpoints have their own, in supergf.training.checkpoint).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from supergf.errors import SupergfError
from supergf.plugins import load_entry
from supergf.precision import DTYPES

InputKind = Literal["dense", "sparse", "both"]

CLASS_KEY = "supergf_class"
CONFIG_KEY = "supergf_config"

# Every head class by name, so a file can be loaded without knowing its class in advance.
HEAD_CLASSES = {
    "SuperGFDense": "supergf.models.supergf_dense:SuperGFDense",
    "SuperGFSparse": "supergf.models.supergf_sparse:SuperGFSparse",
    "GeMHead": "supergf.models.gem_head:GeMHead",
    "NetVLAD": "supergf.models.netvlad:NetVLAD",
    "VLAD": "supergf.models.vlad:VLAD",
}


class ModelFileError(SupergfError, ValueError):
    """A weight file that does not describe the model asked for."""


def config_of(arguments: dict[str, Any]) -> dict[str, Any]:
    """The constructor keyword arguments from `locals()` at the top of an `__init__`, as JSON types
    (tuples become lists), so a config compares equal to its round trip through a file."""
    return json.loads(json.dumps({k: v for k, v in arguments.items() if k not in ("self", "__class__")}))


class GlobalHead(nn.Module):
    """A module that turns one image's local features into one L2-normalised global descriptor.

    Subclasses set `input_kind` ("dense": forward takes a (B, D, h, w) map; "sparse": forward
    takes a `SparseBatch`; "both": a `PairBatch`), store their constructor arguments in
    `self.config` and define `out_dim` (the descriptor length) and `in_dim` (the local descriptor
    length they expect).
    """

    input_kind: InputKind
    config: dict[str, Any]
    # the submodules a bf16 head computes in bf16 (a head among them: its own bf16 parts); the rest
    # (pooling, whitening, a tokenizer that thresholds) stays fp32, each part casting its input
    bf16_parts: tuple[str, ...] = ()

    @property
    def in_dim(self) -> int:
        return int(self.config["in_dim"])

    @property
    def out_dim(self) -> int:
        raise NotImplementedError

    def check_dim(self, dim: int) -> None:
        if dim != self.in_dim:
            raise ValueError(
                f"{type(self).__name__} expects {self.in_dim}-d local descriptors, got {dim}-d: "
                "use the frontend this head (or preset) was built for"
            )

    def whitened(self, pooled: torch.Tensor) -> torch.Tensor:
        """The optional learned whitening (supergf.models.whitening) of pooled descriptors."""
        whitening = getattr(self, "whitening", None)
        return pooled if whitening is None else whitening(pooled)

    def to_precision(self, precision: str) -> GlobalHead:
        """This head, converted in place: its `bf16_parts` to `precision` ("fp32" or "bf16")."""
        for name in self.bf16_parts:
            part = getattr(self, name, None)
            if isinstance(part, GlobalHead):
                part.to_precision(precision)
            elif part is not None:
                part.to(DTYPES[precision])
        return self

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Write fp16 tensors and the JSON config to `path` (a .safetensors file); the same
        tensors and config always give the same bytes."""
        from safetensors.torch import save

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tensors = {
            name: (t.half() if t.is_floating_point() else t).cpu().contiguous()
            for name, t in self.state_dict().items()
        }
        metadata = {"format": "pt", CLASS_KEY: type(self).__name__, CONFIG_KEY: json.dumps(self.config)}
        path.write_bytes(sorted_metadata(save(tensors, metadata=metadata)))
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> GlobalHead:
        """The model stored in `path`, loaded strictly, in eval mode.

        Called on a subclass, the file must hold that class; called on GlobalHead, any head.
        """
        path = Path(path)
        class_name, config = read_header(path)
        if cls is not GlobalHead and class_name != cls.__name__:
            raise ModelFileError(
                f"{path} holds a {class_name}, not a {cls.__name__}; "
                f"load it with {class_name}.from_pretrained or pick the right file"
            )
        model = head_class(class_name)(**config)
        load_tensors_into(model, path)
        return model.eval()


def sorted_metadata(data: bytes) -> bytes:
    """The bytes of a safetensors file with its metadata keys sorted. safetensors writes them in
    hash order, which changes from call to call, so the sha256 of a file written again from the
    same tensors would differ; sorted, it is the same."""
    size = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + size])
    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > size:
        raise ValueError(f"the sorted safetensors header is {len(text)} bytes, longer than the {size} it replaces")
    return data[:8] + text.ljust(size) + data[8 + size :]


def head_class(class_name: str) -> type[GlobalHead]:
    if class_name not in HEAD_CLASSES:
        raise ModelFileError(f"unknown head class {class_name!r}; known: {sorted(HEAD_CLASSES)}")
    return load_entry(HEAD_CLASSES[class_name])


def read_header(path: Path) -> tuple[str, dict[str, Any]]:
    """(class name, constructor config) from a SuperGF safetensors file's metadata."""
    from safetensors import safe_open

    if not path.is_file():
        raise ModelFileError(f"weights file {path} does not exist; check the path")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except Exception as err:
        raise ModelFileError(
            f"{path} is not a safetensors file ({err}); SuperGF heads load only files written by save_pretrained"
        ) from err
    if CLASS_KEY not in metadata or CONFIG_KEY not in metadata:
        raise ModelFileError(
            f"{path} has no SuperGF metadata ({CLASS_KEY}, {CONFIG_KEY}); "
            "it was not written by save_pretrained: re-export the model with save_pretrained"
        )
    return metadata[CLASS_KEY], json.loads(metadata[CONFIG_KEY])


def load_tensors_into(model: GlobalHead, path: Path) -> None:
    """Load `path` into `model` strictly; wrong names or shapes raise a ModelFileError."""
    from safetensors.torch import load_file

    stored = load_file(str(path))
    expected = model.state_dict()
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    wrong_shape = [
        f"{k}: file {tuple(stored[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(stored) & set(expected))
        if stored[k].shape != expected[k].shape
    ]
    if missing or unexpected or wrong_shape:
        raise ModelFileError(
            f"{path} does not fit {type(model).__name__}({model.config}): "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shapes {wrong_shape[:5]}; "
            "use the file saved for this configuration (or the preset it was trained as)"
        )
    not_finite = [k for k in sorted(expected) if stored[k].is_floating_point() and not stored[k].isfinite().all()]
    if not_finite:
        raise ModelFileError(f"{path}: {not_finite[:5]} hold NaN or inf; fit or train the file again (a VLAD "
                             "vocabulary: `supergf fit-vlad` on images that give keypoints)")
    state = {k: stored[k].to(expected[k].dtype) for k in expected}
    model.load_state_dict(state, strict=True)
