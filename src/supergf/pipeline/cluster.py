"""`supergf pipeline --cluster`: the pipeline's extract, retrieve and match stages as Dask tasks.

Each of the extract and match stages is split by the `--shard` code (`supergf.io.shards`): one task
per shard runs the stage function itself on that shard (`extract_features(..., shard=...)`,
`match_features(..., shard=...)`), then one task per output joins the shard files
(`merge_shards`). Retrieval is one task. Mapping and localization run in this process, as in a
one-process run, on the merged files, so the outputs are those of a one-process run.

A shard file stays beside the merged one: it is what a rerun resumes, and a rerun keeps the shard
count N of the files it finds (otherwise N is SHARDS_PER_THREAD per worker thread of the cluster).

A worker lost mid-task (killed, out of memory, its machine gone) is the scheduler's to handle: it
runs the lost worker's tasks again elsewhere, up to `distributed.scheduler.allowed-failures` times
(3 by default). The rerun resumes its shard: a shard file is an `H5Writer` file whose finished
parts survive a kill, and its lock is a flock that the kernel releases when its owner dies. A task
that finds its output locked (a duplicate of a task the scheduler wrongly thought lost, or the lock
of a dead machine on NFS until its lease expires) waits up to LOCK_WAIT_S for it.

Only this module imports dask, and only when a cluster is used.
"""

from __future__ import annotations

import os
import re
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from supergf.errors import SupergfError
from supergf.io.lock import OutputBusyError
from supergf.io.shards import Shard, existing_shard_count, merge_shards
from supergf.pipeline.steps import Stages

SHARDS_PER_THREAD = 2  # enough for the shards' uneven sizes to even out, few enough for small files
CONNECT_TIMEOUT_S = 10.0
WORKERS_WAIT_S = 120.0  # for the first worker of a scheduler that has none yet
LOCK_WAIT_S = 180.0  # NFSv4 frees a dead machine's locks when its lease (90 s by default) expires
LOCK_POLL_S = 2.0


class ClusterError(SupergfError, RuntimeError):
    pass


@contextmanager
def cluster_stages(spec: str) -> Iterator[Stages]:
    """The `Stages` of a run on the Dask cluster `spec` while open: `local:N` starts a local cluster of
    N single-threaded worker processes (closed on exit), anything else is a scheduler's address
    (`tcp://host:8786`)."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError("--cluster needs Dask: pip install 'supergf[cluster]'") from None
    local = re.fullmatch(r"local(?::(.*))?", spec.strip())
    if local is not None:
        if not (local[1] or "").isdigit() or int(local[1]) < 1:
            raise ClusterError(f"--cluster {spec}: expected local:N, N >= 1 worker processes, e.g. --cluster local:4")
        with local_cluster(int(local[1])) as cluster, Client(cluster) as client:
            yield _stages(_Tasks(client))
        return
    with _connected(spec) as client:
        yield _stages(_Tasks(client))


@contextmanager
def local_cluster(workers: int):
    """A Dask LocalCluster of `workers` single-threaded worker processes while open. Dask's nanny
    writes its workers' environment (`distributed.nanny.pre-spawn-environ`: OpenMP and BLAS on
    one thread, a hash seed) into this process's own whenever it starts one; this process's is put
    back after the start and at the end, so that it and its later subprocesses keep their thread
    settings."""
    from distributed import LocalCluster

    environment = dict(os.environ)
    try:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            _restore(environment)
            yield cluster
    finally:
        _restore(environment)


def _restore(environment: dict[str, str]) -> None:
    os.environ.clear()
    os.environ.update(environment)


@contextmanager
def _connected(address: str):
    from distributed import Client

    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except ValueError as err:
        raise ClusterError(f"--cluster {address}: {err}; give a scheduler's address (tcp://host:8786) or local:N") from None
    except OSError:
        raise ClusterError(
            f"--cluster {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s; start one (`dask scheduler`, "
            f"then `dask worker {address}` on each machine) or use --cluster local:N"
        ) from None
    with client:
        try:
            client.wait_for_workers(1, timeout=WORKERS_WAIT_S)
        except TimeoutError:
            raise ClusterError(f"--cluster {address}: the scheduler has had no worker for {WORKERS_WAIT_S:g} s; "
                               f"start them with `dask worker {address}`") from None
        yield client


def _stages(tasks: _Tasks) -> Stages:
    return Stages(extract=tasks.extract, match=tasks.match, retrieve=tasks.retrieve)


class _Tasks:
    """The stages as tasks of one Dask client; each takes and returns what the function it stands
    for does. Paths are resolved here: a worker may run in another folder."""

    def __init__(self, client):
        self.client = client

    def extract(self, images_dir, out_path, settings=None, *, image_list=None, global_out=None, progress=False,
                **options):
        from supergf.features.extract import ExtractResult, extract_features

        out = _absolute(out_path)
        count = self._shard_count(out)
        results = self._run(f"extract {out.name}", progress, [
            (extract_features, (_absolute(images_dir), out, settings),
             dict(options, image_list=_absolute(image_list), global_out=_absolute(global_out), shard=Shard(k, count),
                  progress=False))
            for k in range(count)
        ])
        merges = [(merge_shards, (out, [r.path for r in results]), {})]
        if results[0].global_path is not None:
            merges.append((merge_shards, (_absolute(global_out), [r.global_path for r in results]), {}))
        self._run(f"merge {out.name}", progress, merges)
        return ExtractResult(
            path=Path(out_path),
            global_path=Path(global_out) if results[0].global_path is not None else None,
            extracted=sum(r.extracted for r in results),
            skipped=sum(r.skipped for r in results),
            failed={name: reason for r in results for name, reason in r.failed.items()},
        )

    def match(self, pairs_path, features_path, out_path, settings=None, *, features_db_path=None, progress=False,
              **options) -> Path:
        from supergf.matching.match import match_features

        out = _absolute(out_path)
        count = self._shard_count(out)
        shards = self._run(f"match {out.name}", progress, [
            (match_features, (_absolute(pairs_path), _absolute(features_path), out, settings),
             dict(options, features_db_path=_absolute(features_db_path), shard=Shard(k, count), progress=False))
            for k in range(count)
        ])
        self._run(f"merge {out.name}", progress, [(merge_shards, (out, shards), {})])
        return Path(out_path)

    def retrieve(self, query_path, db_path, out_path, *, query_list=None, db_list=None, **options) -> Path:
        from supergf.retrieval.retrieve import retrieve

        self._run(f"retrieve {Path(out_path).name}", False, [
            (retrieve, (_absolute(query_path), _absolute(db_path), _absolute(out_path)),
             dict(options, query_list=_absolute(query_list), db_list=_absolute(db_list)))
        ])
        return Path(out_path)

    def _shard_count(self, out: Path) -> int:
        return existing_shard_count(out) or SHARDS_PER_THREAD * max(1, sum(self.client.nthreads().values()))

    def _run(self, what: str, progress: bool, calls: list[tuple[Callable, tuple, dict]]) -> list[Any]:
        """Each `(function, args, kwargs)` as one task (`_on_worker`); their results, in order. The
        first error raised by a task is raised here, and the tasks not yet done are cancelled."""
        from distributed import as_completed
        from distributed.scheduler import KilledWorker
        from tqdm import tqdm

        label = what.replace(" ", "-")
        futures = [self.client.submit(_on_worker, function, *args, key=f"{label}-{k}-of-{len(calls)}-{uuid.uuid4().hex[:8]}",
                                      pure=False, **kwargs)
                   for k, (function, args, kwargs) in enumerate(calls)]
        try:
            for future in tqdm(as_completed(futures), total=len(futures), desc=what, disable=not progress):
                future.result()
        except BaseException as err:
            self.client.cancel([f for f in futures if not f.done()])
            if not isinstance(err, KilledWorker):
                raise
            last = getattr(err.last_worker, "address", err.last_worker)
            raise ClusterError(
                f"{what}: the workers running task {err.task} died {err.allowed_failures + 1} times (the last: {last}); "
                "see their logs (out of memory?), or raise distributed.scheduler.allowed-failures"
            ) from None
        return [future.result() for future in futures]


def _on_worker(function: Callable, *args, **kwargs):
    """`function(*args, **kwargs)` on a worker, torch on one thread (the worker runs one task per
    thread), by `waiting_for_output`."""
    import torch

    torch.set_num_threads(1)
    return waiting_for_output(function, *args, **kwargs)


def waiting_for_output(function: Callable, *args, **kwargs):
    """`function(*args, **kwargs)`, called again every LOCK_POLL_S while its output is locked by
    another live writer, for up to LOCK_WAIT_S."""
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            return function(*args, **kwargs)
        except OutputBusyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(LOCK_POLL_S)


def _absolute(path: str | os.PathLike | None) -> Path | None:
    return None if path is None else Path(path).resolve()
