"""``fgslam detect DATASET [--out FILE]``: per-round arrival times from the recording (audio frontend)."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from fgslam.cli import out_path
from fgslam.errors import FgslamError
from fgslam.runner import load_run_config
from fgslam.tools.dataset import ARRIVALS, input_files, load_dataset, save_arrivals
from frontend.pipeline import FrontendConfig, detect

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("detect", help="detect per-round chirp arrival times in a dataset's recording",
                       description="Run the audio frontend on DATASET's recording: matched filter per speaker, "
                                   "first-path picking against echoes, sub-sample timing and round association. "
                                   "Writes arrivals.csv (round, speaker, t_s, snr_db, quality, first_rel_db) "
                                   "atomically. An existing output file is kept unless --force is given.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (holding dataset.toml and the audio)")
    p.add_argument("--out", metavar="FILE", type=out_path, default=None,
                   help=f"output CSV (default: DATASET/{ARRIVALS}, which the dataset then uses)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="run configuration TOML (as for fgslam run; its [frontend] section applies)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.dataset) / ARRIVALS
    if out.is_dir():
        raise FgslamError(f"{out}: is a folder, expected a CSV file name")
    if out.exists() and not args.force:
        raise FgslamError(f"{out}: exists, expected a new file (use --force to overwrite)")
    # a run configuration (every section checked as fgslam run checks it); detect uses its [frontend]
    cfg = load_run_config(args.config)["frontend"] if args.config else FrontendConfig()
    ds = load_dataset(args.dataset)
    if out.resolve() in input_files(ds):
        raise FgslamError(f"{out}: is one of the dataset's own input files, expected a new file for the arrivals")
    # before the detection, without creating anything: the nearest existing folder must take the file
    parent = next(p for p in [out.parent, *out.parent.parents] if p.exists())
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise FgslamError(f"{parent}: not a writable folder, expected a place for {out}")
    arrivals = detect(ds, cfg, progress=not args.no_progress)
    save_arrivals(arrivals, ds.speaker_ids, out)
    log.info("%s: %d arrivals written", out, len(arrivals))
    return 0
