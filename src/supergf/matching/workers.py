"""Pairs matched in parallel: one single-threaded torch worker per core instead of one pair at a time
on torch's intra-op threads.

The networks' operations on one pair are too small to keep two OpenMP threads busy, and OpenMP's
threads wait for each other at every operation, so a second job on the same cores slows them down
many times over. Workers that each run torch on one thread share nothing but the GIL, which torch
releases inside its kernels.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


@contextmanager
def pair_workers(workers: int | None = None) -> Iterator[Callable[[Callable[[T], R], Iterable[T]], Iterator[R]]]:
    """An ordered `map` over `workers` threads (default: torch's thread count), torch on one thread
    each while it is open; torch's thread count is restored on exit."""
    threads = torch.get_num_threads()
    workers = workers or threads
    if workers <= 1:
        yield map
        return
    torch.set_num_threads(1)
    executor = ThreadPoolExecutor(workers, thread_name_prefix="supergf-match")
    try:
        yield executor.map
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
        torch.set_num_threads(threads)
