"""Thin command line: each module turns arguments into one library call."""

import argparse
from pathlib import Path


def out_path(text: str) -> Path:
    """argparse type of an output path: refuses an empty one (which would mean the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("'': expected a path (an empty one would write into the current folder)")
    return Path(text)
