"""The workers of the service: each holds its own `Localizer`, and a bounded number of requests
may wait for one; past that a request is refused at once instead of queueing without end."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


class LocalizerPool:
    """`len(localizers)` worker threads, each running one request at a time on a localizer of its
    own; at most `queue_size` more requests wait. `submit` returns None when that is full."""

    def __init__(self, localizers: Sequence[Any], queue_size: int) -> None:
        if not localizers:
            raise ValueError("a pool needs at least one localizer")
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for localizer in localizers:
            self._free.put(localizer)
        self.workers = len(localizers)
        self.capacity = self.workers + queue_size
        self._executor = ThreadPoolExecutor(self.workers, thread_name_prefix="localizer")
        self._lock = threading.Lock()
        self._admitted = 0

    @property
    def admitted(self) -> int:
        """Requests running or waiting."""
        return self._admitted

    def submit(self, job: Callable[[Any], Any]) -> Future | None:
        """Run `job(localizer)` on the next free worker, or None when `capacity` requests are
        already running or waiting."""
        with self._lock:
            if self._admitted >= self.capacity:
                return None
            self._admitted += 1
        future = self._executor.submit(self._run, job)
        future.add_done_callback(self._release)
        return future

    def _run(self, job: Callable[[Any], Any]) -> Any:
        localizer = self._free.get()
        try:
            return job(localizer)
        finally:
            self._free.put(localizer)

    def _release(self, _future: Future) -> None:
        with self._lock:
            self._admitted -= 1

    def close(self) -> None:
        """Finish the running and waiting requests, then stop the threads."""
        self._executor.shutdown(wait=True)
