"""``fgslam detect DATASET [--out FILE]``: per-round arrival times from the recording (audio frontend)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fgslam.config import load_sections, read_toml
from fgslam.errors import FgslamError
from fgslam.tools.dataset import ARRIVALS, load_dataset, save_arrivals
from frontend.pipeline import FrontendConfig, detect

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("detect", help="detect per-round chirp arrival times in a dataset's recording",
                       description="Run the audio frontend on DATASET's recording: matched filter per speaker, "
                                   "first-path picking against echoes, sub-sample timing and round association. "
                                   "Writes arrivals.csv (round, speaker, t_s, snr_db, quality, first_rel_db) "
                                   "atomically. An existing output file is kept unless --force is given.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (holding dataset.toml and the audio)")
    p.add_argument("--out", metavar="FILE", default=None,
                   help=f"output CSV (default: DATASET/{ARRIVALS}, which the dataset then uses)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML file with a [frontend] section overriding the defaults")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.dataset) / ARRIVALS
    if out.exists() and not args.force:
        raise FgslamError(f"{out}: exists, expected a new file (use --force to overwrite)")
    cfg = FrontendConfig()
    if args.config:
        doc = read_toml(args.config)
        cfg = load_sections({"frontend": doc["frontend"]} if "frontend" in doc else {},
                            {"frontend": FrontendConfig}, args.config)["frontend"]
    ds = load_dataset(args.dataset)
    arrivals = detect(ds, cfg, progress=not args.no_progress)
    save_arrivals(arrivals, ds.speaker_ids, out)
    log.info("%s: %d arrivals written", out, len(arrivals))
    return 0
