"""Local-feature frontends. `get_frontend(name)` builds one; nothing heavy is imported before."""

from __future__ import annotations

from supergf.errors import SupergfError
from supergf.features.base import Frontend, LocalFeatures
from supergf.plugins import load_entry

FRONTENDS = {
    "sift": "supergf.features.sift:SIFT",
    "dsift": "supergf.features.dsift:DenseSIFT",
    "xfeat": "supergf.features.xfeat:XFeat",
    "aliked": "supergf.features.aliked:ALIKED",
    "superpoint": "supergf.features.superpoint:SuperPoint",
}

# Frontends whose small images are upscaled to a global head's resolution, and blurred first when
# noisy (`PassInputs`): measured on XFeat (docs/results.md); on SIFT upscaling lowered netvlad-sift
# and supergf-dense-sift, and ALIKED and SuperPoint have no trained head to measure either with.
UPSCALED_FRONTENDS = frozenset({"xfeat"})


def upscale_side(frontend: str, resolution: tuple[int, int]) -> int | None:
    """The longer side that images of `frontend` are upscaled to for a head trained at `resolution`
    (None: never upscaled)."""
    return max(resolution) if frontend in UPSCALED_FRONTENDS else None


def get_frontend(name: str, **kwargs) -> Frontend:
    """Build the frontend `name` (one of FRONTENDS) with its keyword arguments."""
    if name not in FRONTENDS:
        raise SupergfError(f"unknown frontend {name!r}; choose one of {sorted(FRONTENDS)}")
    return load_entry(FRONTENDS[name])(**kwargs)


__all__ = ["FRONTENDS", "UPSCALED_FRONTENDS", "Frontend", "LocalFeatures", "get_frontend", "upscale_side"]
