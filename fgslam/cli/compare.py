"""``fgslam compare DATASET... --out DIR``: every backend on every dataset, one report."""

from __future__ import annotations

import argparse
import logging
import sys

from fgslam.cli import out_path
from fgslam.compare import compare

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="run several backends on datasets and write one HTML + Markdown report",
                       description="Run the chosen backends on each DATASET and write a self-contained HTML "
                                   "report (figures embedded) and a Markdown summary into DIR. Each run's own "
                                   "results go to DIR/<dataset>/<backend>/. A run that fails is a row of the "
                                   "report and the others go on; the exit code is then 1.")
    p.add_argument("datasets", nargs="+", metavar="DATASET", help="dataset folders")
    p.add_argument("--out", metavar="DIR", type=out_path, default=None,
                   help="report folder (default: results/compare/<date_time>/, with a 'latest' link)")
    p.add_argument("--backends", default="batch,isam2,pf",
                   help="comma-separated backends to run (default: batch,isam2,pf)")
    p.add_argument("--config", metavar="FILE", help="run configuration TOML ([frontend], [graph], [pf], ...)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    done = compare(args.datasets, [b.strip() for b in args.backends.split(",") if b.strip()],
                   out_dir=args.out, config=args.config, progress=not args.no_progress)
    print(done.md_path.read_text())
    print(f"report: {done.html_path}")
    if done.failed:
        print(f"fgslam compare: {len(done.failed)} of {done.runs} runs failed: {', '.join(done.failed)} "
              "(reasons in the report)", file=sys.stderr)
        return 1
    return 0
