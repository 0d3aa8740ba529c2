"""Tokyo 24/7 (NetVLAD's dbStruct file; the same parser serves TokyoTM).

The database lists 12 cutouts per panorama in a row; flags['panorama_index'] groups them.

    root/tokyo247.mat   (or root/datasets/tokyo247.mat)
    database images: root/images/<dbImageFns>  or root/<dbImageFns>
    query images:    root/query/<qImageFns>    or root/queries/<qImageFns>, root/<qImageFns>
"""

from __future__ import annotations

import os
from pathlib import Path

from supergf.data.readers.base import DatasetFormatError, VPRDataset
from supergf.data.readers.netvlad_mat import read_dbstruct

CUTOUTS_PER_PANORAMA = 12


def read_tokyo247(
    root: str | os.PathLike,
    *,
    mat_name: str = "tokyo247.mat",
    positive_dist: float | None = None,
) -> VPRDataset:
    """Read tokyo247.mat; positives within posDistThr (25 m) unless `positive_dist` is given."""
    root = Path(root)
    candidates = [root / mat_name, root / "datasets" / mat_name]
    mat_path = next((p for p in candidates if p.is_file()), None)
    if mat_path is None:
        raise DatasetFormatError(
            f"{candidates[0]}: missing file; expected NetVLAD's {mat_name} dbStruct (or at {candidates[1]})"
        )
    return read_dbstruct(
        mat_path,
        format="tokyo247",
        root=root,
        database_dirs=[root / "images", root],
        query_dirs=[root / "query", root / "queries", root],
        positive_dist=positive_dist,
        cutouts_per_panorama=CUTOUTS_PER_PANORAMA,
    )
