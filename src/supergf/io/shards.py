"""Shards: one stage split over N independent processes, and their per-shard files merged into one.

`--shard K/N` (K = 0..N-1, as SLURM_ARRAY_TASK_ID, torchrun's RANK or a Kubernetes job's
JOB_COMPLETION_INDEX count) keeps the items whose key hashes to K: crc32(key) mod N. A key's shard
depends on the key alone, not on the rest of the list, so every machine computes the same split
without agreeing on a sorted list, and a rerun over a longer list keeps each finished entry in the
shard file that holds it (the resume skips it). Shard K of N writes `OUT.shard-K-of-N.h5`, a
resumable H5Writer file with the producer a single-process run records.

`merge_shards` copies the entries of all N shard files into OUT, in sorted name order, after
checking that every shard 0..N-1 is there, finished (no part files left), of one producer, and
that no entry is in two shards.
"""

from __future__ import annotations

import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, TypeVar

import h5py

from supergf.errors import SupergfError
from supergf.io.h5 import PRODUCER_ATTR, _atomic_replace, _entries, _reading, open_h5, stamp
from supergf.io.lock import OutputLock

T = TypeVar("T")
_SHARD_NAME = re.compile(r"^(?P<stem>.+)\.shard-(?P<k>\d+)-of-(?P<n>\d+)(?P<suffix>\.[^.]+)$")


class ShardError(SupergfError, ValueError):
    pass


@dataclass(frozen=True)
class Shard:
    index: int  # K, 0-based
    count: int  # N

    def __post_init__(self) -> None:
        if not 0 <= self.index < self.count:
            raise ShardError(f"shard {self.index}/{self.count}: K must be in 0..N-1; e.g. --shard 0/{max(self.count, 2)}")

    def keeps(self, key: str) -> bool:
        return zlib.crc32(key.encode("utf-8")) % self.count == self.index

    def select(self, items: Iterable[T], key: Callable[[T], str] = str) -> list[T]:
        """The items of this shard, in their given order."""
        return [item for item in items if self.keeps(key(item))]

    def path(self, out: str | os.PathLike) -> Path:
        """`out.h5` -> `out.shard-K-of-N.h5`."""
        out = Path(out)
        return out.with_name(f"{out.stem}.shard-{self.index}-of-{self.count}{out.suffix or '.h5'}")


def parse_shard(text: str) -> Shard:
    """'K/N' -> Shard(K, N); a one-line error otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not match:
        raise ShardError(f"--shard {text!r}: expected K/N with 0 <= K < N, e.g. --shard 0/4")
    return Shard(int(match[1]), int(match[2]))


def shard_of_path(path: Path) -> tuple[str, Shard]:
    """The output name and shard a shard file's name gives (`out.shard-K-of-N.h5` -> ('out.h5', K/N))."""
    match = _SHARD_NAME.match(path.name)
    if not match:
        raise ShardError(f"{path}: not a shard file (named OUT.shard-K-of-N.h5 by --shard K/N)")
    return match["stem"] + match["suffix"], Shard(int(match["k"]), int(match["n"]))


def existing_shard_count(out: str | os.PathLike) -> int | None:
    """The N of the shard files of `out` already beside it (the largest, if several), None if none:
    a rerun split the same way resumes them."""
    out = Path(out)
    counts = [shard_of_path(path)[1].count for path in out.parent.glob(f"{out.stem}.shard-*-of-*{out.suffix or '.h5'}")
              if _SHARD_NAME.match(path.name) and shard_of_path(path)[0] == out.name]
    return max(counts, default=None)


def merge_shards(out: str | os.PathLike, shards: list[str | os.PathLike]) -> Path:
    """One hloc file `out` with the entries of every shard, in sorted name order; returns its path."""
    out = Path(out)
    paths = _checked_set([Path(p) for p in shards])
    if any(path.resolve() == out.resolve() for path in paths):
        raise ShardError(f"{out}: is one of the shards being merged; give the output another name")
    owner: dict[str, Path] = {}
    producers: dict[str, Path] = {}
    for path in paths:
        with open_h5(path) as f, _reading(path):
            producers.setdefault(str(f.attrs.get(PRODUCER_ATTR, "")), path)
            names = _entries(f)
        for name in names:
            if name in owner:
                raise ShardError(f"{name!r} is in both {owner[name]} and {path}; shards of one run never overlap, "
                                 "merge the files of one --shard N")
            owner[name] = path
    if len(producers) > 1:
        (a, pa), (b, pb) = list(producers.items())[:2]
        raise ShardError(f"{pa} was made by {a or 'an unrecorded producer'} but {pb} by {b or 'an unrecorded producer'}; "
                         "rerun the shards with the same settings")
    _write(out, owner, next(iter(producers)))
    return out


def _checked_set(paths: list[Path]) -> list[Path]:
    """The shard files, refused unless they are exactly shards 0..N-1 of one N, each finished."""
    if not paths:
        raise ShardError("no shard files given; name every OUT.shard-K-of-N.h5")
    found = {}
    for path in paths:
        _, shard = shard_of_path(path)
        if path.with_name(path.name + ".parts").exists():
            raise ShardError(f"{path}: shard {shard.index}/{shard.count} is unfinished (its .parts folder is there); "
                             "rerun that shard to finish it")
        found.setdefault(shard.count, {})[shard.index] = path
    if len(found) > 1:
        raise ShardError(f"shard files of different N ({', '.join(map(str, sorted(found)))}); merge the files of one run")
    count, by_index = next(iter(found.items()))
    missing = [k for k in range(count) if k not in by_index]
    if missing:
        raise ShardError(f"shard {missing[0]}/{count} is missing ({len(missing)} of {count} missing), e.g. no "
                         f"{Shard(missing[0], count).path(shard_of_path(paths[0])[0])}; run it, or give its file")
    return [by_index[k] for k in range(count)]


def _write(out: Path, owner: dict[str, Path], producer: str) -> None:
    """Copy each entry from its shard into a temporary file, sorted by name, then rename it over `out`."""
    lock = OutputLock(out)
    lock.acquire()
    try:
        tmp = out.with_name(out.name + ".tmp")
        sources: dict[Path, h5py.File] = {}
        try:
            with h5py.File(tmp, "w") as dst:
                for name in sorted(owner):
                    src = sources.get(owner[name]) or sources.setdefault(owner[name], open_h5(owner[name]))
                    parent = os.path.dirname(name)
                    if parent:
                        dst.require_group(parent)
                    src.copy(src[name], dst, name=name)
                stamp(dst, producer)
        finally:
            for f in sources.values():
                f.close()
        _atomic_replace(tmp, out)
    finally:
        lock.release()


def write_empty(path: str | os.PathLike, producer: str) -> None:
    """A shard file without entries, stamped with `producer`, unless `path` exists already."""
    path = Path(path)
    if path.exists():
        return
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        stamp(f, producer)
    _atomic_replace(tmp, path)
