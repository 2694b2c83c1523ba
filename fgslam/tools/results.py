"""Writing a run's results in the layout of the dataset format ("Results of a run")."""

from __future__ import annotations

import io
import json
import logging
import math
from pathlib import Path

import numpy as np

from fgslam.core.metrics import speaker_errors, trajectory_errors
from fgslam.estimate import Estimate
from fgslam.tools.atomic import write_text
from fgslam.tools.csvtable import write_table
from fgslam.tools.dataset import AXES, Dataset

TRAJECTORY = "trajectory.tum"
SPEAKERS = "speakers.csv"
METRICS = "metrics.json"
CONFIG = "config.toml"


def tum_text(t_s: np.ndarray, position_m: np.ndarray, yaw_rad: np.ndarray | None) -> str:
    """TUM trajectory text (``t x y z qx qy qz qw``), readable by evo; z = 0 and yaw-only quaternion in 2D."""
    n, d = position_m.shape
    xyz = np.zeros((n, 3))
    xyz[:, :d] = position_m
    yaw = np.zeros(n) if yaw_rad is None else np.asarray(yaw_rad)
    qz, qw = np.sin(yaw / 2), np.cos(yaw / 2)
    buf = io.StringIO()
    buf.write("# timestamp tx ty tz qx qy qz qw\n")
    for i in range(n):
        buf.write(f"{t_s[i]:.6f} {xyz[i, 0]:.6f} {xyz[i, 1]:.6f} {xyz[i, 2]:.6f} 0 0 {qz[i]:.9f} {qw[i]:.9f}\n")
    return buf.getvalue()


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and positions (N, 3) of a TUM file."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    return data[:, 0], data[:, 1:4]


def compute_metrics(ds: Dataset, est: Estimate, mask: np.ndarray | None = None) -> dict:
    """Errors of ``est`` against the dataset's ground truth: trajectory and/or speakers, where truth exists."""
    out: dict = {}
    alignment = None
    truth = ds.truth.trajectory
    if truth is not None and len(est.t_s):
        out, alignment = trajectory_errors(est.t_s, est.position_m, truth.t_s, truth.position_m, mask=mask)
        if not out:
            logging.getLogger(__name__).warning(
                "groundtruth/trajectory.csv: covers %.2f..%.2f s, the estimate %.2f..%.2f s: no pose to score, "
                "so metrics.json has no trajectory error", truth.t_s[0], truth.t_s[-1], est.t_s[0], est.t_s[-1])
    if ds.truth.speakers and est.speakers:
        out.update(speaker_errors(est.speakers, ds.truth.speakers,
                                  known={s.id for s in ds.speakers if s.position is not None}, alignment=alignment))
    return out


def scoring_mask(ds: Dataset, t_s: np.ndarray) -> np.ndarray | None:
    """Which times ``t_s`` (N,) to score, from the dataset's ``[scoring]`` table; None = all.

    ``[scoring] min_height_m = 0.3`` in ``dataset.toml`` (an extra table, kept by
    the format) scores only poses whose true height is above it, e.g. the flight
    part of a UTIL flight. It reads the truth, so it is for scoring only.
    """
    min_z = (ds.extra.get("scoring") or {}).get("min_height_m")
    truth = ds.truth.trajectory
    if min_z is None or truth is None or truth.position_m.shape[1] < 3:
        return None
    z = np.interp(t_s, truth.t_s, truth.position_m[:, 2])
    return (z > float(min_z)) & (t_s >= truth.t_s[0]) & (t_s <= truth.t_s[-1])


def write_results(out: str | Path, ds: Dataset, est: Estimate, config_toml: str, runtime_s: dict[str, float],
                  metrics_mask: np.ndarray | None = None) -> dict:
    """Write trajectory.tum, speakers.csv, metrics.json (where truth exists) and config.toml into ``out``.

    Every file is written atomically. Returns the metrics dictionary (also
    carrying ``runtime_s`` and the backend's ``info``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / TRAJECTORY, tum_text(est.t_s, est.position_m, est.yaw_rad))
    ids = [s for s in ds.speaker_ids if s in est.speakers]
    if ids:
        pos = np.array([est.speakers[s] for s in ids])
        cols: dict = {"speaker": np.array(ids, dtype=object)}
        cols.update({a: pos[:, i] for i, a in enumerate(AXES[:ds.dimension])})
        if all(s in est.speaker_sigma_m for s in ids):
            sig = np.array([est.speaker_sigma_m[s] for s in ids])
            cols.update({f"sigma_{a}": sig[:, i] for i, a in enumerate(AXES[:ds.dimension])})
        write_table(out / SPEAKERS, cols)
    elif (out / SPEAKERS).exists():
        (out / SPEAKERS).unlink()  # an earlier run's map must not pass for this one's
    metrics = compute_metrics(ds, est, metrics_mask)
    metrics["runtime_s"] = runtime_s
    metrics["info"] = est.info
    metrics["dataset"] = ds.name
    write_text(out / METRICS, json.dumps(_json_safe(metrics), indent=2) + "\n")
    write_text(out / CONFIG, config_toml)
    return metrics


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
