"""``fgslam compare DATASET... --out DIR``: every backend on every dataset, one report."""

from __future__ import annotations

import argparse
import logging

from fgslam.cli import out_path
from fgslam.compare import compare

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="run several backends on datasets and write one HTML + Markdown report",
                       description="Run the chosen backends on each DATASET and write a self-contained HTML "
                                   "report (figures embedded) and a Markdown summary into DIR. Each run's own "
                                   "results go to DIR/<dataset>/<backend>/.")
    p.add_argument("datasets", nargs="+", metavar="DATASET", help="dataset folders")
    p.add_argument("--out", metavar="DIR", type=out_path, default=None,
                   help="report folder (default: results/compare/<date_time>/, with a 'latest' link)")
    p.add_argument("--backends", default="batch,isam2,pf",
                   help="comma-separated backends to run (default: batch,isam2,pf)")
    p.add_argument("--config", metavar="FILE", help="run configuration TOML ([frontend], [graph], [pf], ...)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    html_path, md_path = compare(args.datasets, [b.strip() for b in args.backends.split(",") if b.strip()],
                                 out_dir=args.out, config=args.config, progress=not args.no_progress)
    print(md_path.read_text())
    print(f"report: {html_path}")
    return 0
