"""The run layer, above the stages it composes: the pipeline's steps (`steps`) and the persistent
`Localizer` (`localizer`). No module below it imports it.

`Localizer` is imported on first use, so importing a stage module does not load the frontends.
"""


def __getattr__(name: str):
    if name == "Localizer":
        from supergf.pipeline.localizer import Localizer

        return Localizer
    raise AttributeError(f"module 'supergf.pipeline' has no attribute {name!r}")
