"""A run's configuration: every setting of a run, in one typed, frozen object.

`RunConfig` joins the settings sections of the stages (`ExtractSettings`, `MatchSettings`,
`LocalizeSettings`) and the run's own (`RetrievalSettings`, `MappingSettings`). Each setting is a
field of one section, addressed as `section.key` (`extract.max_keypoints`), which is how CLI
`key=value` overrides, `run.json` and the refusal of a resume with other settings name it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import yaml

from supergf.errors import SupergfError
from supergf.features.extract import ExtractSettings
from supergf.localization.localize import LocalizeSettings
from supergf.localization.mapping import PART_IMAGES, MapperError, check_mapper
from supergf.matching.match import MatchSettings
from supergf.retrieval import PCA_IVF_PROBES
from supergf.settings import Settings

RETRIEVAL_MODES = ("global", "exhaustive")
MAP_PAIRS = ("auto", "sequential")


class RunConfigError(SupergfError, ValueError):
    pass


@dataclass(frozen=True)
class RetrievalSettings(Settings):
    """Which database images a query is matched to. mode: "global" (the `top_k` nearest by the
    extract section's global descriptors, in a faiss index of `index` kind) or "exhaustive" (every
    database image; small sets only); None: "global" with a global preset, else "exhaustive".
    probes: the inverted lists an index of kind "pca-ivf" searches per query."""

    section = "retrieval"
    mode: str | None = None
    top_k: int = 10
    index: str = "auto"
    probes: int = PCA_IVF_PROBES

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in RETRIEVAL_MODES:
            raise RunConfigError(f"unknown retrieval mode {self.mode!r}; choose one of {RETRIEVAL_MODES}")
        if self.top_k < 1:
            raise RunConfigError(f"retrieval.top_k must be at least 1, got {self.top_k}; fix --top-k")
        if self.probes < 1:
            raise RunConfigError(f"retrieval.probes must be at least 1, got {self.probes}; fix --probes")


@dataclass(frozen=True)
class MappingSettings(Settings):
    """How the map of the database images is built. neighbours: the database images matched to
    each one (with known poses its nearest by pose; unposed, a set too large for every pair, its
    nearest by global descriptor; with pairs "sequential", the next ones by name); pairs: which
    unposed database images are matched, "auto" (every pair of a small set, else the nearest by
    global descriptor) or "sequential" (each with its next `neighbours` in name order: photos taken
    along a route, where repeated facades far apart would otherwise be joined); single_camera: without known intrinsics, every database image
    shares one camera (else one per image size and EXIF camera); mapper: the SfM of an unposed
    database, "incremental" (one piece), "hierarchical" (parts of at most `part_images` images,
    mapped apart and merged) or "auto" (hierarchical for more images than one part)."""

    section = "mapping"
    neighbours: int = 10
    pairs: str = "auto"
    single_camera: bool = False
    mapper: str = "auto"
    part_images: int = PART_IMAGES

    def __post_init__(self) -> None:
        if self.neighbours < 1:
            raise RunConfigError(f"mapping.neighbours must be at least 1, got {self.neighbours}; fix --map-neighbours")
        if self.pairs not in MAP_PAIRS:
            raise RunConfigError(f"mapping.pairs must be one of {', '.join(MAP_PAIRS)}, got {self.pairs!r}; fix --map-pairs")
        try:
            check_mapper(self.mapper, self.part_images)
        except MapperError as err:
            raise RunConfigError(str(err)) from err


@dataclass(frozen=True)
class RunConfig:
    """Every setting of a run. The defaults are supergf's flagship run, where they differ from the
    stage functions' own: local features matched at 1024 px (the stage alone reads them at the
    global head's side, one pass for both), LighterGlue (the stage alone: nn-mutual)."""

    extract: ExtractSettings = field(default_factory=lambda: ExtractSettings(resize_max=1024))
    match: MatchSettings = field(default_factory=lambda: MatchSettings(matcher="lighterglue"))
    retrieval: RetrievalSettings = field(default_factory=RetrievalSettings)
    mapping: MappingSettings = field(default_factory=MappingSettings)
    localize: LocalizeSettings = field(default_factory=LocalizeSettings)

    def __post_init__(self) -> None:
        if self.retrieval.mode == "global" and not self.extract.global_preset:
            raise RunConfigError("retrieval.mode 'global' needs extract.global_preset (--global PRESET, see "
                                 "`supergf models`), or use --retrieval exhaustive")

    @classmethod
    def of(cls, **settings: Any) -> RunConfig:
        """The default configuration with settings named by their key alone: `RunConfig.of(frontend="sift",
        top_k=5)`. A key of several sections sets it in each (`precision`: extract's and match's)."""
        sections: dict[str, list[str]] = {}
        for f in fields(cls):
            for key in f.default_factory().keys():
                sections.setdefault(key, []).append(f.name)
        unknown = sorted(set(settings) - set(sections))
        if unknown:
            raise RunConfigError(f"unknown run setting(s) {unknown}; known: {sorted(sections)}")
        return cls().with_overrides({f"{section}.{key}": value for key, value in settings.items()
                                     for section in sections[key]})

    @property
    def retrieval_mode(self) -> str:
        return self.retrieval.mode or ("global" if self.extract.global_preset else "exhaustive")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {section.name: getattr(self, section.name).to_dict() for section in fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Mapping[str, Any]], source: str = "the configuration") -> RunConfig:
        """The configuration of `values` ({section: {key: value}}); unknown sections or keys and
        values of the wrong type are refused, naming `source`."""
        return cls().with_overrides({f"{section}.{key}": value for section, keys in _mapping(values, source).items()
                                     for key, value in _mapping(keys, f"{source}: section {section!r}").items()},
                                    source=source)

    def with_overrides(self, overrides: Mapping[str, Any] | Iterable[str], source: str = "override") -> RunConfig:
        """A copy with `section.key` settings replaced: a mapping of values, or `key=value` strings
        whose values are read as YAML (`extract.max_keypoints=4096`, `extract.global_scales=[1, 1.41]`)."""
        items = overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
        by_section: dict[str, dict[str, Any]] = {}
        for key, value in items:
            section, name = self._split(key, source)
            by_section.setdefault(section, {})[name] = _checked(getattr(self, section), name, value, source)
        try:
            return self.replaced(*(getattr(self, section).with_overrides(**values) for section, values in by_section.items()))
        except SupergfError as err:
            raise RunConfigError(f"{source}: {err}") from err

    def differing_keys(self, other: RunConfig) -> list[str]:
        """The `section.key` names whose values differ between the two."""
        return [key for f in fields(self) for key in getattr(self, f.name).differing_keys(getattr(other, f.name))]

    def replaced(self, *sections: Settings) -> RunConfig:
        """A copy with whole sections replaced."""
        return type(self)(**{**{f.name: getattr(self, f.name) for f in fields(self)},
                             **{settings.section: settings for settings in sections}})

    def _split(self, key: str, source: str) -> tuple[str, str]:
        section, dot, name = key.partition(".")
        sections = [f.name for f in fields(self)]
        if not dot or section not in sections:
            raise RunConfigError(f"{source}: {key!r} is not a run setting; settings are section.key with a section of "
                                 f"{sections} (`supergf <command> --help` lists each command's)")
        return section, name


def parse_override(text: str) -> tuple[str, Any]:
    key, eq, value = text.partition("=")
    if not eq or not key:
        raise RunConfigError(f"override {text!r} is not key=value; write e.g. extract.max_keypoints=4096")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as err:
        raise RunConfigError(f"override {text!r}: its value is not YAML ({err.problem})") from err


_TYPES = {"int": int, "float": (int, float), "str": str, "bool": bool, "dict": dict, "None": type(None),
          "tuple[float, ...]": (list, tuple)}


def _checked(section: Settings, name: str, value: Any, source: str) -> Any:
    """`value` for the field `name` of `section`, refused when it is not of the field's type."""
    annotation = {f.name: f.type for f in fields(section)}.get(name)
    if annotation is None:
        raise RunConfigError(f"{source}: {section.section}.{name} is not a run setting; {section.section} has "
                             f"{section.keys()}")
    allowed = tuple(t for part in str(annotation).split(" | ") for t in _flatten(_TYPES.get(part.strip(), object)))
    wrong_bool = isinstance(value, bool) and bool not in allowed
    if wrong_bool or not isinstance(value, allowed):
        raise RunConfigError(f"{source}: {section.section}.{name} must be {annotation}, got {value!r}")
    return value


def _flatten(kind) -> tuple:
    return kind if isinstance(kind, tuple) else (kind,)


def _mapping(values: Any, source: str) -> Mapping:
    if not isinstance(values, Mapping):
        raise RunConfigError(f"{source}: expected a mapping of settings, got {type(values).__name__}")
    return values

