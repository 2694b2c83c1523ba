"""``fgslam validate DATASET``: exit 0 when the dataset follows the format, else one line and exit 2."""

from __future__ import annotations

import argparse
import logging

from fgslam.errors import AudioError
from fgslam.tools.dataset import check_finite, load_dataset
from frontend.stream import check_chirps

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("validate", help="check a dataset against the format (exit 0, or one-line error and exit 2)",
                       description="Check every file of DATASET against the dataset format, version 1. "
                                   "Exit 0 when valid; otherwise print one line naming the file, line or key "
                                   "and what was expected, and exit 2.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (holding dataset.toml)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    ds = load_dataset(args.dataset)
    if ds.audio is not None:
        decoded = 0
        for block in ds.audio.blocks(1 << 16):  # a corrupt stream fails here
            check_finite(block, decoded, ds.audio.fs_hz, ds.audio.file)
            decoded += len(block)
        if decoded < ds.audio.frames:
            raise AudioError(f"{ds.audio.file}: decodes to {decoded} of the {ds.audio.frames} samples its "
                             "header announces (truncated file?)")
        if ds.emission is not None and ds.arrivals is None:  # (with arrivals.csv the frontend does not run)
            check_chirps(ds, ds.audio.fs_hz)  # what the frontend needs of the chirps and the schedule
    print(f"{args.dataset}: valid fgslam dataset (version 1, {ds.dimension}D, {len(ds.speakers)} speakers)")
    return 0
