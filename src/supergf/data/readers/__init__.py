"""Readers for the benchmark dataset formats, behind one interface (`VPRDataset` of `Item`s).

    dataset = open_dataset("/data/msls", format="msls", cities="val")   # or format=None: detected
    dataset.queries[0].position, dataset.positives(0), dataset.soft_labels()
"""

from __future__ import annotations

import os
from pathlib import Path

from supergf.data.readers.base import DatasetFormatError, Item, VPRDataset, fov_overlap_labels
from supergf.plugins import load_entry

READERS = {
    "vpr-folder": "supergf.data.readers.vpr_folder:read_vpr_folder",
    "msls": "supergf.data.readers.msls:read_msls",
    "pitts30k": "supergf.data.readers.pitts30k:read_pitts",
    "tokyo247": "supergf.data.readers.tokyo247:read_tokyo247",
    "nordland": "supergf.data.readers.nordland:read_nordland",
    "vpr-bench": "supergf.data.readers.vpr_bench:read_vpr_bench",
    "robotcar-seasons": "supergf.data.readers.robotcar_seasons:read_robotcar_seasons",
    "strecha": "supergf.data.readers.strecha:read_strecha",
    "synthetic": "supergf.data.readers.synthetic:read_synthetic",
}
FORMAT_ALIASES = {"pitts": "pitts30k", "tokyo": "tokyo247"}


def detect_format(root: str | os.PathLike) -> str:
    """The format whose signature files are under `root` (checked most specific first)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetFormatError(f"{root}: missing folder; expected a dataset root")
    signatures = [
        ("synthetic", (root / "manifest.json").is_file() and (root / "overlaps.npz").is_file()),
        ("msls", any((root / split).is_dir() for split in ("train_val", "test")) and bool(_msls_cities(root))),
        ("robotcar-seasons", (root / "intrinsics").is_dir() and (root / "images" / "overcast-reference").is_dir()),
        ("strecha", (root / "gt_dense_cameras").is_dir()),
        ("pitts30k", any(root.glob("pitts*_*.mat")) or any(root.glob("datasets/pitts*_*.mat"))),
        ("tokyo247", (root / "tokyo247.mat").is_file() or (root / "datasets" / "tokyo247.mat").is_file()),
        ("vpr-bench", (root / "query").is_dir() and (root / "ref").is_dir()),
        ("nordland", (root / "summer").is_dir() and (root / "winter").is_dir()),
        ("vpr-folder", (root / "database").is_dir() and (root / "queries").is_dir()),
    ]
    for name, matches in signatures:
        if matches:
            return name
    raise DatasetFormatError(
        f"{root}: not a known dataset layout; pass format= one of {sorted(READERS)} (see docs/datasets.md)"
    )


def open_dataset(root: str | os.PathLike, format: str | None = None, **options) -> VPRDataset:
    """Read the dataset at `root` in `format` (None: detected); options go to that format's reader."""
    name = detect_format(root) if format is None else FORMAT_ALIASES.get(format, format)
    if name not in READERS:
        raise DatasetFormatError(f"unknown dataset format {name!r}; choose one of {sorted(READERS)}")
    return load_entry(READERS[name])(root, **options)


def _msls_cities(root: Path) -> list[Path]:
    return [c for split in ("train_val", "test") for c in (root / split).glob("*/query/seq_info.csv")]


__all__ = ["FORMAT_ALIASES", "READERS", "DatasetFormatError", "Item", "VPRDataset", "detect_format", "fov_overlap_labels", "open_dataset"]
