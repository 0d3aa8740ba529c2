"""`supergf pipeline --cluster`: the stages as Dask tasks on a local cluster of 2 worker processes,
one worker killed with SIGKILL in the middle of a match shard; the run still finishes, and its
files equal a one-process run's entry by entry. Bad cluster specs are one-line errors."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import pytest
from distributed import Client

from _serving import CONFIG
from supergf.cli.main import main
from supergf.io.lock import OutputLock
from supergf.io.text import read_poses
from supergf.pipeline import cluster
from supergf.pipeline.steps import run_pipeline
from test_shards import contents

HDF5_FILES = ["features-db.h5", "global-db.h5", "features-query.h5", "global-query.h5", "matches-db.h5",
              "matches-query.h5"]
TEXT_FILES = ["pairs-db.txt", "pairs-query.txt", "poses.txt"]
SLOW_PAIR_S = 0.1  # a match shard of ~40 pairs then outlasts its first checkpoint (2 s) by seconds
RUN_TIMEOUT_S = 400


def slow_matching(seconds: float) -> int:
    """On a worker: every pair matched `seconds` later (the same matches); 0 restores the matcher.
    Returns the worker's pid."""
    import supergf.matching.match as match
    from supergf.matching.nn import nn_match

    def slow(*args, **kwargs):
        time.sleep(seconds)
        return nn_match(*args, **kwargs)

    match.nn_match = slow if seconds else nn_match
    return os.getpid()


def first_match_checkpoint(out, running: threading.Thread):
    """The first finished part of a database match shard (`.parts/NNNNNN.h5`), once it exists."""
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while running.is_alive() and time.monotonic() < deadline:
        parts = sorted(out.glob("matches-db.shard-*-of-*.h5.parts/*.h5"))
        if parts:
            return parts[0]
        time.sleep(0.02)
    raise AssertionError("no match shard wrote a checkpoint before the run ended")


def test_a_worker_killed_mid_match_is_retried_and_the_run_equals_a_one_process_run(served_town, tmp_path):
    town, single = served_town
    out = tmp_path / "run"
    outcome: dict = {}

    def cluster_run(address: str) -> None:
        try:
            with cluster.cluster_stages(address) as stages:
                outcome["poses"] = run_pipeline(
                    db_dir=town / "images", db_poses_path=town / "db_poses.txt", cameras_path=town / "db_with_intrinsics.txt",
                    queries_dir=town / "images" / "query_day", out_dir=out, config=CONFIG, stages=stages)
        except BaseException as err:  # noqa: BLE001 (reported by the test's thread)
            outcome["error"] = err

    environment = dict(os.environ)
    with cluster.local_cluster(2) as local, Client(local) as client:
        workers = set(client.run(slow_matching, SLOW_PAIR_S).values())
        running = threading.Thread(target=cluster_run, args=(local.scheduler_address,))
        running.start()
        part = first_match_checkpoint(out, running)
        shard = part.parent.with_name(part.parent.name.removesuffix(".parts"))
        lock = shard.with_name(shard.name + ".lock")
        pid = int(lock.read_text())
        assert pid in workers  # the shard runs in a worker process
        os.kill(pid, signal.SIGKILL)
        assert lock.exists()  # killed holding its lock (a finished writer removes it)
        client.run(slow_matching, 0, on_error="ignore")  # the other worker at full speed again
        running.join(RUN_TIMEOUT_S)
    assert not running.is_alive(), "the cluster run did not finish"
    assert dict(os.environ) == environment  # this process's, and its later subprocesses', thread settings
    assert "error" not in outcome, outcome.get("error")
    assert not list(out.glob("*.parts")) and shard.exists()
    for name in HDF5_FILES:
        assert contents(out / name) == contents(single / name), name
    for name in TEXT_FILES:
        assert (out / name).read_text() == (single / name).read_text(), name
    assert read_poses(outcome["poses"])


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.parametrize("spec, fragment", [
    ("tcp://127.0.0.1:{port}", "no Dask scheduler answered within 1 s"),
    ("nonsense", "give a scheduler's address"),
    ("local:0", "expected local:N"),
    ("local:two", "expected local:N"),
])
def test_a_bad_cluster_is_a_one_line_error_naming_the_flag(tmp_path, capsys, monkeypatch, spec, fragment):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    spec = spec.format(port=free_port())
    status = main(["pipeline", "--db", str(tmp_path / "db"), "--db-poses", str(tmp_path / "poses.txt"),
                   "--queries", str(tmp_path / "queries"), "--out", str(tmp_path / "out"), "--cluster", spec])
    err = capsys.readouterr().err.strip()
    assert status == 2 and len(err.splitlines()) == 1, err
    assert f"--cluster {spec}:" in err and fragment in err
    assert not (tmp_path / "out").exists()


def test_a_task_waits_for_an_output_another_live_task_holds(tmp_path, monkeypatch):
    """A duplicate of a task the scheduler thought lost finds its shard locked: it waits, then resumes."""
    monkeypatch.setattr(cluster, "LOCK_POLL_S", 0.05)
    target = tmp_path / "m.h5"
    holder = OutputLock(target)
    holder.acquire()
    releasing = threading.Timer(0.5, holder.release)
    releasing.start()
    start = time.monotonic()

    def write() -> str:
        with OutputLock(target):
            return "written"

    assert cluster.waiting_for_output(write) == "written"
    assert time.monotonic() - start >= 0.5
    releasing.join()
