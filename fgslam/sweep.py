"""Monte-Carlo sweeps on Dask distributed: simulation parameters x seeds x backends.

A sweep file is TOML::

    [sweep]
    backends = ["batch", "isam2"]    # backends run on every simulated dataset
    seeds = [1, 2, 3]                # simulator seeds per grid point

    [base]                           # scenario keys shared by every run (see fgslam simulate --help)
    duration_s = 20.0

    [grid]                           # scenario key -> values; the sweep is their product
    rt60_s = [0.15, 0.3, 0.5]
    snr_db = [5.0, 20.0]

    [config]                         # optional run configuration sections ([graph], [frontend], ...)

One Dask task simulates one (grid point, seed) into a scratch folder and runs
every backend on it, so nothing but the metrics travels between machines. A
task that fails is reported in the table with its error and does not stop the
sweep.
"""

from __future__ import annotations

import itertools
import logging
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.config import read_toml, section_from_dict
from fgslam.errors import ConfigError, FgslamError
from fgslam.sim.scenario import Scenario

log = logging.getLogger(__name__)

METRIC_KEYS = ("speaker_median_m", "speaker_max_m", "rmse_m", "rmse_aligned_m", "runtime_s")


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    backends: list[str]
    seeds: list[int]
    base: dict[str, Any]
    grid: dict[str, list[Any]]
    config: dict[str, Any] = field(default_factory=dict)

    def points(self) -> list[dict[str, Any]]:
        """Every grid point (scenario overrides), in a fixed order."""
        keys = list(self.grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.grid[k] for k in keys))]

    def tasks(self) -> list[dict[str, Any]]:
        """One task per (grid point, seed): the full scenario dictionary."""
        return [{**self.base, **point, "seed": seed} for point in self.points() for seed in self.seeds]


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file: every task's scenario must be valid before anything runs."""
    doc = read_toml(path)
    unknown = [k for k in doc if k not in ("sweep", "base", "grid", "config")]
    if unknown:
        raise ConfigError(f"{path}: unknown section [{unknown[0]}], expected [sweep], [base], [grid], [config]")
    sweep = doc.get("sweep", {})
    backends = sweep.get("backends", ["batch", "isam2", "pf"])
    seeds = sweep.get("seeds", [0])
    if not isinstance(backends, list) or not backends or not all(isinstance(b, str) for b in backends):
        raise ConfigError(f"{path}: [sweep] backends = {backends!r}, expected a list of backend names")
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                           for s in seeds):
        raise ConfigError(f"{path}: [sweep] seeds = {seeds!r}, expected a list of integers")
    grid = doc.get("grid", {})
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: [grid] {key} = {values!r}, expected a non-empty list of values")
    spec = SweepSpec(backends=backends, seeds=seeds, base=doc.get("base", {}), grid=grid,
                     config=doc.get("config", {}))
    for task in spec.tasks():
        section_from_dict(Scenario, task, f"{path}: scenario {_label(task, spec)}")
    from fgslam.runner import BACKENDS, load_run_config

    for b in backends:
        if b not in BACKENDS:
            raise ConfigError(f"{path}: [sweep] backend '{b}' unknown, expected one of {', '.join(BACKENDS)}")
    load_run_config(spec.config, where=f"{path}: [config]")
    return spec


def _label(task: dict, spec: SweepSpec) -> str:
    return ", ".join(f"{k}={task[k]}" for k in (*spec.grid, "seed"))


def run_task(task: dict[str, Any], backends: list[str], config: dict[str, Any]) -> list[dict[str, Any]]:
    """Simulate one scenario and run every backend on it; one row per backend (errors kept as rows)."""
    from fgslam.runner import run_dataset
    from fgslam.sim import simulate
    from fgslam.tools.report import headline, load_run
    from fgslam.tools.dataset import load_dataset

    rows = []
    with tempfile.TemporaryDirectory(prefix="fgslam-sweep-") as tmp:
        ds_dir = Path(tmp) / "dataset"
        try:
            simulate(section_from_dict(Scenario, task, "scenario"), ds_dir, progress=False)
        except FgslamError as exc:  # a grid point the simulator refuses: a row per backend, not a worker's traceback
            return [{**task, "backend": b, "error": " ".join(str(exc).split())[:300]} for b in backends]
        ds = load_dataset(ds_dir)
        for backend in backends:
            row: dict[str, Any] = {**task, "backend": backend, "error": ""}
            try:
                run_dir = Path(tmp) / backend
                run_dataset(ds_dir, backend, run_dir, config=config, progress=False)
                row.update(headline(load_run(ds, backend, run_dir)))
            except Exception as exc:  # noqa: BLE001 - a failed run is a result of the sweep, not its end
                row["error"] = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
                log.debug("%s", traceback.format_exc())
            rows.append(row)
    return rows


def run_sweep(spec: SweepSpec, scheduler: str | None = None, n_workers: int = 2,
              progress: bool = True) -> list[dict[str, Any]]:
    """Run every task on a Dask cluster: a local one on loopback, or the scheduler at ``scheduler``.

    Returns one row per (task, backend); tasks whose worker failed become rows
    with the error.
    """
    from distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    tasks = spec.tasks()
    # Dask's own INFO lines (workers starting, tasks failing with their tracebacks) are not the sweep's report:
    # the failures are rows of the results; -v shows them
    if not log.isEnabledFor(logging.DEBUG):
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.ERROR)
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, silence_logs=logging.WARNING)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler)
        except (ValueError, TypeError) as exc:  # (a malformed address; an unreachable one is an OSError)
            raise FgslamError(f"--scheduler {scheduler!r}: {' '.join(str(exc).split())}; expected a Dask "
                              "scheduler address such as tcp://HOST:8786") from None
    rows: list[dict[str, Any]] = []
    try:
        futures = {client.submit(run_task, t, spec.backends, spec.config, pure=False): i
                   for i, t in enumerate(tasks)}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="sweep", unit="task",
                        disable=not progress):
            i = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - the worker died or the task raised outside a backend
                msg = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
                log.warning("task %s failed: %s", _label(tasks[i], spec), msg)
                result = [{**tasks[i], "backend": b, "error": msg} for b in spec.backends]
            rows.extend({**r, "task": i} for r in result)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    rows.sort(key=lambda r: (r["task"], spec.backends.index(r["backend"])))
    return rows


def aggregate(rows: list[dict[str, Any]], spec: SweepSpec) -> list[dict[str, Any]]:
    """Per (grid point, backend): median, min and max over seeds of each metric, and the failure count."""
    out = []
    for point in spec.points():
        for backend in spec.backends:
            sel = [r for r in rows if r["backend"] == backend and all(r.get(k) == v for k, v in point.items())]
            good = [r for r in sel if not r["error"]]
            agg: dict[str, Any] = {**point, "backend": backend, "runs": len(sel), "failed": len(sel) - len(good)}
            for m in METRIC_KEYS:
                vals = np.array([r[m] for r in good if r.get(m) is not None], dtype=float)
                agg[m] = float(np.median(vals)) if len(vals) else None
                agg[m + "_min"] = float(vals.min()) if len(vals) else None
                agg[m + "_max"] = float(vals.max()) if len(vals) else None
            out.append(agg)
    return out
