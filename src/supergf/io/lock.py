"""One writer per output: a second run writing the same file or folder is refused, not interleaved.

The lock is an exclusive `flock` on `<output>.lock`, a file that records the owner's pid for the
message. The kernel releases the lock when its owner dies, however it dies, so the lock file a
killed run leaves behind is simply taken over by the next run; nothing has to judge whether a
recorded pid is still alive (pids are reused).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from supergf.errors import SupergfError


class OutputLockError(SupergfError, RuntimeError):
    pass


class OutputBusyError(OutputLockError):
    """The output is locked by a writer that is alive (not: its folder cannot be written)."""


class OutputLock:
    """An exclusive flock on `<target>.lock`, the file holding the owner's pid; also a context manager."""

    def __init__(self, target: str | os.PathLike):
        self.target = Path(target)
        self.path = self.target.with_name(self.target.name + ".lock")
        self.file = None

    def acquire(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            while self.file is None:
                self.file = self._try_once()
        except OSError as err:
            raise OutputLockError(
                f"{self.target}: cannot write here ({err.strerror}: {err.filename}); give a writable output path"
            ) from err

    def _try_once(self):
        handle = open(self.path, "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "unknown"
            handle.close()
            raise OutputBusyError(
                f"{self.target} is being written by another run (pid {owner}, lock {self.path}); "
                "wait for it to finish, or write to another file"
            ) from None
        try:
            same = os.fstat(handle.fileno()).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the previous owner removed the file between our open and our lock: start over
            handle.close()
            return None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return handle

    def release(self) -> None:
        if self.file is not None:
            self.path.unlink(missing_ok=True)  # while still locked, so it is never another owner's file
            self.file.close()
            self.file = None

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
