"""The base of every settings section (`ExtractSettings`, `MatchSettings`, `LocalizeSettings`, ...):
frozen dataclasses whose fields are the settings, declared once with their defaults, and that the
run's configuration (`supergf.pipeline.config.RunConfig`) joins into one."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from supergf.errors import SupergfError


@dataclass(frozen=True)
class Settings:
    section = ""  # the section's name in a run's configuration

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def with_overrides(self, **overrides):
        """A copy with the named fields replaced; an unknown name is refused with the known ones."""
        unknown = sorted(set(overrides) - set(self.keys()))
        if unknown:
            raise SupergfError(f"unknown {self.section} setting(s) {unknown}; known: {self.keys()}")
        return replace(self, **overrides) if overrides else self

    def to_dict(self) -> dict:
        return asdict(self)

    def differing_keys(self, other: Settings) -> list[str]:
        """The `section.key` names whose values differ from `other`'s (a tuple equals its list)."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [f"{self.section}.{key}" for key in mine if _comparable(mine[key]) != _comparable(theirs[key])]


def _comparable(value):
    return list(value) if isinstance(value, tuple) else value
