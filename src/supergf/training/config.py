"""Training configuration: a YAML file shipped in supergf/configs, plus `key=value` overrides."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from supergf.errors import SupergfError


class ConfigError(SupergfError, ValueError):
    pass


WHITENING_MODES = ("learned", "closed-form")
PRECISIONS = ("fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")
# Head overrides that train a stage of the preset's own head (its readout or token centring fitted
# later, docs/training.md): the file still reads images at the preset's resolution.
STAGE_OVERRIDES = {"readout", "token_centring"}


@dataclass
class TrainConfig:
    """Everything a training run depends on; stored in every checkpoint."""

    preset: str = "supergf-dense-xfeat"  # a name from supergf.models.registry
    # a folder (synthetic town output, MSLS, VPR folder, ...) or a list of them, trained on side by side
    dataset: str | list[str] = ""
    dataset_format: str = "auto"
    out_dir: str = "runs/train"
    cache_dir: str = ""  # default: <out_dir>/cache
    # (W, H) of the frontend input; default: the preset's, the resolution its head infers at. Another
    # one is refused unless head_overrides (beyond STAGE_OVERRIDES) make the head another architecture
    resolution: tuple[int, int] | None = None
    # keypoints extracted per training image; default: the preset's training budget
    # (Preset.train_keypoints); dense heads ignore the keypoints
    max_keypoints: int | None = None
    head_overrides: dict[str, Any] = field(default_factory=dict)  # e.g. {"dim": 128}
    # a weights file of the preset's architecture to start from instead of the k-means starts
    # (fine-tuning a shipped head); "" starts fresh
    init_weights: str = ""
    epochs: int = 10
    steps_per_epoch: int = 100
    queries_per_step: int = 4  # paper: 4
    # training queries are drawn with these weights, keyed by the folder of the query image
    # (e.g. {query_night: 3} in our towns); folders not named weigh 1
    query_weights: dict[str, float] = field(default_factory=dict)
    soft_negatives: int = 2  # paper: alpha = 2, 0 < S < 0.5
    negatives: int = 100  # paper: beta = 100, S = 0
    positive_threshold: float = 0.5
    mining_pool: int = 1000  # random S = 0 candidates per query, of which the most similar are kept
    refresh_every: int = 50  # steps between refreshes of the database-descriptor cache
    lr: float = 1e-4
    lr_min: float = 1e-6
    weight_decay: float = 1e-4
    ap_bins: int = 25
    # "learned": fitted once, then trained with the rest; "closed-form": only a centring while
    # training, refitted in closed form for every validation and export (docs/training.md)
    whitening: str = "learned"
    # PCA-whitening regulariser: directions are scaled by 1/sqrt(lambda + shrink * mean(lambda))
    whitening_shrink: float = 0.1
    # images a closed-form whitening is fitted to (a seeded random sample; all of them when fewer);
    # 0: 1024, or twice its input length for a whitening that also reduces
    whitening_images: int = 0
    in_batch_lists: bool = False  # rank each query against all of the step's candidates (exact labels)
    ap_adaptive_range: bool = False  # quantise over each list's own range (see losses.ap.quantised_ap)
    decorrelation_weight: float = 0.1  # sparse heads only (eq. 10)
    val_fraction: float = 0.1  # held-out queries for per-epoch validation
    seed: int = 0
    threads: int = 0  # torch threads per process; 0 keeps torch's default
    # "bf16": the head's forward in training steps runs under bf16 autocast (weights, loss, optimizer,
    # mining and validation stay fp32). About twice as fast on CPUs with AMX (Intel Sapphire Rapids
    # and later); slower than fp32 on CPUs without bf16 units (docs/training.md)
    precision: str = "fp32"
    # "auto": each rank's CUDA device when torch sees one (nccl between ranks), else the CPU (gloo).
    # The feature cache stays in host memory; each step's batch is copied to the device
    device: str = "auto"

    def __post_init__(self) -> None:
        self._fill_from_preset()
        if self.whitening not in WHITENING_MODES:
            raise ConfigError(f"whitening={self.whitening!r}: choose one of {WHITENING_MODES}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision={self.precision!r}: choose one of {PRECISIONS}")
        if not isinstance(self.dataset, str) and not (
                isinstance(self.dataset, (list, tuple)) and all(isinstance(d, str) for d in self.dataset)):
            raise ConfigError(f"dataset={self.dataset!r}: expected a folder or a list of folders")
        if self.device not in DEVICES:
            raise ConfigError(f"device={self.device!r}: choose one of {DEVICES}")
        for f in dataclasses.fields(self):
            if f.type in _SCALARS:
                setattr(self, f.name, _coerce(f.name, getattr(self, f.name), _SCALARS[f.type]))
        if self.whitening_images < 0:
            raise ConfigError(f"whitening_images={self.whitening_images}: give a number of images, or 0 for the default")
        self._check_readout()

    @property
    def head_kwargs(self) -> dict[str, Any]:
        """The trained head's keyword arguments: the preset's, with head_overrides on top."""
        from supergf.models.registry import get_preset

        return {**get_preset(self.preset).head_kwargs, **self.head_overrides}

    def _check_readout(self) -> None:
        if self.head_kwargs.get("readout") == "slots" and self.epochs * self.steps_per_epoch:
            raise ConfigError(f"{self.preset} reads its clusters out with readout 'slots', fitted in closed form on a "
                              "trained clustering (init_weights) with no step: set epochs: 0, or train with "
                              "head_overrides: {readout: gem}")

    def _fill_from_preset(self) -> None:
        from supergf.models.registry import get_preset

        try:
            preset = get_preset(self.preset)
        except KeyError as err:
            raise ConfigError(str(err)) from None
        if preset.parts:
            names = " and ".join(part.name for part in preset.parts)
            raise ConfigError(f"{self.preset} joins the trained heads of {names} and has no training of its own; "
                              "train those presets")
        self.resolution = tuple(int(v) for v in (self.resolution or preset.resolution))
        keypoints = preset.train_keypoints if self.max_keypoints is None else self.max_keypoints
        self.max_keypoints = _coerce("max_keypoints", keypoints, int)
        if self.resolution != preset.resolution and not set(self.head_overrides) - STAGE_OVERRIDES:
            w, h = preset.resolution
            raise ConfigError(
                f"resolution={list(self.resolution)}, but {self.preset} reads images at {w}x{h}; "
                f"drop the resolution key (it defaults to the preset's) or train a preset of that resolution"
            )

    @property
    def cache_path(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir else Path(self.out_dir) / "cache"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        return cls(**json.loads(text))


def _coerce(key: str, value: Any, kind: type) -> Any:
    """YAML reads `1e-5` as a string (1.1 needs `1.0e-5`) and `3` as an int: take what a user means."""
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}={value!r}: expected true or false")
    try:
        converted = kind(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}={value!r}: expected a number ({kind.__name__})") from None
    if kind is int and converted != float(value):
        raise ConfigError(f"{key}={value!r}: expected a whole number")
    return converted


_SCALARS = {"int": int, "float": float, "bool": bool}


def shipped_configs() -> list[str]:
    return sorted(p.name for p in resources.files("supergf.configs").iterdir() if p.name.endswith(".yaml"))


def load_config(path: str | Path, overrides: list[str] = ()) -> TrainConfig:
    """The config in `path` (a file, or the name of a shipped config) with `key=value` overrides applied."""
    text = _read_config_text(path)
    try:
        values = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({err})") from err
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like key=value")
        values[key.strip()] = yaml.safe_load(raw)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown keys {unknown}; known keys: {sorted(known)}")
    return TrainConfig(**values)


def _read_config_text(path: str | Path) -> str:
    candidate = Path(path)
    if candidate.is_file():
        return candidate.read_text()
    shipped = resources.files("supergf.configs") / str(path)
    if shipped.is_file():
        return shipped.read_text()
    raise ConfigError(f"config {path} not found; give a YAML file or one of the shipped configs {shipped_configs()}")
