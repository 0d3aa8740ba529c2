"""Starting the service: the localizers of a run, the app over them, uvicorn on one address.
uvicorn stops it on SIGINT or SIGTERM: it stops accepting, lets the requests in flight finish
(at most the request timeout), then the workers end."""

from __future__ import annotations

import ipaddress
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from supergf.errors import SupergfError
from supergf.serve.app import ServeSettings, create_app

log = logging.getLogger(__name__)

LOCAL_NAMES = {"localhost"}
CONNECTIONS_PER_SLOT = 2  # open connections allowed per running-or-queued request, beyond which uvicorn answers 503


def build_app(run_dir: str | os.PathLike, *, workers: int = 1, settings: ServeSettings | None = None,
              overrides: Mapping[str, Any] = ()):
    """The service over `workers` localizers of the run in `run_dir` (`Localizer.from_run`, one
    each: a worker's memory is one map, its features and its index)."""
    from supergf.pipeline.localizer import Localizer

    if workers < 1:
        raise SupergfError(f"--workers must be at least 1, got {workers}; give --workers 1 or more")
    localizers = [Localizer.from_run(run_dir, overrides) for _ in range(workers)]
    return create_app(localizers, settings, run_name=Path(run_dir).resolve().name)


def serve(run_dir: str | os.PathLike, *, host: str = "127.0.0.1", port: int = 8000, workers: int = 1,
          settings: ServeSettings | None = None, overrides: Mapping[str, Any] = ()) -> None:
    """Serve the run in `run_dir` on host:port until SIGINT or SIGTERM."""
    import uvicorn

    settings = settings or ServeSettings()
    warning = exposure_warning(host, settings.token)
    if warning:
        log.warning(warning)
    app = build_app(run_dir, workers=workers, settings=settings, overrides=overrides)
    capacity = workers + settings.queue_size
    config = uvicorn.Config(app, host=host, port=port, log_level="info", access_log=False,
                            limit_concurrency=CONNECTIONS_PER_SLOT * capacity + 8,
                            timeout_graceful_shutdown=int(settings.timeout_s) + 5)
    uvicorn.Server(config).run()


def exposure_warning(host: str, token: str | None) -> str | None:
    """A warning when the service listens beyond this machine without a token."""
    if token or is_local(host):
        return None
    return (f"listening on {host} without a token: anyone who reaches this machine can send photos and read the map; "
            "pass --token T (clients send 'Authorization: Bearer T') or listen on 127.0.0.1")


def is_local(host: str) -> bool:
    if host in LOCAL_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
