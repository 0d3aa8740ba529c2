"""supergf bench: run the speed benchmarks of a source checkout (benchmarks/*.py), each printing a table."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from supergf.errors import SupergfError

BENCHMARKS_DIR = Path(__file__).resolve().parents[3] / "benchmarks"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help="benchmarks to run (default: all), e.g. frontends aggregators")


def run(args: argparse.Namespace) -> int:
    available = sorted(p.stem for p in BENCHMARKS_DIR.glob("*.py"))
    if not available:
        raise SupergfError(f"no benchmarks in {BENCHMARKS_DIR}: they live in the source checkout (git clone), "
                           "not in an installed wheel")
    unknown = sorted(set(args.names) - set(available))
    if unknown:
        raise SupergfError(f"unknown benchmark(s) {unknown}; available: {available}")
    status = 0
    for name in args.names or available:
        print(f"== benchmarks/{name}.py", flush=True)
        status |= subprocess.run([sys.executable, str(BENCHMARKS_DIR / f"{name}.py")]).returncode
    return status
