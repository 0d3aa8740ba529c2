"""A run on disk: the folder of a `supergf pipeline` run or of stage commands, and its `run.json`.

`run.json` records the run's configuration (the sections of `RunConfig` that its stages used) and
its artifacts by role (the map, the features it was built from, their global descriptors, ...),
relative to the folder. Every stage command and `run_pipeline` record into the `run.json` of the
folder they write to, so `Localizer.from_run(folder)` needs nothing but the folder.

A pipeline run's folder holds one run's settings: a rerun that would resume its artifacts with
other settings of a resumed section (`RESUMED_SECTIONS`) is refused, naming the keys that differ;
the other sections' stages rewrite their output whole, so a new value replaces the recorded one.
A stage command records its settings as the folder's latest (its own file records what made it,
and a resume of that file with other settings is refused by the file's producer).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from supergf.errors import SupergfError
from supergf.io.text import write_text_atomic
from supergf.pipeline.config import RunConfig, RunConfigError
from supergf.settings import Settings

RUN_FILE = "run.json"
FORMAT = "supergf-run"
# Sections whose artifacts are resumed (entries kept, new ones added): other values cannot join them.
RESUMED_SECTIONS = ("extract", "match", "mapping")
# Settings that change no artifact (whether an untrained head may run at all).
UNRECORDED_KEYS = ("extract.allow_untrained",)
# What each artifact role is, for the error that says which is missing.
ROLES = {
    "model": "the COLMAP model (`supergf map` or `supergf pipeline`)",
    "map_features": "the local features the model was built from",
    "map_global": "the global descriptors of the model's images (`supergf extract --global`)",
    "features": "the latest `supergf extract` output (global:FEATURES: the global descriptors extracted beside it)",
    "poses": "the latest poses file",
    "vocabulary": "the VLAD vocabulary of `supergf fit-vlad`",
}


class RunError(SupergfError, ValueError):
    pass


@dataclass(frozen=True)
class Run:
    """The recorded state of a run folder: its configuration, which sections stages recorded, and
    its artifacts (role -> path)."""

    folder: Path
    config: RunConfig
    sections: tuple[str, ...]
    artifacts: dict[str, str]

    @property
    def file(self) -> Path:
        return self.folder / RUN_FILE

    @classmethod
    def load(cls, folder: str | os.PathLike) -> Run:
        folder = Path(folder)
        path = folder / RUN_FILE
        if not path.is_file():
            raise RunError(f"{folder}: no {RUN_FILE}; give the --out folder of a `supergf pipeline` run or of the "
                           "stage commands (extract, match, map) that built the map")
        try:
            recorded = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise RunError(f"{path}: not a run file ({err}); delete it and rerun the stages into {folder}") from err
        if not isinstance(recorded, dict) or recorded.get("format") != FORMAT:
            raise RunError(f"{path}: not a supergf run file (no \"format\": \"{FORMAT}\"); delete it or use another folder")
        config = RunConfig.from_dict(recorded.get("config", {}), source=str(path))
        return cls(folder, config, tuple(recorded.get("config", {})), dict(recorded.get("artifacts", {})))

    @classmethod
    def open(cls, folder: str | os.PathLike) -> Run:
        """The run recorded in `folder`, or a new one with nothing recorded."""
        folder = Path(folder)
        if (folder / RUN_FILE).exists():
            return cls.load(folder)
        return cls(folder, RunConfig(), (), {})

    def path(self, role: str) -> Path:
        """The artifact of `role`, refused when the run has none or it is gone."""
        if role not in self.artifacts:
            raise RunError(f"{self.file}: records no {role} ({ROLES.get(role, role)}); run that stage into {self.folder}")
        path = self.folder / self.artifacts[role]
        if not path.exists():
            raise RunError(f"{self.file}: its {role} {path} is gone; rerun the stage that writes it")
        return path

    def optional_path(self, role: str) -> Path | None:
        return self.path(role) if role in self.artifacts else None

    def recorded(self, sections: list[Settings], artifacts: dict[str, str | os.PathLike | None], *,
                 refuse_changes: bool = True) -> Run:
        """This run with `sections` and `artifacts` recorded, written to `run.json`. With
        `refuse_changes` (a run that resumes the folder's artifacts), a resumed section
        (`RESUMED_SECTIONS`) recorded before with other values is refused, naming the keys; without
        (a stage command, whose own file records what made it), the new values replace them."""
        for settings in sections:
            changed = [key for key in settings.differing_keys(getattr(self.config, settings.section))
                       if key not in UNRECORDED_KEYS]
            if refuse_changes and settings.section in RESUMED_SECTIONS and settings.section in self.sections and changed:
                raise RunConfigError(
                    f"{self.file}: this folder's run used other settings ({self._values(changed)}); this one has "
                    f"{self._values(changed, settings)}; write into another folder (one folder holds one run's settings)"
                )
        config = self.config.replaced(*sections)
        paths = {role: self.relative(path) for role, path in artifacts.items() if path is not None}
        run = Run(self.folder, config, tuple(dict.fromkeys([*self.sections, *(s.section for s in sections)])),
                  {**self.artifacts, **paths})
        run.write()
        return run

    def relative(self, path: str | os.PathLike) -> str:
        """How run.json names `path`: relative to the folder when inside it, else absolute."""
        try:
            return Path(path).resolve().relative_to(self.folder.resolve()).as_posix()
        except ValueError:
            return str(Path(path).resolve())

    def global_of(self, features_path: str | os.PathLike) -> str:
        """The role of the global descriptors extracted beside `features_path`."""
        return f"global:{self.relative(features_path)}"

    def write(self) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        full = self.config.to_dict()
        recorded = {"format": FORMAT, "config": {name: full[name] for name in self.sections}, "artifacts": self.artifacts}
        return write_text_atomic(self.file, json.dumps(recorded, indent=2, sort_keys=True) + "\n")

    def _values(self, keys: list[str], settings: Settings | None = None) -> str:
        def value(key: str):
            section, name = key.split(".")
            return getattr(settings if settings is not None else getattr(self.config, section), name)

        return ", ".join(f"{key}={value(key)!r}" for key in keys)
