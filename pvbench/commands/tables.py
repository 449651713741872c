"""``pvbench tables``: paper-style tables and figures from ``pvbench evaluate``'s results.

Several results files are tabled as one (``--results A.csv B.csv.gz``), so the parts
of a benchmark evaluated on other days or machines make one set of tables.
Each protocol is tabled beside the reported numbers of the reference dataset
its rows name (see :func:`pvbench.benchmark.tables.write_tables`).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", type=Path, nargs="+", metavar="CSV",
                        help="results CSV (default: $PVBENCH_WORKSPACE/results/results.csv); several (.csv or "
                             ".csv.gz, e.g. the parts of a benchmark run apart) are tabled as one, a row held by "
                             "two files kept once where both measured the same and refused where not")
    parser.add_argument("--out", type=Path, help="output folder (default: the results file's folder; required "
                                                 "for several files)")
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
