"""``fgslam run DATASET --backend batch|isam2|pf --out DIR``: one dataset, one backend, the results folder."""

from __future__ import annotations

import argparse
import logging
import tomllib
from pathlib import Path

from fgslam.cli import out_path
from fgslam.config import read_toml
from fgslam.errors import ConfigError
from fgslam.runner import BACKENDS, RECORD_KEYS, RECORD_SECTION, load_run_config, run_dataset
from fgslam.tools.dataset import load_dataset
from fgslam.tools.layout import new_run_dir, point_latest

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="map the speakers and track the microphone (frontend when needed, then a backend)",
                       description="Run the frontend when DATASET has audio but no arrivals.csv, then the chosen "
                                   "backend, and write trajectory.tum, speakers.csv, metrics.json (where ground "
                                   "truth exists) and config.toml into DIR. A dataset with only tdoa.csv goes to "
                                   "the pairwise solver (batch or isam2).",
                       epilog="Configuration: one TOML file of sections ([frontend], [graph], [init], [isam2], "
                              "[pairwise], [pf], [online]); defaults are in code, the effective configuration is written "
                              "to DIR/config.toml. Flags override the file, e.g. --set graph.range_sigma_m=0.002.")
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (holding dataset.toml)")
    p.add_argument("--backend", choices=list(BACKENDS), default="batch", help="estimator (default: batch)")
    p.add_argument("--out", metavar="DIR", type=out_path, default=None,
                   help="results folder (default: results/<dataset>/<date_time>/, with a 'latest' link)")
    p.add_argument("--config", metavar="FILE", help="run configuration TOML")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax for the value); repeatable")
    p.add_argument("--estimate-latency", action="store_true",
                   help="estimate per-speaker output latencies (same as --set graph.estimate_latency=true)")
    p.add_argument("--clock", choices=["dataset", "stable", "unknown"],
                   help="emitter clock model, overriding the dataset's [emission] clock")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def apply_overrides(doc: dict, overrides: list[str]) -> dict:
    """``doc`` with each ``section.key=value`` (value in TOML syntax, bare words as text) set."""
    for item in overrides:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. graph.range_sigma_m=0.002")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        doc.setdefault(section, {})[name] = value
    return doc


def run(args: argparse.Namespace) -> int:
    doc = read_toml(args.config) if args.config else {}
    overrides = list(args.overrides)
    if args.estimate_latency:
        overrides.append("graph.estimate_latency=true")
    if args.clock:
        overrides.append(f"graph.clock={args.clock}")
    progress = not args.no_progress
    if not progress:
        overrides.append("isam2.progress=false")
    doc = apply_overrides(doc, overrides)
    record = doc.get(RECORD_SECTION)
    unknown = sorted(set(record) - set(RECORD_KEYS)) if isinstance(record, dict) else []
    if unknown:
        raise ConfigError(f"{args.config or '--set'}: [{RECORD_SECTION}] {', '.join(unknown)}: unknown keys; "
                          f"[{RECORD_SECTION}] only records an earlier run ({', '.join(RECORD_KEYS)})")
    if isinstance(record, dict) and record.get("backend") not in (None, args.backend):
        log.warning("%s: [%s] records an earlier run with backend '%s'; this run uses --backend %s (the record "
                    "is not a setting)", args.config or "--set", RECORD_SECTION, record["backend"], args.backend)
    # checked before any work, and named by its file (and --set where that changed it)
    where = " with ".join(w for w in (args.config, "--set" if args.overrides else "") if w) or "--set"
    sections = load_run_config(doc, where)
    ds = load_dataset(args.dataset)
    out = args.out or new_run_dir(ds.name)
    try:
        metrics = run_dataset(ds, args.backend, out, config=sections, progress=progress)
    except BaseException:
        if args.out is None and not any(out.iterdir()):
            out.rmdir()  # a failed run leaves no empty run folder behind
        raise
    if args.out is None:
        point_latest(out)
    print(summary_table(metrics, args.backend, out))
    return 0


def summary_table(metrics: dict, backend: str, out: Path) -> str:
    """Plain-text summary of one run: errors (where truth exists), run times, results folder."""
    rows = [("dataset", str(metrics.get("dataset", ""))), ("backend", backend)]
    traj = metrics.get("trajectory")
    if traj:
        al = metrics.get("trajectory_aligned", {})
        rows.append(("trajectory RMSE", f"{traj['rmse_m'] * 100:.2f} cm  (aligned {al.get('rmse_m', float('nan')) * 100:.2f} cm)"))
        rows.append(("trajectory median / p95", f"{traj['median_m'] * 100:.2f} / {traj['p95_m'] * 100:.2f} cm"))
    spk = metrics.get("speaker_error")
    if spk:
        rows.append(("speaker error median / max", f"{spk['median_m'] * 100:.2f} / {spk['max_m'] * 100:.2f} cm"))
        for sid, err in (metrics.get("speakers") or {}).items():
            rows.append((f"  {sid}", f"{err * 100:.2f} cm"))
    info = metrics.get("info") or {}
    for key, label in (("n_rounds", "rounds"), ("n_arrivals", "arrivals"), ("outlier_fraction", "outliers")):
        if key in info:
            v = info[key]
            rows.append((label, f"{v * 100:.1f} %" if key == "outlier_fraction" else str(v)))
    if info.get("latency_s"):
        rows.append(("latency (vs ref)", ", ".join(f"{k} {v * 1e3:.3f} ms" for k, v in info["latency_s"].items())))
    if "update_ms" in info:
        u = info["update_ms"]
        rows.append(("iSAM2 update median / p95 / max",
                     f"{u['median']:.2f} / {u['p95']:.2f} / {u['max']:.2f} ms" if u.get("n")
                     else "none: the batch bootstrap covered every round"))
    for key, v in (metrics.get("runtime_s") or {}).items():
        rows.append((f"time {key}", f"{v:.2f} s"))
    rows.append(("results", str(out)))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
