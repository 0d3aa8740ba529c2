#!/usr/bin/env python3
"""Writes the result tables of README.md and docs/*.md from the eval JSON in docs/results/
(supergf.eval.tables); with --check, lists the stale ones and exits 1 instead."""

from __future__ import annotations

import argparse
import sys

from supergf.eval.tables import stale_tables, write_tables


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table is stale")
    args = parser.parse_args()
    if args.check:
        stale = stale_tables()
        print("\n".join(stale) or "every table matches its JSON")
        return 1 if stale else 0
    for path in write_tables():
        print(f"rewrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
