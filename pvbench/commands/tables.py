"""``pvbench tables``: paper-style tables and figures from ``pvbench evaluate``'s results.

Each protocol is tabled beside the reported numbers of the reference dataset
its rows name (see :func:`pvbench.benchmark.tables.write_tables`).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", type=Path, help="results CSV (default: $PVBENCH_WORKSPACE/results/results.csv)")
    parser.add_argument("--out", type=Path, help="output folder (default: the results file's folder)")
    parser.add_argument("--quiet", action="store_true", help="do not print the main tables")
    parser.add_argument("--headline", type=Path, metavar="CSV",
                        help="also write the headline figures (headline.csv) to this file, e.g. docs/results.csv")


def run(args: argparse.Namespace) -> int:
    from pvbench.benchmark.tables import write_tables

    summary = write_tables(args.results, args.out)
    if args.headline is not None:
        from pvbench.benchmark.tables import HEADLINE_FILE
        from pvbench.dataset.atomic import atomic_write_bytes

        atomic_write_bytes(args.headline, (summary.out / HEADLINE_FILE).read_bytes())
        print(f"headline figures -> {args.headline}")
    if not args.quiet:
        print(summary.main_tables())
    print(summary.report())
    return 0
