"""Benchmark of the grid-map / particle-filter baseline against truth and the factor graph.

Per case (synthetic arrivals of :mod:`fgslam.backend.synthetic`, the backend
benchmark's generator, or a simulated recording through the frontend):

* grid-map speaker error with truth poses (refined peak and the original's 99 % centroid);
* the factor graph (batch LM and iSAM2): trajectory RMSE and speaker error;
* grid maps from the factor-graph trajectory, and the PF on them (paths a/b);
* the PF alone, alternating localization and mapping (path c);
* the PF with truth-pose maps at 500 / 2000 / 10000 particles: trajectory RMSE, rounds/s.

Cases ``sim-*`` simulate a recording (:mod:`fgslam.sim`) and detect its arrivals
with the frontend, so the ranges carry real detection errors.

Run ``python experiments/bench/pf.py`` (``--quick`` for one short 2D case).
Timings are single-threaded (BLAS threads pinned to 1 before numpy loads).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# this folder also holds frontend.py (the frontend benchmark): keep it from shadowing the frontend package
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from fgslam.backend.synthetic import SyntheticConfig, make_dataset  # noqa: E402
from fgslam.estimate import Estimate  # noqa: E402
from fgslam.pf import PfConfig, build_maps, problem_from_dataset, run_pf  # noqa: E402
from fgslam.tools.results import compute_metrics  # noqa: E402

def synthetic(**kw):
    """Synthetic arrivals (4 speakers, 1 known, 10 us = 3.4 mm arrival noise, 0.1 s rounds)."""
    return lambda: make_dataset(SyntheticConfig(**kw))[0]


def simulated(**kw):
    """A simulated recording (image-source room, 20 dB SNR), arrivals detected by the frontend."""
    def build():
        from fgslam.sim.scenario import Scenario
        from fgslam.sim.simulate import simulate
        from fgslam.tools.dataset import load_dataset
        from frontend.pipeline import detect

        with tempfile.TemporaryDirectory() as tmp:
            ds = load_dataset(simulate(Scenario(**kw), Path(tmp) / "sim", progress=False))
            return replace(ds, arrivals=detect(ds, progress=False), audio=None)
    return build


CASES = {
    "2d": synthetic(seed=1, dimension=2, duration_s=60.0),
    "2d-3known": synthetic(seed=2, dimension=2, duration_s=60.0, known_speakers=3),
    "2d-outliers": synthetic(seed=3, dimension=2, duration_s=60.0, outlier_rate=0.05, drop_rate=0.05,
                             arrival_sigma_s=30e-6),
    "2d-long": synthetic(seed=4, dimension=2, duration_s=200.0),
    "3d": synthetic(seed=5, dimension=3, duration_s=60.0),
    "sim-2d": simulated(seed=1, dimension=2, duration_s=60.0),
    "sim-3d": simulated(seed=2, dimension=3, duration_s=60.0),
}
QUICK = {"2d-quick": synthetic(seed=1, dimension=2, duration_s=20.0)}
PARTICLES = (500, 2000, 10000)


def _speaker_errors(ds, speakers: dict[str, np.ndarray]) -> np.ndarray:
    unknown = [s.id for s in ds.speakers if s.position is None]
    return np.array([np.linalg.norm(speakers[s] - ds.truth.speakers[s]) for s in unknown if s in speakers])


def _row(method: str, traj_rmse=None, traj_aligned=None, spk=None, time_s=None, rounds_per_s=None) -> dict:
    return {"method": method, "traj_rmse_m": traj_rmse, "traj_aligned_rmse_m": traj_aligned,
            "speaker_median_m": None if spk is None or not len(spk) else float(np.median(spk)),
            "speaker_max_m": None if spk is None or not len(spk) else float(np.max(spk)),
            "time_s": time_s, "rounds_per_s": rounds_per_s}


def _estimate_row(method: str, ds, est: Estimate, time_s: float) -> dict:
    m = compute_metrics(ds, est)
    return _row(method, m["trajectory"]["rmse_m"], m["trajectory_aligned"]["rmse_m"],
                _speaker_errors(ds, est.speakers), time_s, est.info.get("rounds_per_s"))


def _factor_graph(ds, which: str) -> tuple[Estimate | None, float]:
    try:
        from fgslam.backend import solve

        fn = solve.solve_batch if which == "batch" else solve.solve_isam2
        config = {} if which == "batch" else {"isam2": solve.Isam2Config(progress=False)}
        t0 = time.perf_counter()
        est = fn(ds, config)
        return est, time.perf_counter() - t0
    except Exception as exc:  # the factor graph is another module under work: report, don't stop
        logging.warning("factor graph (%s) failed: %s", which, exc)
        return None, float("nan")


def run_case(name: str, ds, particles: tuple[int, ...]) -> list[dict]:
    cfg = PfConfig()
    prob = problem_from_dataset(ds)
    truth = ds.truth.trajectory
    truth_est = Estimate(t_s=truth.t_s, position_m=truth.position_m)
    rows: list[dict] = []

    # 1. grid maps with truth poses (scoring mode: truth in, map error out)
    t0 = time.perf_counter()
    maps = build_maps(prob, truth.t_s, truth.position_m, cfg)
    t_map = time.perf_counter() - t0
    peak = {prob.ids[j]: m.peak_m for j, m in maps.items()}
    centroid = {prob.ids[j]: m.centroid_m for j, m in maps.items()}
    rows.append(_row("map(truth poses) peak", spk=_speaker_errors(ds, peak), time_s=t_map))
    rows.append(_row("map(truth poses) centroid99", spk=_speaker_errors(ds, centroid), time_s=t_map))

    # 2. the factor graph, and the grid-map / PF paths on its trajectory
    for which in ("batch", "isam2"):
        fg, t_fg = _factor_graph(ds, which)
        if fg is None:
            rows.append(_row(f"factor graph {which}: failed"))
            continue
        rows.append(_estimate_row(f"factor graph {which}", ds, fg, t_fg))
        t0 = time.perf_counter()
        est = run_pf(ds, cfg, poses=fg, progress=False)
        rows.append(_estimate_row(f"map({which} poses) + PF 2000", ds, est, time.perf_counter() - t0))
        rows[-1]["pf_minus_poses_rmse_m"] = est.info["pf_minus_poses_rmse_m"]

    # 3. the PF alone: alternating localization and mapping, no factor graph
    t0 = time.perf_counter()
    est = run_pf(ds, replace(cfg, poses="none"), progress=False)
    rows.append(_estimate_row("PF alone (alternating) 2000", ds, est, time.perf_counter() - t0))

    # 4. PF with truth-pose maps, by particle count
    for n in particles:
        est = run_pf(ds, replace(cfg, particles=n), poses=truth_est, progress=False)
        rows.append(_estimate_row(f"map(truth poses) + PF {n}", ds, est, est.info["filter_s"]))
    for r in rows:
        r["case"] = name
        r["rounds"] = len(prob.rounds)
    return rows


def _fmt(v, unit_scale=1.0, digits=1) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v * unit_scale:.{digits}f}"


HEAD = (f"{'case':<12} {'rounds':>6}  {'method':<34} {'traj cm':>8} {'aligned cm':>10} "
        f"{'spk med cm':>10} {'spk max cm':>10} {'time s':>7} {'rounds/s':>9}")


def row_text(r: dict) -> str:
    return (f"{r['case']:<12} {r['rounds']:>6}  {r['method']:<34} {_fmt(r['traj_rmse_m'], 100):>8} "
            f"{_fmt(r['traj_aligned_rmse_m'], 100):>10} {_fmt(r['speaker_median_m'], 100):>10} "
            f"{_fmt(r['speaker_max_m'], 100):>10} {_fmt(r['time_s'], 1, 2):>7} "
            f"{_fmt(r['rounds_per_s'], 1, 0):>9}")


def summary(rows: list[dict]) -> str:
    """Per case: the issue's targets, and the factor graph against the PF alone."""
    lines = ["", "targets: map(truth poses) median <= 5 cm, PF RMSE with truth-pose maps <= 5 cm, "
                 ">= 20 rounds/s at 2000 particles"]
    for case in dict.fromkeys(r["case"] for r in rows):
        by = {r["method"]: r for r in rows if r["case"] == case}
        mapped = by.get("map(truth poses) peak", {}).get("speaker_median_m")
        pf = by.get("map(truth poses) + PF 2000", {})
        ok = (mapped is not None and mapped <= 0.05, pf.get("traj_rmse_m") is not None and pf["traj_rmse_m"] <= 0.05,
              (pf.get("rounds_per_s") or 0) >= 20)
        line = (f"{case:<12} map {_fmt(mapped, 100)} cm, PF {_fmt(pf.get('traj_rmse_m'), 100)} cm at "
                f"{_fmt(pf.get('rounds_per_s'), 1, 0)} rounds/s: {'met' if all(ok) else 'NOT met'}")
        fg, alone = by.get("factor graph batch", {}), by.get("PF alone (alternating) 2000", {})
        if fg.get("traj_rmse_m") is not None and alone.get("traj_rmse_m") is not None:
            line += (f"; factor graph {_fmt(fg['traj_rmse_m'], 100)} cm vs PF alone "
                     f"{_fmt(alone['traj_rmse_m'], 100)} cm (x{alone['traj_rmse_m'] / fg['traj_rmse_m']:.1f})")
        lines.append(line)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one short 2D case, 500 and 2000 particles")
    parser.add_argument("--cases", nargs="*", choices=sorted(CASES), help="run only these cases")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    cases = QUICK if args.quick else {k: v for k, v in CASES.items() if not args.cases or k in args.cases}
    particles = PARTICLES[:2] if args.quick else PARTICLES
    rows: list[dict] = []
    print(HEAD)
    print("-" * len(HEAD), flush=True)
    for name, build in cases.items():
        try:
            ds = build()
        except ImportError as exc:  # the simulator or frontend missing from this build
            logging.warning("case %s skipped: %s", name, exc)
            continue
        case_rows = run_case(name, ds, particles)
        print("\n".join(row_text(r) for r in case_rows), flush=True)
        rows += case_rows
    print(summary(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
