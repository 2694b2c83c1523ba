"""``fgslam info DATASET``: what a dataset holds."""

from __future__ import annotations

import argparse

from fgslam.tools.dataset import load_dataset
from fgslam.tools.summary import dataset_summary


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="summarise a dataset (duration, speakers, rounds, files)",
                       description="Load DATASET (its tables and files, and the audio file's header), then print "
                                   "its duration, speakers, emission rounds and which optional files exist. "
                                   "'fgslam validate' also decodes every audio sample.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (holding dataset.toml)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print(dataset_summary(load_dataset(args.dataset)))
    return 0
