"""``fgslam sweep SWEEP.toml``: a grid of simulations x backends x seeds on Dask distributed."""

from __future__ import annotations

import argparse
import logging

from fgslam.cli import out_path
from fgslam.sweep import aggregate, load_sweep, run_sweep
from fgslam.tools.atomic import check_results_dir
from fgslam.tools.layout import new_run_dir, point_latest
from fgslam.tools.report import write_sweep

log = logging.getLogger(__name__)


def _workers(text: str) -> int:
    """``--workers``: a positive integer (0 workers would wait for ever)."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive number of workers")
    return n


def _file_format() -> str:
    """The sweep file's format, from :mod:`fgslam.sweep`'s docstring (one source for both)."""
    import fgslam.sweep

    doc = fgslam.sweep.__doc__ or ""
    start = doc.find("A sweep file is TOML")
    end = doc.find("One Dask task")
    return doc[start:end].rstrip().replace("TOML::", "TOML:") if start >= 0 and end > start else ""


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="Monte-Carlo sweep of simulation parameters on a Dask cluster",
                       description="Run the grid of simulation parameters x backends x seeds in SWEEP.toml on "
                                   "Dask distributed (a local cluster on loopback by default), then write "
                                   "sweep.csv, summary.md and one plot per parameter. Failed runs are listed, "
                                   "and make the exit code 1.",
                       epilog=_file_format(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", metavar="SWEEP.toml", help="sweep description ([sweep], [base], [grid], [config])")
    p.add_argument("--out", metavar="DIR", type=out_path, default=None,
                   help="output folder (default: results/sweep/<date_time>/, with a 'latest' link)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="address of an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: start a "
                        "local cluster)")
    p.add_argument("--workers", type=_workers, default=2, help="workers of the local cluster (default: 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = load_sweep(args.sweep)
    if args.out is not None:
        check_results_dir(args.out)
    rows = run_sweep(spec, scheduler=args.scheduler, n_workers=args.workers, progress=not args.no_progress)
    out = args.out or new_run_dir("sweep")
    written = write_sweep(rows, aggregate(rows, spec), spec.grid, spec.backends, out)
    if args.out is None:
        point_latest(out)  # only once the summary is complete
    print(written[1].read_text())
    failed = sum(1 for r in rows if r["error"])
    print(f"{len(rows)} runs, {failed} failed; results in {out}")
    if failed:  # (as compare: the failures are rows of the results, and the exit code says so)
        log.error("%d of %d runs failed (their errors are in the results)", failed, len(rows))
        return 1
    return 0
