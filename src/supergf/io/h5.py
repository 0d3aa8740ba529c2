"""hloc-compatible HDF5 artifacts, written so that a SIGKILL at any moment loses nothing valid.

An HDF5 file being written is not safe to kill: its metadata can be left half-updated. So
`H5Writer` never writes into the target in place. New groups are buffered, then written as a
small "part" file `<out>.parts/NNNNNN.h5` (written under a temporary name, fsynced, renamed).
`close()` merges the parts into a copy of the target and renames the copy over it. At any
instant the target is either absent or a complete, closed file; parts are complete or ignored.
A resumed run treats the names in the target and in finished parts as done, and only when they
were made by the same producer (the settings that determine an entry, e.g. the global model's
weights): resuming with other settings would mix two kinds of entry in one file.

Integrity: every numeric dataset carries the crc32 of its bytes (attribute `crc32`), and readers
check it, and that floating-point data is finite, on every read; a NaN or inf is never written.
Files without checksums (from hloc) get the finite check only.

Concurrency: a writer holds an exclusive lock on `<out>.lock` (which records its pid) from its
creation to `close()`; a second writer of the same output is refused with the owner's pid. The
kernel releases the lock when its owner dies, so the lock file a killed run leaves is taken over.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

import h5py
import numpy as np

from supergf.errors import SupergfError
from supergf.io.lock import OutputLock

# One of these datasets marks an HDF5 group as an image entry.
ENTRY_DATASETS = ("keypoints", "global_descriptor", "matches0", "dense")
PRODUCER_ATTR = "supergf_producer"
CHECKSUM_ATTR = "crc32"
# sha256 of the sorted entry names a supergf writer left in the file: entries another tool added
# (or removed) since then do not match it, and a resume does not take them as its own.
ENTRIES_ATTR = "supergf_entries"


class ArtifactError(SupergfError, RuntimeError):
    pass


class ProducerMismatchError(ArtifactError):
    """An artifact holds entries made another way (settings, weights) than the run resuming it."""

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path

    def __reduce__(self):  # pickled with its path: a cluster task's error reaches the client whole
        return type(self), (self.args[0], self.path)


def producer_differences(recorded: str, wanted: str) -> list[str]:
    """The settings (`key=value` words of two producer strings) whose values differ, by key;
    `frontend` when the first word (the frontend) differs, `weights` when the head's identity after
    "; " does."""
    def words(producer: str) -> tuple[dict[str, str], str, str]:
        settings, _, identity = producer.partition("; ")
        first, *rest = settings.split(" ") or [""]
        return dict(word.partition("=")[::2] for word in rest), first, identity

    (mine, frontend0, head0), (theirs, frontend1, head1) = words(recorded), words(wanted)
    differing = ["frontend"] if frontend0 != frontend1 else []
    differing += [key for key in sorted(mine.keys() | theirs.keys()) if mine.get(key) != theirs.get(key)]
    return differing + (["global head or its weights"] if head0 != head1 else [])


def open_h5(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an artifact, with an error that names the file and the fix."""
    if Path(path).is_dir():
        raise ArtifactError(f"{path}: a folder, not an HDF5 file; give the path of a file")
    try:
        return h5py.File(path, mode)
    except FileNotFoundError as err:
        raise ArtifactError(f"{path}: no such file; run the stage that writes it first") from err
    except OSError as err:
        raise ArtifactError(
            f"{path}: not a readable HDF5 file ({err}); delete it and rerun the stage that writes it"
        ) from err


def list_entries(path: str | os.PathLike) -> list[str]:
    """Names of all image entries (groups with one of ENTRY_DATASETS), nested names joined by '/'."""
    with open_h5(path) as f, _reading(Path(path)):
        return _entries(f)


def _entries(f: h5py.File) -> list[str]:
    names: list[str] = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and any(k in obj for k in ENTRY_DATASETS):
            names.append(name)

    f.visititems(visit)
    return names


def entries_digest(names: Iterable[str]) -> str:
    return hashlib.sha256("\0".join(sorted(names)).encode()).hexdigest()


def stamp(f: h5py.File, producer: str) -> None:
    """Record `producer` (when given) and the digest of the file's entries, as a writer's last step."""
    if producer:
        f.attrs[PRODUCER_ATTR] = producer
    f.attrs[ENTRIES_ATTR] = entries_digest(_entries(f))


def read_entry(path: str | os.PathLike, name: str) -> dict[str, np.ndarray]:
    with H5Reader(path) as reader:
        return reader.get(name)


def _checksum(value: np.ndarray) -> int | None:
    """crc32 of a numeric array's bytes; None for other data (strings, objects)."""
    value = np.asarray(value)
    return zlib.crc32(np.ascontiguousarray(value).tobytes()) if value.dtype.kind in "biuf" else None


def _nonfinite(value: np.ndarray) -> bool:
    value = np.asarray(value)
    return value.dtype.kind == "f" and not np.isfinite(value).all()


def _checked(path: Path, name: str, key: str, dataset: h5py.Dataset) -> np.ndarray:
    """A dataset's value, verified against its checksum (when it has one) and for finite floats."""
    value = dataset[()]
    expected = dataset.attrs.get(CHECKSUM_ATTR)
    if expected is not None and _checksum(value) != int(expected):
        raise ArtifactError(f"{path}: {name}/{key} fails its checksum, the file is corrupt; "
                            "delete it and rerun the stage that writes it")
    if _nonfinite(value):
        raise ArtifactError(f"{path}: {name}/{key} holds NaN or inf, the file is corrupt; "
                            "delete it and rerun the stage that writes it")
    return value


@contextmanager
def _reading(path: Path) -> Iterator[None]:
    """HDF5 library errors of a damaged file (broken metadata) as one ArtifactError naming it."""
    try:
        yield
    except ArtifactError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError) as err:
        raise ArtifactError(f"{path}: damaged HDF5 file ({err}); delete it and rerun the stage that writes it") from err


@contextmanager
def _writing(target: Path, tmp: Path) -> Iterator[None]:
    """A failed write of `tmp` (a full disk, an I/O error) as one ArtifactError naming `target`,
    with `tmp` removed so it holds no space; the finished parts stay for the rerun."""
    try:
        yield
    except (OSError, RuntimeError) as err:
        tmp.unlink(missing_ok=True)
        reason = " ".join(str(err).split())
        reason = "no space left on device" if "errno = 28" in reason or "No space left" in reason else reason[:200]
        raise ArtifactError(f"{target}: writing {tmp.name} failed ({reason}); free disk space and rerun: the work "
                            "finished before is kept") from err


class H5Reader:
    """Keeps one artifact open for many reads."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.file = open_h5(path)

    def names(self) -> list[str]:
        with _reading(self.path):
            return _entries(self.file)

    @property
    def producer(self) -> str:
        """What made the entries (H5Writer's producer); empty for files that do not record it."""
        with _reading(self.path):
            return str(self.file.attrs.get(PRODUCER_ATTR, ""))

    def shape(self, name: str, key: str) -> tuple[int, ...]:
        """The shape of one dataset, read from its header alone."""
        with _reading(self.path):
            return tuple(self.file[name][key].shape)

    def checksum(self, name: str, key: str) -> int | None:
        """The crc32 a supergf writer recorded for one dataset; None for a file that records none."""
        with _reading(self.path):
            value = self.file[name][key].attrs.get(CHECKSUM_ATTR)
        return None if value is None else int(value)

    def __contains__(self, name: str) -> bool:
        with _reading(self.path):
            return name in self.file

    def keys(self, name: str) -> list[str]:
        """The dataset names of entry `name` (empty when there is no such entry)."""
        with _reading(self.path):
            return list(self.file[name]) if name in self.file else []

    def get(self, name: str, key: str | None = None):
        """One dataset of entry `name` (or all of them as a dict), verified (see the module docstring)."""
        with _reading(self.path):
            if name not in self.file:
                raise ArtifactError(f"{self.path}: no entry {name!r}; was it extracted?")
            group = self.file[name]
            if key is not None:
                if key not in group:
                    raise ArtifactError(f"{self.path}: entry {name!r} has no {key!r}; rerun the stage that writes it")
                return _checked(self.path, name, key, group[key])
            # not group.items(): its generator holds h5py's global lock, and an error raised while it
            # is suspended would leave the lock taken (the next close() of any file then hangs)
            return {key: _checked(self.path, name, key, group[key]) for key in list(group)}

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> H5Reader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_replace(tmp: Path, target: Path) -> None:
    _fsync_file(tmp)
    os.replace(tmp, target)
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _write_groups(f: h5py.File, entries: Iterable[tuple[str, dict[str, np.ndarray]]]) -> None:
    for name, datasets in entries:
        group = f.require_group(name)
        for key, value in datasets.items():
            value = np.asarray(value)
            dataset = group.create_dataset(key, data=value)
            checksum = _checksum(value)
            if checksum is not None:
                dataset.attrs[CHECKSUM_ATTR] = np.uint32(checksum)


class H5Writer:
    """Adds entries to an hloc HDF5 file; resumable and safe to kill (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, flush_every: int = 64, flush_seconds: float = 30.0,
                 producer: str = ""):
        """producer: what made the entries (settings, weights); a file or part holding entries of
        another producer is refused instead of resumed. Empty: not checked."""
        self.path = Path(path)
        self.parts_dir = self.path.with_name(self.path.name + ".parts")
        self.producer = producer
        self.flush_every = flush_every
        self.flush_seconds = flush_seconds
        self._buffer: list[tuple[str, dict[str, np.ndarray]]] = []
        self._last_flush = time.monotonic()
        self._lock = OutputLock(self.path)
        self._lock.acquire()
        try:
            self._clean_leftovers()
            self.done = self._finished_names()
        except BaseException:
            self.release()
            raise

    def _clean_leftovers(self) -> None:
        for stale in [self.path.with_name(self.path.name + ".tmp"), *self.parts_dir.glob("*.tmp")]:
            stale.unlink(missing_ok=True)

    def _refuse_other_producer(self, path: Path, found: str) -> None:
        if not self.producer or found == self.producer:
            return
        differing = producer_differences(found, self.producer) if found else []
        keys = f" (settings that differ: {', '.join(differing)})" if differing else ""
        raise ProducerMismatchError(
            f"{path} holds entries made by {found or 'an unrecorded producer'}, not by {self.producer}{keys}; "
            f"delete {self.path} (and {self.parts_dir}) or write to another file",
            self.path,
        )

    def _parts(self) -> list[Path]:
        return sorted(self.parts_dir.glob("*.h5"))

    def _finished_names(self) -> set[str]:
        """Names in the target and the finished parts, each file opened once; refuses another producer's."""
        names: set[str] = set()
        for path in ([self.path] if self.path.exists() else []) + self._parts():
            with open_h5(path) as f, _reading(path):
                entries = _entries(f)
                if entries:
                    self._refuse_other_producer(path, f.attrs.get(PRODUCER_ATTR, ""))
                if entries and self.producer and path == self.path:
                    self._refuse_foreign_entries(entries, str(f.attrs.get(ENTRIES_ATTR, "")))
            names.update(entries)
        return names

    def _refuse_foreign_entries(self, entries: list[str], recorded: str) -> None:
        """The target must hold the entries its writer recorded, no more and no fewer."""
        if recorded != entries_digest(entries):
            raise ProducerMismatchError(
                f"{self.path} holds {len(entries)} entries, not the set {self.producer} recorded writing (another tool "
                f"added or removed some, or an older supergf wrote it); delete {self.path} (and {self.parts_dir}) "
                "or write to another file",
                self.path,
            )

    def add(self, name: str, datasets: dict[str, np.ndarray]) -> None:
        if name in self.done:
            return
        bad = [key for key, value in datasets.items() if _nonfinite(value)]
        if bad:
            raise ArtifactError(f"{self.path}: {name}/{bad[0]} holds NaN or inf; not written")
        self._buffer.append((name, datasets))
        self.done.add(name)
        due = time.monotonic() - self._last_flush > self.flush_seconds
        if len(self._buffer) >= self.flush_every or due:
            self.flush()

    def flush(self) -> None:
        """Write the buffered entries as one finished part file."""
        if not self._buffer:
            return
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        index = len(self._parts())
        final = self.parts_dir / f"{index:06d}.h5"
        tmp = final.with_suffix(".tmp")
        with _writing(self.path, tmp):
            with h5py.File(tmp, "w") as f:
                if self.producer:
                    f.attrs[PRODUCER_ATTR] = self.producer
                _write_groups(f, self._buffer)
            _atomic_replace(tmp, final)
        self._buffer.clear()
        self._last_flush = time.monotonic()

    def close(self) -> Path:
        """Flush, merge every part into the target atomically, and release the lock."""
        try:
            return self._merge()
        finally:
            self.release()

    def _merge(self) -> Path:
        self.flush()
        parts = self._parts()
        if not parts:  # nothing new: an existing file stays as it is, and no empty file is made
            return self.path
        tmp = self.path.with_name(self.path.name + ".tmp")
        with _writing(self.path, tmp):
            if self.path.exists():
                shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "a") as out:
                for part in parts:
                    with h5py.File(part, "r") as src:
                        for name in _entries(src):
                            if name not in out:
                                parent = os.path.dirname(name)
                                if parent:
                                    out.require_group(parent)
                                src.copy(src[name], out, name=name)
                stamp(out, self.producer)
            _atomic_replace(tmp, self.path)
        shutil.rmtree(self.parts_dir, ignore_errors=True)
        return self.path

    def __enter__(self) -> H5Writer:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        # On an exception the finished parts stay for a resume; the target is only merged on success
        # of the caller's loop or on KeyboardInterrupt, where keeping the work done is what users want.
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
            return
        try:
            self.flush()
        finally:
            self.release()

    def release(self) -> None:
        """Give up the output without merging: the finished parts stay for a resume."""
        self._lock.release()
