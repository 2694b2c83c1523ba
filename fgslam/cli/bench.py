"""``fgslam bench``: run the benchmarks of ``experiments/bench`` and print their tables."""

from __future__ import annotations

import argparse
import logging
import runpy
import sys
from pathlib import Path

import fgslam
from fgslam.errors import FgslamError

#: benchmark scripts, in the order they run
BENCHMARKS = ("frontend", "backend", "pf", "util", "online")


def bench_dir() -> Path:
    """The checkout's ``experiments/bench`` folder (benchmarks are not installed with the package)."""
    return Path(fgslam.__file__).resolve().parents[1] / "experiments" / "bench"


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run the frontend, backend, particle-filter, UTIL and online benchmarks",
                       description="Run the benchmark scripts of experiments/bench/ one after the other; each "
                                   "prints its table. Needs a source checkout (editable install or run from "
                                   "the repository).")
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    p.add_argument("--quick", action="store_true", help="a small subset of each benchmark (about two minutes)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    folder = bench_dir()
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise FgslamError(f"benchmark '{unknown[0]}' unknown, expected some of {', '.join(BENCHMARKS)}")
    for name in names:
        script = folder / f"{name}.py"
        if not script.is_file():
            raise FgslamError(f"{script}: not found; fgslam bench needs the source checkout's experiments/bench/")
        print(f"\n=== {name} ===", flush=True)
        argv, root = sys.argv, logging.getLogger()
        level = root.level
        sys.argv = [str(script)] + (["--quick"] if args.quick else [])
        if not getattr(args, "verbose", 0):
            # the tables alone, as each script prints them when run by itself (its basicConfig cannot lower
            # the level the fgslam command set); -v keeps the progress messages
            root.setLevel(max(level, logging.WARNING))
        try:
            runpy.run_path(str(script), run_name="__main__")
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise FgslamError(f"benchmark {name} exited with {exc.code}") from None
        finally:
            sys.argv = argv
            root.setLevel(level)
    return 0
