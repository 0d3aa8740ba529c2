"""supergf bench: run the speed benchmarks of a source checkout (its benchmarks/*.py), each printing a table."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from supergf.errors import SupergfError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help="benchmarks to run (default: all), e.g. frontends aggregators")
    parser.add_argument("--dir", type=Path, default=Path("benchmarks"),
                        help="the benchmarks folder of a source checkout (default: ./benchmarks)")


def run(args: argparse.Namespace) -> int:
    available = sorted(p.stem for p in args.dir.glob("*.py"))
    if not available:
        raise SupergfError(f"no benchmarks in {args.dir}: they live in a source checkout (git clone); run from its "
                           "root or give --dir CHECKOUT/benchmarks")
    unknown = sorted(set(args.names) - set(available))
    if unknown:
        raise SupergfError(f"unknown benchmark(s) {unknown}; available: {available}")
    status = 0
    for name in args.names or available:
        print(f"== benchmarks/{name}.py", flush=True)
        status |= subprocess.run([sys.executable, str(args.dir / f"{name}.py")]).returncode
    return status
