"""SuperGF: one local-feature pass gives both matching features and a global descriptor.

`supergf.Localizer` (loaded on first use) localizes new images one at a time against a map.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "Localizer":
        from supergf.localization.localizer import Localizer

        return Localizer
    raise AttributeError(f"module 'supergf' has no attribute {name!r}")
