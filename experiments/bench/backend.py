"""Benchmark of the factor-graph backend (batch LM and iSAM2), end to end from audio.

Cases: simulated 2D rooms (6 m x 4.5 m x 3 m; RT60 0.15-0.5 s, SNR 5-20 dB, 4-6
speakers, with and without 0.3 ms output latencies, with and without odometry)
and the 3D hall (8 m x 6 m x 3 m, 6 speakers, RT60 0.5 s), also set up by the
README's rules (``3d-hall-6spk-rt0.5-setup``: 13-23.5 kHz, a 0.25 s period, speakers
1 m from the floor and the ceiling; as many rounds as the others). Each dataset goes
through the frontend (``frontend.pipeline.detect``) and then both backends; no
ground truth is used except to score. Printed per case: speaker error (median,
max), trajectory RMSE (raw, and after rigid alignment), batch time, iSAM2
update time (median, p95, max), the largest iSAM2-vs-batch difference, and how
many batch re-solves the iSAM2 tracker made (fixed lag: at finish, when a
speaker's fixed linearisation went stale or the noise refit came after rounds
were marginalised; + re-bootstraps after a failed update): where there are
any, iSAM2's final estimate comes from them. ``--isam2-lag-s 0`` runs full
iSAM2 (no re-solves at finish).
To tell backend from frontend errors, the last column scores the frontend's
arrivals against groundtruth/arrivals.csv (scoring only): the share of arrivals
more than 10 cm (c x time) off, for the worst speaker. Each case runs on three
simulation seeds (``--seeds``): one seed's speaker layout, path and noise can
flatter a case (10 ms chirps, 2d-rt0.5-snr5: speaker error max 1.7 / 8.7 / 2.3 cm
on seeds 1 / 2 / 3); the summary table gives the worst seed per figure.

Scaling: synthetic arrivals (``fgslam.backend.synthetic``, 4 speakers, 0.1 s
rounds) at 1k / 5k / 10k rounds: batch solve time (initialisation, graph
building, LM, whole call), and for full iSAM2 and the fixed-lag smoother (the default ``[isam2] lag_s``, 30 s)
the update median / p95 / max, the median update time of the first and the
last 1000 updates (the per-update cost must not grow), and the largest
iSAM2-vs-batch distance over every pose and speaker.

Simulated datasets and their arrivals are cached in /tmp/fgslam-bench-cache/bank-<digest of the chirp bank>.

    python experiments/bench/backend.py            # all cases on seeds 1-3 + scaling 1k/5k/10k
    python experiments/bench/backend.py --quick    # two cases (seed 1) + scaling 1k
    python experiments/bench/backend.py --no-scaling --isam2-lag-s 0   # the cases with full iSAM2
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from fgslam.backend.graph import GraphConfig  # noqa: E402
from fgslam.backend.solve import Isam2Config, solve_batch, solve_isam2  # noqa: E402
from fgslam.backend.synthetic import SyntheticConfig, make_dataset  # noqa: E402
from fgslam.sim import Scenario, bank_digest  # noqa: E402
from fgslam.tools.dataset import ARRIVALS, load_dataset, save_arrivals  # noqa: E402
from fgslam.tools.results import compute_metrics  # noqa: E402

#: one folder per chirp-bank design, so a changed design is simulated anew
CACHE = Path("/tmp/fgslam-bench-cache") / f"bank-{bank_digest()}"
LAG_S = Isam2Config().lag_s  #: the fixed-lag smoother of the cases and the scaling run: the default
#: the cases' targets per dimension (speaker error median, max, trajectory RMSE, m) and iSAM2 vs batch, m
CASE_TARGETS = {2: (0.02, 0.05, 0.03), 3: (0.05, 0.10, 0.05)}
ISAM2_VS_BATCH_M = 0.01
TARGETS = ("targets: " + "; ".join(
    f"{'2D' if d == 2 else '3D hall'} speaker median <= {100 * m:g} cm, max <= {100 * x:g} cm, "
    f"{'trajectory ' if d == 2 else ''}RMSE <= {100 * r:g} cm" for d, (m, x, r) in CASE_TARGETS.items())
           + f"; iSAM2 within {100 * ISAM2_VS_BATCH_M:g} cm of batch; batch 10k x 4 <= 5 s; "
           "iSAM2 update median <= 2 ms, p95 <= 10 ms at 10k, flat from 1k to 10k")


@dataclass
class Case:
    name: str
    dimension: int = 2
    rt60_s: float = 0.3
    snr_db: float = 20.0
    speakers: int = 4
    latency_ms: float = 0.0
    odometry: bool = True
    known_speakers: int = 1
    seed: int = 1
    #: emission period; None: the run's (``--period-s``, default the simulator's 0.1 s). A case with its own
    #: period runs as many rounds as the others (its recording is longer or shorter by the ratio)
    period_s: float | None = None
    band_hz: tuple[float, float] | None = None  # chirp band (None: the simulator's 16.5-23.5 kHz)
    speaker_heights_m: tuple[float, ...] = ()  # 3D speaker heights (empty: the simulator's, 0.4 m from floor/ceiling)
    directivity: float = 0.0  # the speakers' first-order pattern (0: omni, the simulator's; 0.5: cardioid)


CASES = [
    Case("2d-rt0.15-snr20", rt60_s=0.15, snr_db=20),
    Case("2d-rt0.3-snr10", rt60_s=0.3, snr_db=10),
    Case("2d-rt0.5-snr5", rt60_s=0.5, snr_db=5),
    Case("2d-rt0.5-snr5-lat", rt60_s=0.5, snr_db=5, latency_ms=0.3),
    Case("2d-6spk-rt0.3-snr10-lat", rt60_s=0.3, snr_db=10, speakers=6, latency_ms=0.3),
    Case("2d-5spk-rt0.5-snr5-noodo", rt60_s=0.5, snr_db=5, speakers=5, odometry=False, known_speakers=3),
    Case("2d-4spk-rt0.3-snr10-noodo-lat", rt60_s=0.3, snr_db=10, odometry=False, known_speakers=3, latency_ms=0.3),
    Case("3d-hall-6spk-rt0.5", dimension=3, rt60_s=0.5, snr_db=20, speakers=6),
    # the same hall set up by the README's rules: 1.75 kHz per chirp, a period of RT60 / 2, speakers 1 m from
    # the floor and the ceiling (docs/frontend.md, "Known limits")
    Case("3d-hall-6spk-rt0.5-setup", dimension=3, rt60_s=0.5, snr_db=20, speakers=6, period_s=0.25,
         band_hz=(13000.0, 23500.0), speaker_heights_m=(1.0, 2.0)),
]
QUICK = ["2d-rt0.5-snr5", "3d-hall-6spk-rt0.5"]


def dataset(case: Case, duration_s: float):
    """The case's simulated dataset with frontend arrivals (both cached); frontend time or 0 when cached."""
    from fgslam.sim import simulate
    from frontend.pipeline import detect

    path = CACHE / (f"be_{case.name}_d{duration_s:g}_s{case.seed}"
                    + ("" if case.period_s == Scenario.period_s else f"_p{case.period_s:g}")
                    + (f"_a{case.directivity:g}" if case.directivity else ""))
    if not (path / "dataset.toml").is_file():
        room = [8.0, 6.0, 3.0] if case.dimension == 3 else [6.0, 4.5, 3.0]
        extra = {"band_hz": list(case.band_hz)} if case.band_hz else {}
        sc = Scenario(seed=case.seed, dimension=case.dimension, rt60_s=case.rt60_s, snr_db=case.snr_db,
                      speakers=case.speakers, room_m=room, duration_s=duration_s, latency_ms=case.latency_ms,
                      odometry=case.odometry, known_speakers=case.known_speakers, period_s=case.period_s,
                      speaker_heights_m=list(case.speaker_heights_m), speaker_directivity=case.directivity, **extra)
        simulate(sc, path, progress=False)
    ds = load_dataset(path)
    arrivals = path / "frontend_arrivals" / ARRIVALS
    t_fe = 0.0
    if arrivals.is_file():
        from fgslam.tools.dataset import _load_arrivals

        ds.arrivals = _load_arrivals(arrivals, ARRIVALS, ds.speaker_ids, with_snr=True)
    else:
        t0 = time.perf_counter()
        ds.arrivals = detect(ds, None, progress=False)
        t_fe = time.perf_counter() - t0
        arrivals.parent.mkdir(exist_ok=True)
        save_arrivals(ds.arrivals, ds.speaker_ids, arrivals)
    return ds, t_fe


def arrival_errors_m(ds) -> np.ndarray:
    """Frontend arrival minus true arrival (m, c x time) per frontend arrival; NaN where truth has none."""
    fe, gt, J = ds.arrivals, ds.truth.arrivals, len(ds.speakers)
    kg, kf = gt.round * J + gt.speaker, fe.round * J + fe.speaker
    idx = np.minimum(np.searchsorted(kg, kf), len(kg) - 1)
    ok = kg[idx] == kf
    return np.where(ok, (fe.t_s - gt.t_s[idx]) * ds.speed_of_sound_mps, np.nan)


def worst_share_off(ds, limit_m: float = 0.1) -> float:
    """Largest per-speaker share of frontend arrivals more than ``limit_m`` off the truth (scoring only)."""
    e = arrival_errors_m(ds)
    return max(float(np.mean(np.abs(e[ds.arrivals.speaker == j]) > limit_m))
               for j in np.unique(ds.arrivals.speaker))


def run_case(case: Case, duration_s: float, truth_arrivals: bool = False, lag_s: float = LAG_S) -> dict:
    ds, t_fe = dataset(case, duration_s)
    fe_off = 0.0 if truth_arrivals else worst_share_off(ds)
    if truth_arrivals:  # diagnostic only: the backend on exact arrivals isolates it from the frontend
        ds.arrivals = ds.truth.arrivals
    cfg = {"graph": GraphConfig(estimate_latency=case.latency_ms > 0),
           "isam2": Isam2Config(progress=False, lag_s=lag_s)}
    t0 = time.perf_counter()
    batch = solve_batch(ds, cfg)
    t_batch = time.perf_counter() - t0
    isam = solve_isam2(ds, cfg)
    mb, mi = compute_metrics(ds, batch), compute_metrics(ds, isam)
    diff = _difference(batch, isam)
    return {"case": case.name, "frontend_s": t_fe, "fe_off": fe_off,
            "spk_med": mb["speaker_error"]["median_m"], "spk_max": mb["speaker_error"]["max_m"],
            "rmse": mb["trajectory"]["rmse_m"], "rmse_al": mb["trajectory_aligned"]["rmse_m"],
            "i_spk_max": mi["speaker_error"]["max_m"], "i_rmse": mi["trajectory"]["rmse_m"],
            "batch_s": t_batch, "upd": isam.info["update_ms"], "diff": diff,
            # batch solves inside iSAM2: re-solves while tracking and at finish (fixed lag) and re-bootstraps after a
            # failed update
            "resolves": isam.info["final_resolves"] + isam.info["tracking_resolves"],
            "rebootstraps": isam.info["rebootstraps"],
            "mirror": isam.info["mirror_resolves"]}


#: iSAM2 modes of the scaling run: label -> [isam2] settings
SCALING_MODES = {f"lag {LAG_S:g} s": {"lag_s": LAG_S}, "full": {"lag_s": 0.0}}


def scaling(n_rounds: int) -> list[dict]:
    """Batch and each iSAM2 mode on ``n_rounds`` synthetic rounds; one row per iSAM2 mode."""
    ds, _ = make_dataset(SyntheticConfig(seed=11, duration_s=n_rounds * 0.1 + 0.25, arrival_sigma_s=10e-6))
    t0 = time.perf_counter()
    batch = solve_batch(ds, {})
    t_batch = time.perf_counter() - t0
    mb = compute_metrics(ds, batch)
    b = batch.info
    rows = []
    for label, kw in SCALING_MODES.items():
        isam = solve_isam2(ds, {"isam2": Isam2Config(progress=False, **kw)})
        mi = compute_metrics(ds, isam)
        u = isam.info["update_ms"]
        rows.append({"rounds": b["n_rounds"], "mode": label, "init_s": b["init_s"], "build_s": b["build_s"],
                     "lm_s": b["solve_s"], "marg_s": b["marginals_s"], "batch_s": t_batch,
                     "rmse": mb["trajectory"]["rmse_m"], "i_rmse": mi["trajectory"]["rmse_m"],
                     "diff": _difference(batch, isam), "upd": u,
                     "cpu": isam.info["update_cpu_ms"],
                     "first_1k": u["median_per_1000"][0], "last_1k": u["median_per_1000"][-1]})
    return rows


def _difference(batch, isam) -> float:
    """Largest distance between the two estimates over every pose and speaker, m."""
    return max(float(np.linalg.norm(batch.position_m - isam.position_m, axis=1).max()),
               max(float(np.linalg.norm(batch.speakers[s] - isam.speakers[s])) for s in batch.speakers
                   if s in isam.speakers))


def _seeds(text: str) -> list[int]:
    """``--seeds``: comma-separated non-negative integers."""
    try:
        seeds = [int(s) for s in text.split(",")]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated seeds, e.g. 1,2,3")
    return seeds


def summary(results: list[tuple[Case, dict]], seeds: list[int]) -> None:
    """Per case, the worst over the seeds of each target's figure, and on how many seeds it is met."""
    print(f"\nworst over seeds {','.join(map(str, seeds))} (met: seeds meeting the target, of {len(seeds)})")
    head = (f"{'case':<32}{'spk med':>9}{'met':>4}{'spk max':>9}{'met':>4}{'RMSE':>8}{'met':>4}{'|iS-b|':>8}{'met':>4}"
            f"{'all':>5}")
    print(head + "\n" + "-" * len(head))
    by_case: dict[str, tuple[Case, list[dict]]] = {}
    for case, r in results:
        by_case.setdefault(case.name, (case, []))[1].append(r)
    keys = ("spk_med", "spk_max", "rmse", "diff")
    for name, (case, rows) in by_case.items():
        limits = CASE_TARGETS[case.dimension] + (ISAM2_VS_BATCH_M,)
        ok = np.array([[r[k] <= lim for k, lim in zip(keys, limits)] for r in rows])  # (seeds, targets)
        worst = [max(r[k] for r in rows) for k in keys]
        print(f"{name:<32}" + "".join(f"{w * 100:>7.2f}cm{m:>4d}" for w, m in zip(worst, ok.sum(0)))
              + f"{int(ok.all(1).sum()):>5d}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two cases and the 1k scaling run")
    ap.add_argument("--duration-s", type=float, default=30.0, help="simulated recording length (default 30 s)")
    ap.add_argument("--no-scaling", action="store_true", help="skip the 1k/5k/10k scaling run")
    ap.add_argument("--no-cases", action="store_true", help="only the scaling run")
    ap.add_argument("--isam2-lag-s", type=float, default=LAG_S,
                    help=f"[isam2] lag_s of the cases' iSAM2 runs (default {LAG_S:g}, the configuration's; "
                         "0 = full iSAM2)")
    ap.add_argument("--seeds", type=_seeds, default=None,
                    help="comma-separated simulation seeds, each case run on each (default 1,2,3; --quick: 1)")
    ap.add_argument("--cases", type=lambda t: t.split(","), default=None,
                    help="comma-separated case names (default: all; see CASES)")
    ap.add_argument("--period-s", type=float, default=Scenario.period_s,
                    help="emission period of the simulated recordings (default %(default)g s; docs/frontend.md, "
                         "'Echoes of earlier rounds')")
    ap.add_argument("--speaker-directivity", type=float, default=0.0, metavar="A",
                    help="simulated speakers' first-order pattern (1 - A) + A cos(angle) in every case: 0 omni "
                         "(default), 0.5 cardioid (docs/frontend.md, 'Echoes of the wall behind a speaker')")
    ap.add_argument("--truth-arrivals", action="store_true",
                    help="diagnostic: feed the backend groundtruth/arrivals.csv instead of the frontend's output "
                         "(not an end-to-end result)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    CACHE.mkdir(parents=True, exist_ok=True)
    unknown = sorted(set(args.cases or []) - {c.name for c in CASES})
    if unknown:
        ap.error(f"--cases: unknown case(s) {', '.join(unknown)}; expected names from: "
                 f"{', '.join(c.name for c in CASES)}")
    cases = [replace(c if c.period_s else replace(c, period_s=args.period_s), directivity=args.speaker_directivity)
             for c in CASES
             if (not args.quick or c.name in QUICK) and not args.no_cases and (not args.cases or c.name in args.cases)]
    source = "ground-truth arrivals (diagnostic)" if args.truth_arrivals else "end to end from audio"
    if cases:
        mode = "full iSAM2" if args.isam2_lag_s <= 0 else f"iSAM2 lag {args.isam2_lag_s:g} s"
        print(f"backend benchmark, {source} ({args.duration_s:g} s recordings, emission period {args.period_s:g} s"
              + (f", speaker directivity {args.speaker_directivity:g}" if args.speaker_directivity else "") + "; "
              "a case with its own period: as many rounds; "
              f"{mode}); {TARGETS}\n"
              "re-solves = batch re-solves inside iSAM2 at finish (fixed lag, stale linearisation or a noise refit "
              "after rounds were marginalised) + re-bootstraps after a failed update + mirror-check solves "
              "(a flat path, docs/backend.md)\n")
    head = (f"{'case':<32}{'spk med':>9}{'spk max':>9}{'RMSE':>8}{'RMSE al':>9}{'iS spk':>8}{'iS RMSE':>9}"
            f"{'|iS-b|':>8}{'batch':>8}{'upd med':>9}{'p95':>7}{'max':>7}{'re-solves':>14}{'arr>10cm':>9}")
    if cases:
        print(head + "\n" + "-" * len(head))
    seeds = args.seeds or ([1] if args.quick else [1, 2, 3])
    results = []
    for case, seed in [(c, s) for c in cases for s in seeds]:
        r = run_case(replace(case, seed=seed), args.duration_s * case.period_s / args.period_s, args.truth_arrivals,
                     args.isam2_lag_s)
        r["case"] = f"{case.name} s{seed}"
        results.append((case, r))
        u = {k: r["upd"].get(k, float("nan")) for k in ("median", "p95", "max")}  # nan: bootstrap only, no updates
        print(f"{r['case']:<32}{r['spk_med'] * 100:>7.2f}cm{r['spk_max'] * 100:>7.2f}cm{r['rmse'] * 100:>6.2f}cm"
              f"{r['rmse_al'] * 100:>7.2f}cm{r['i_spk_max'] * 100:>6.2f}cm{r['i_rmse'] * 100:>7.2f}cm"
              f"{r['diff'] * 100:>6.2f}cm{r['batch_s']:>7.2f}s{u['median']:>7.2f}ms{u['p95']:>7.2f}{u['max']:>7.1f}"
              f"{r['resolves']:>6d} + {r['rebootstraps']:<1d} + {r['mirror']:<1d}{r['fe_off'] * 100:>8.0f}%",
              flush=True)
    if results:
        summary(results, seeds)
    if args.no_scaling:
        return
    if cases:
        # the scaling run in a fresh process: after the audio cases (frontend, 3D) the same process
        # measured iSAM2 updates several times slower, which is not the backend's cost
        import subprocess

        cmd = [sys.executable, str(Path(__file__).resolve()), "--no-cases"] + (["--quick"] if args.quick else [])
        subprocess.run(cmd, check=True)
        return
    print("\nscaling (synthetic arrivals, 4 speakers, 10 us timing noise, odometry); batch = whole call "
          "(init + build + LM + marginals + residuals);\n|iS-b| = largest iSAM2-vs-batch distance over all poses and "
          "speakers; "
          "update times: wall clock, then CPU time of this process (the cost on a shared machine)")
    head = (f"{'rounds':>8}{'init':>7}{'build':>7}{'LM':>7}{'marg':>7}{'batch':>8}{'RMSE':>8}  {'iSAM2':<10}"
            f"{'iS RMSE':>8}"
            f"{'|iS-b|':>8}{'upd med':>9}{'p95':>7}{'max':>7}{'first 1k':>10}{'last 1k':>9}{'CPU med':>9}{'p95':>7}"
            f"{'first 1k':>10}{'last 1k':>9}")
    print(head + "\n" + "-" * len(head))
    for n in ([1000] if args.quick else [1000, 5000, 10000]):
        for r in scaling(n):
            u, c = r["upd"], r["cpu"]
            print(f"{r['rounds']:>8}{r['init_s']:>6.2f}s{r['build_s']:>6.2f}s{r['lm_s']:>6.2f}s{r['marg_s']:>6.2f}s"
                  f"{r['batch_s']:>7.2f}s"
                  f"{r['rmse'] * 100:>6.2f}cm  {r['mode']:<10}{r['i_rmse'] * 100:>6.2f}cm{r['diff'] * 100:>6.2f}cm"
                  f"{u['median']:>7.2f}ms{u['p95']:>7.2f}{u['max']:>7.1f}{r['first_1k']:>8.2f}ms{r['last_1k']:>7.2f}ms"
                  f"{c['median']:>7.2f}ms{c['p95']:>7.2f}{c['median_per_1000'][0]:>8.2f}ms"
                  f"{c['median_per_1000'][-1]:>7.2f}ms", flush=True)


if __name__ == "__main__":
    main()
