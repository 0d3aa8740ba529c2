"""Layering of src/supergf: subpackages import each other without cycles, the global heads
(models/) do not import the frontends (features/), pycolmap is imported by
localization/colmap.py alone and dask by pipeline/cluster.py alone."""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "supergf"
IMPORT = re.compile(r"^\s*(?:from|import) supergf\.([a-z_]+)", re.M)


def subpackage_imports() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE).parts
        if len(parts) < 2:  # top-level modules (errors, geometry, weights, __main__) are not subpackages
            continue
        edges[parts[0]] |= {name for name in IMPORT.findall(path.read_text()) if name != parts[0]}
    return edges


def test_no_import_cycles_between_subpackages():
    edges = subpackage_imports()
    assert {"cli", "localization", "retrieval", "training"} <= set(edges)
    cycles = {frozenset({a, b}) for a, targets in edges.items() for b in targets if a in edges.get(b, set())}
    assert not cycles, sorted(tuple(sorted(c)) for c in cycles)


def test_heads_read_local_features_without_importing_the_frontends():
    assert "features" not in subpackage_imports()["models"]


def importers_of(*modules: str) -> set[str]:
    pattern = re.compile(rf"^\s*(?:import|from) (?:{'|'.join(modules)})\b", re.M)
    return {path.relative_to(PACKAGE).as_posix() for path in PACKAGE.rglob("*.py") if pattern.search(path.read_text())}


def test_only_the_colmap_adapter_imports_pycolmap():
    assert importers_of("pycolmap") == {"localization/colmap.py"}


def test_only_the_cluster_runner_imports_dask():
    assert importers_of("dask", "distributed") == {"pipeline/cluster.py"}


def test_the_run_layer_sits_above_the_stages():
    importers = {package for package, targets in subpackage_imports().items() if "pipeline" in targets}
    assert importers <= {"cli", "eval", "serve"}, importers
