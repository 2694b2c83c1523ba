"""Compare backends across datasets: run each, then write one report."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import NamedTuple

from fgslam.errors import FgslamError
from fgslam.runner import BACKENDS, load_run_config, run_dataset
from fgslam.tools.atomic import check_results_dir
from fgslam.tools.dataset import load_dataset
from fgslam.tools.layout import new_run_dir, point_latest, unique_name
from fgslam.tools.report import load_run, write_report

log = logging.getLogger(__name__)


class Comparison(NamedTuple):
    """What :func:`compare` wrote, and which runs failed."""

    html_path: Path
    md_path: Path
    runs: int  #: runs attempted
    failed: list[str]  #: the failed runs, "<backend> on <dataset folder>" (their reasons are in the report)


def compare(datasets: list[str | Path], backends: list[str], out_dir: str | Path | None = None,
            config: str | Path | None = None, progress: bool = True) -> Comparison:
    """Run every backend on every dataset into ``out_dir/<dataset>/<backend>/`` and write the report.

    A backend that fails on a dataset is shown as failed in the report, with its
    one-line reason; the other runs go on.
    """
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise FgslamError(f"--backends: '{','.join(unknown)}' unknown, expected some of {', '.join(BACKENDS)}")
    twice = sorted({b for b in backends if backends.count(b) > 1})
    if twice:
        raise FgslamError(f"--backends: {', '.join(twice)} given twice, expected each backend once")
    if out_dir is not None:
        check_results_dir(out_dir)
    load_run_config(config)  # refuse a bad configuration before any work
    loaded = [load_dataset(d) for d in datasets]
    latest = out_dir is None
    out_dir = Path(new_run_dir("compare") if out_dir is None else out_dir)
    records = []
    failed: list[str] = []
    folders: set[str] = set()
    for ds_dir, ds in zip(datasets, loaded):
        folder = unique_name(ds.name, folders)  # two datasets of one name must not share (and overwrite) a folder
        folders.add(folder)
        for backend in backends:
            run_dir = out_dir / folder / backend
            log.info("%s: %s", ds.name, backend)
            try:
                run_dataset(load_dataset(ds_dir), backend, run_dir, config=config, progress=progress)
                records.append(load_run(ds, backend, run_dir))
            except Exception as exc:  # noqa: BLE001 - a failed run is a row of the report, the others go on
                error = str(exc) if isinstance(exc, FgslamError) else \
                    f"internal error ({type(exc).__name__}: {' '.join(str(exc).split())}); please report it"
                if not isinstance(exc, FgslamError):
                    log.debug("%s on %s", backend, ds.name, exc_info=True)
                log.warning("%s on %s failed: %s", backend, ds.name, error)
                failed.append(f"{backend} on {folder}")  # (the folder: two datasets may share a name)
                records.append(load_run(ds, backend, run_dir, error=error))
    html_path, md_path = write_report(records, out_dir)
    if latest:
        point_latest(out_dir)  # only once the report is complete
    return Comparison(html_path, md_path, len(datasets) * len(backends), failed)
