"""The one place that reads MATLAB files (scipy.io): a named struct as a dict of plain values."""

from __future__ import annotations

from pathlib import Path

import scipy.io

from supergf.data.readers.base import DatasetFormatError, require_file


def load_struct(path: Path, name: str) -> dict:
    """The struct variable `name` of a v5/v7 .mat file, cells as arrays, singleton dimensions squeezed."""
    require_file(path, f"a MATLAB .mat file holding the struct {name!r}")
    try:
        contents = scipy.io.loadmat(path, simplify_cells=True)
    except NotImplementedError:
        raise DatasetFormatError(
            f"{path}: a MATLAB v7.3 (HDF5) file, which is not supported; re-save it with save(..., '-v7')"
        ) from None
    except (ValueError, OSError, TypeError) as err:
        raise DatasetFormatError(f"{path}: not a readable MATLAB .mat file ({err})") from None
    if name not in contents or not isinstance(contents[name], dict):
        found = sorted(k for k in contents if not k.startswith("__"))
        raise DatasetFormatError(f"{path}: no struct {name!r}; found variables {found or 'none'}")
    return contents[name]
