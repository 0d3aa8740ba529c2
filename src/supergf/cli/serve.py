"""supergf serve: the visual positioning service over a finished run (docs/serve.md)."""

from __future__ import annotations

import argparse
import logging

from supergf.cli.settings import add_setting_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, help="a finished `supergf pipeline` (or stage) run folder: its map, "
                                                     "features, index and settings (run.json)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument("--workers", type=int, default=1,
                        help="photos localized at once, each worker with its own copy of the map (default 1)")
    parser.add_argument("--token", help="require 'Authorization: Bearer TOKEN' on every route but /health")
    parser.add_argument("--queue", type=int, default=8, help="requests that may wait for a worker; past it 503 (default 8)")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds a request may take, waiting included (default 30)")
    parser.add_argument("--max-upload-mb", type=float, default=20.0, help="largest photo accepted, MiB (default 20)")
    add_setting_flags(parser, "--top-k", "--min-inliers", "--min-confidence")


def run(args: argparse.Namespace) -> int:
    from supergf.cli.settings import setting_overrides
    from supergf.serve.app import ServeSettings
    from supergf.serve.server import serve

    logging.basicConfig(level=logging.INFO, format="supergf serve: %(message)s")
    settings = ServeSettings(max_upload_bytes=int(args.max_upload_mb * 1024 * 1024), queue_size=args.queue,
                             timeout_s=args.timeout, token=args.token)
    serve(args.run, host=args.host, port=args.port, workers=args.workers, settings=settings,
          overrides=setting_overrides(args))
    return 0
