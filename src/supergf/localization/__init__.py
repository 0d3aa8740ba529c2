"""Reference maps and 6-DoF localization. `colmap` is the only module of the project that imports pycolmap.

`Localizer` is imported on first use, so importing a stage module does not load the frontends.
"""


def __getattr__(name: str):
    if name == "Localizer":
        from supergf.localization.localizer import Localizer

        return Localizer
    raise AttributeError(f"module 'supergf.localization' has no attribute {name!r}")
