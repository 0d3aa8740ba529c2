"""Global-descriptor heads over local features: SuperGF (dense, sparse, the pair) and baselines.

`from supergf.models import SuperGFDense` works; each name is imported on first use. Presets live
in supergf.models.registry, one-pass extraction in supergf.models.global_model.
"""

from __future__ import annotations

from importlib import import_module

_EXPORTS = {
    "SuperGFDense": "supergf.models.supergf_dense",
    "SuperGFSparse": "supergf.models.supergf_sparse",
    "SuperGFPair": "supergf.models.supergf_pair",
    "GeMHead": "supergf.models.gem_head",
    "NetVLAD": "supergf.models.netvlad",
    "VLAD": "supergf.models.vlad",
    "GlobalHead": "supergf.models.base",
    "SparseBatch": "supergf.models.inputs",
    "load_global_model": "supergf.models.global_model",
    "PRESETS": "supergf.models.registry",
}


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'supergf.models' has no attribute {name!r}")
    return getattr(import_module(_EXPORTS[name]), name)


__all__ = sorted(_EXPORTS)
