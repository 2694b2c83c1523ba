"""Results layout: ``results/<dataset>/<YYYY-mm-dd_HH-MM-SS>/`` with a ``latest`` link."""

from __future__ import annotations

import datetime as _dt
import logging
import os
from pathlib import Path

DEFAULT_RESULTS = Path("results")
LATEST = "latest"


def new_run_dir(dataset_name: str, results_root: str | Path = DEFAULT_RESULTS,
                now: _dt.datetime | None = None) -> Path:
    """Create and return a fresh, time-stamped run folder for ``dataset_name``.

    Two runs in the same second get ``_2``, ``_3``... suffixes rather than sharing a folder.
    """
    stamp = (now or _dt.datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
    parent = Path(results_root) / dataset_name
    parent.mkdir(parents=True, exist_ok=True)
    run, n = parent / stamp, 1
    while True:
        try:
            run.mkdir()
            return run
        except FileExistsError:
            n += 1
            run = parent / f"{stamp}_{n}"


def point_latest(run_dir: str | Path) -> Path:
    """Point ``<run_dir>/../latest`` at ``run_dir`` (atomically: a new link renamed over the old one)."""
    run_dir = Path(run_dir)
    link = run_dir.parent / LATEST
    tmp = run_dir.parent / f".{LATEST}.{os.getpid()}.tmp"
    if link.exists() and not link.is_symlink():  # (not ours to replace: the results are written, say so only)
        logging.getLogger(__name__).warning("%s: exists and is not a link, left as it is (results in %s)", link,
                                            run_dir)
        return link
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(run_dir.name, target_is_directory=True)
    try:
        os.replace(tmp, link)
    except OSError:
        tmp.unlink()
        raise
    return link


def unique_name(name: str, taken) -> str:
    """``name``, or ``name_2``, ``name_3``, ... the first not in ``taken``: two datasets of one name get a results
    folder (and a report section) each."""
    out, n = name, 1
    while out in taken:
        n += 1
        out = f"{name}_{n}"
    return out
