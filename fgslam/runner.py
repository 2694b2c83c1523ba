"""One run: a dataset and a backend in, the results folder of the spec out.

This is what ``fgslam run`` calls, and what ``fgslam compare``, ``fgslam sweep``
and the benchmarks call for each run:

1. load and validate the dataset and the configuration;
2. run the frontend when the dataset has audio but no ``arrivals.csv``;
3. run the backend (round factor graph for arrivals, pairwise factors for ``tdoa.csv``);
4. write ``trajectory.tum``, ``speakers.csv``, ``metrics.json`` and ``config.toml``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fgslam.config import load_sections, read_toml, sections_to_toml
from fgslam.errors import ConfigError, DatasetError
from fgslam.estimate import Estimate
from fgslam.tools.atomic import output_dir
from fgslam.tools.dataset import ARRIVALS, Dataset, load_dataset, save_arrivals
from fgslam.tools.results import scoring_mask, write_results

log = logging.getLogger(__name__)


def config_sections() -> dict[str, type]:
    """Every section a run configuration may hold, with its dataclass (defaults in code)."""
    from fgslam.backend.pairwise import PairwiseConfig
    from fgslam.backend.solve import SECTIONS as GRAPH_SECTIONS
    from fgslam.online.session import OnlineConfig
    from fgslam.pf.slam import PfConfig
    from frontend.config import FrontendConfig

    return {"frontend": FrontendConfig, **GRAPH_SECTIONS, "pairwise": PairwiseConfig, "pf": PfConfig,
            "online": OnlineConfig}


#: the table of a written config.toml that records the run (backend, dataset); skipped when read back
RECORD_SECTION = "run"
#: what such a record holds: the run's backend and dataset (online runs add their speed and odometry source)
RECORD_KEYS = ("backend", "dataset", "speed", "odometry")


def load_run_config(config: dict | str | Path | None, where: str = "config") -> dict[str, Any]:
    """The typed sections of a run configuration: a TOML file, a parsed document, already typed
    sections (missing ones get their defaults), or None for defaults."""
    if isinstance(config, dict) and config and all(dataclasses.is_dataclass(v) for v in config.values()):
        return {name: config.get(name) or cls() for name, cls in config_sections().items()}
    if isinstance(config, (str, Path)):
        where, config = str(config), read_toml(config)
    # a run's own config.toml records the run ([run]: backend, dataset) beside the sections: not a setting,
    # so that file can be passed back with --config
    config = {k: v for k, v in (config or {}).items() if k != RECORD_SECTION}
    return load_sections(config, config_sections(), where)


def _factor_graph(solver: str) -> Callable[[Dataset, dict, Path, bool], Estimate]:
    def solve(ds: Dataset, sections: dict, out_dir: Path, progress: bool) -> Estimate:
        if ds.arrivals is not None:
            from fgslam.backend.solve import solve_batch, solve_isam2

            return (solve_batch if solver == "batch" else solve_isam2)(ds, sections)
        from fgslam.backend.pairwise import solve_pairwise

        graph = sections["graph"]
        unused = [k for k, on in (("estimate_latency", graph.estimate_latency), ("clock", graph.clock != "dataset"))
                  if on]
        if unused:  # (range differences carry no emission offsets or latencies: the [pairwise] model has none)
            log.warning("%s: [graph] %s not used: tdoa.csv is solved by the [pairwise] model", ds.name,
                        ", ".join(unused))
        return solve_pairwise(ds, sections["pairwise"], solver=solver)
    return solve


def _particle_filter(ds: Dataset, sections: dict, out_dir: Path, progress: bool) -> Estimate:
    from fgslam.pf.slam import run_pf

    if ds.arrivals is None:
        raise DatasetError(f"{ds.name}: the particle filter needs per-round arrivals (audio or {ARRIVALS}), "
                           "this dataset has only tdoa.csv")
    return run_pf(ds, sections["pf"], out_dir=out_dir, progress=progress, graph_sections=sections)


#: backend name -> solver(ds, sections, out_dir, progress) -> Estimate
BACKENDS: dict[str, Callable[[Dataset, dict, Path, bool], Estimate]] = {
    "batch": _factor_graph("batch"),
    "isam2": _factor_graph("isam2"),
    "pf": _particle_filter,
}


def run_dataset(dataset: str | Path | Dataset, backend: str, out_dir: str | Path,
                config: dict | str | Path | None = None, progress: bool = True) -> dict:
    """Run ``backend`` on ``dataset`` and write its results into ``out_dir``.

    Returns
    -------
    dict
        The metrics written to ``metrics.json`` (errors against truth where the
        dataset has it, run times, the backend's info).
    """
    # 1. dataset and configuration
    if backend not in BACKENDS:
        raise ConfigError(f"backend '{backend}' unknown, expected one of {', '.join(BACKENDS)}")
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    sections = load_run_config(config)
    if backend == "isam2" and ds.emission is not None and (ds.arrivals is not None or ds.audio is not None):
        from fgslam.backend.isam2 import check_lag

        check_lag(sections["isam2"], ds.emission.period_s)  # before the frontend, not after it
    from fgslam.backend.graph import check_reference_speaker

    check_reference_speaker(sections["graph"], ds.speaker_ids)  # also before the frontend
    out_dir = Path(out_dir)
    with output_dir(out_dir, ds.root):  # a failed run leaves no folder of its own behind
        runtime: dict[str, float] = {}
        t_start = time.perf_counter()

        # 2. frontend, when only audio is there
        detected = ds.arrivals is None and ds.audio is not None
        if not detected and ds.audio is not None and sections["frontend"] != type(sections["frontend"])():
            log.warning("%s: the dataset has %s, so the [frontend] settings of this run are not used (detect "
                        "again with 'fgslam detect DATASET --force --config FILE')", ds.name, ARRIVALS)
        if detected:
            from frontend.pipeline import detect

            t0 = time.perf_counter()
            ds.arrivals = detect(ds, sections["frontend"], progress=progress)
            runtime["frontend"] = time.perf_counter() - t0
            log.info("frontend: %d arrivals in %.2f s", len(ds.arrivals), runtime["frontend"])

        # 3. backend
        t0 = time.perf_counter()
        est = BACKENDS[backend](ds, sections, out_dir, progress)
        runtime["backend"] = time.perf_counter() - t0
        runtime["total"] = time.perf_counter() - t_start

        # 4. results
        if detected:  # written with the results, so a failed run leaves no partial folder behind
            save_arrivals(ds.arrivals, ds.speaker_ids, out_dir / ARRIVALS)
        effective = {RECORD_SECTION: {"backend": backend, "dataset": str(ds.root or ds.name)}, **sections}
        return write_results(out_dir, ds, est, sections_to_toml(effective), runtime,
                             metrics_mask=scoring_mask(ds, est.t_s))
