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

def frontend_class(name: str) -> type[Frontend]:
    """The class of the frontend `name` (one of FRONTENDS)."""
    if name not in FRONTENDS:
        raise SupergfError(f"unknown frontend {name!r}; choose one of {sorted(FRONTENDS)}")
    return load_entry(FRONTENDS[name])


def get_frontend(name: str, **kwargs) -> Frontend:
    """Build the frontend `name` (one of FRONTENDS) with its keyword arguments."""
    return frontend_class(name)(**kwargs)


__all__ = ["FRONTENDS", "Frontend", "LocalFeatures", "frontend_class", "get_frontend"]
