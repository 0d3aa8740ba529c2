"""Helpers of the service tests: a small town run, and the real server on a free port of
127.0.0.1 in a thread (uvicorn) or as the `supergf serve` command."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from supergf.data.synthetic import render_town
from supergf.pipeline.config import RunConfig
from supergf.pipeline.steps import run_pipeline

HOST = "127.0.0.1"
CONFIG = RunConfig.of(frontend="sift", matcher="nn-ratio", global_preset="supergf-sparse-sift", top_k=5)
START_S = 90.0  # the longest a server may take to answer /health


def town_run(root: Path) -> tuple[Path, Path]:
    """A rendered tiny town and a finished run over it (SIFT, nn-ratio, supergf-sparse-sift): no
    weights from ../shared."""
    town = render_town("town-tiny", root / "town", seed=0)
    out = root / "run"
    run_pipeline(db_dir=town / "images", db_poses_path=town / "db_poses.txt", cameras_path=town / "db_with_intrinsics.txt",
                 queries_dir=town / "images" / "query_day", out_dir=out, config=CONFIG)
    return town, out


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def wait_healthy(url: str, deadline_s: float = START_S, alive=lambda: True) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and alive():
        try:
            if httpx.get(f"{url}/health", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{url} did not answer /health within {deadline_s:g} s")


class ThreadServer:
    """uvicorn serving `app` on 127.0.0.1 in a thread, as a context manager giving the base URL."""

    def __init__(self, app, limit_concurrency: int | None = None) -> None:
        import uvicorn

        self.port = free_port()
        config = uvicorn.Config(app, host=HOST, port=self.port, log_level="warning", limit_concurrency=limit_concurrency)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        url = f"http://{HOST}:{self.port}"
        wait_healthy(url, 30.0, self.thread.is_alive)
        return url

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


def start_cli(run_dir: Path, port: int, *args: str) -> subprocess.Popen:
    """`supergf serve --run run_dir --port port ...` as a subprocess, its output to a pipe."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.Popen([sys.executable, "-m", "supergf", "serve", "--run", str(run_dir), "--host", HOST,
                             "--port", str(port), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
