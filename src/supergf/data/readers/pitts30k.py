"""Pittsburgh 30k/250k (NetVLAD's dbStruct files).

    root/datasets/pitts30k_{train,val,test}.mat   (or root/pitts30k_*.mat)
    database images: root/<dbImageFns>  (pytorch-NetVLAD)  or root/images/<dbImageFns>  (MATLAB NetVLAD)
    query images:    root/queries_real/<qImageFns>       or root/queries/<qImageFns>
"""

from __future__ import annotations

import os
from pathlib import Path

from supergf.data.readers.base import DatasetFormatError, VPRDataset
from supergf.data.readers.netvlad_mat import read_dbstruct


def read_pitts(
    root: str | os.PathLike,
    *,
    split: str = "test",
    scale: str = "30k",
    positive_dist: float | None = None,
) -> VPRDataset:
    """Read pitts<scale>_<split>.mat; positives within posDistThr (25 m) unless `positive_dist` is given."""
    root = Path(root)
    name = f"pitts{scale}_{split}.mat"
    candidates = [root / "datasets" / name, root / name]
    mat_path = next((p for p in candidates if p.is_file()), None)
    if mat_path is None:
        raise DatasetFormatError(f"{candidates[0]}: missing file; expected NetVLAD's {name} (or at {candidates[1]})")
    return read_dbstruct(
        mat_path,
        format=f"pitts{scale}",
        root=root,
        database_dirs=[root, root / "images"],
        query_dirs=[root / "queries_real", root / "queries"],
        positive_dist=positive_dist,
    )
