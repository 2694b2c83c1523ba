"""Benchmark of the online mode: latency, speed, memory, and online vs batch.

A 10-minute simulated recording (``fgslam simulate --seed 5 --duration-s 600``,
cached in /tmp/fgslam-online-10min-bank-<digest>) is played through the streaming frontend
and the incremental iSAM2 session as fast as possible on one core
(``--speed max``), and the final online estimate is compared with a batch
solve of the same streamed arrivals.

Latency per round (after the bootstrap), as issue 8 defines it: from the last
sample of the round's last chirp entering the stream to the updated pose =
stream delay (audio time from that sample to the end of the block that completes
the round: the frontend's look-ahead ``[frontend] lookahead_s`` plus the wait for
the block to fill) + processing (wall time from handing that block to the
frontend until the pose is out: frontend work on it + iSAM2 update; the
estimator's share alone is listed too). Blocks of ``--block-size`` samples
(default 512, a sound card's size, as ``[online] block_size``). Memory: resident size
sampled every 30 s of stream; its growth per 1000 rounds after the bootstrap.

    python experiments/bench/online.py             # 10-minute recording
    python experiments/bench/online.py --quick     # bundled room2d sample (30 s)
    python experiments/bench/online.py --realtime  # paced at real time (takes the recording's length)
    python experiments/bench/online.py --replay    # estimator only, on the arrivals of the last run
    python experiments/bench/online.py --repeat 3  # three runs: the last one's table and every run's speed
    python experiments/bench/online.py --lag-s 0   # full iSAM2 instead of the fixed-lag smoother ([online] lag_s, 15 s)
    python experiments/bench/online.py --relinearize-skip 5   # a relinearisation check every 5 updates (default: none)
    python experiments/bench/online.py --block-size 4096 --lookahead-s 0.01   # other streaming settings
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from fgslam.backend.solve import solve_batch  # noqa: E402
from fgslam.cli.main import main as fgslam_main  # noqa: E402
from fgslam.errors import FgslamError  # noqa: E402
from fgslam.online.run import rss_mb, run_online  # noqa: E402
from fgslam.runner import load_run_config  # noqa: E402
from fgslam.sim import bank_digest  # noqa: E402
from fgslam.online.session import OnlineSession  # noqa: E402
from fgslam.online.source import OdometryStream  # noqa: E402
from fgslam.tools.csvtable import read_table  # noqa: E402
from fgslam.tools.dataset import _load_arrivals, load_dataset, replace, save_arrivals  # noqa: E402
from frontend.chirps import waveform  # noqa: E402
from frontend.stream import Arrival  # noqa: E402
from fgslam.tools.results import read_tum  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
#: a look-ahead this long means: whole search windows plus a chirp length ('--lookahead-s none')
WHOLE_WINDOW_S = 1.0
LONG = Path(f"/tmp/fgslam-online-10min-bank-{bank_digest()}")  # one per chirp-bank design
TARGETS = {"end to end median (ms)": 20.0, "end to end p95 (ms)": 50.0, "speed (x real time)": 50.0,
           "online vs batch, max pose (m)": 0.01}


def long_recording() -> Path:
    """The cached 10-minute simulation (about a minute to make on first use)."""
    if not (LONG / "dataset.toml").is_file():
        print(f"simulating {LONG} (600 s, seed 5) ...", file=sys.stderr)
        if fgslam_main(["-q", "simulate", str(LONG), "--seed", "5", "--duration-s", "600", "--no-progress"]):
            raise SystemExit("simulation failed")
    return LONG


def _config(lag_s: float | None, block_size: int | None = None, lookahead_s: float = -1.0,
            relinearize_skip: int | None = None) -> dict:
    """The default run configuration with the benchmark's settings, validated as a config file's
    (``ConfigError`` for a bad value)."""
    doc: dict = {"isam2": {"progress": False}, "online": {}}
    if lag_s is not None:
        doc["online"]["lag_s"] = lag_s
    if relinearize_skip is not None:
        doc["online"]["relinearize_skip"] = relinearize_skip
    if block_size is not None:
        doc["online"]["block_size"] = block_size
    if lookahead_s >= 0:
        doc["frontend"] = {"lookahead_s": lookahead_s}
    return load_run_config(doc, "command line")


def _stats(x: list[float]) -> dict:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max()), "n": len(x)}


def _compare(ds, arrivals, cfg, t_s: np.ndarray, xyz: np.ndarray, speakers: dict) -> dict:
    """Online final estimate against a batch solve of the same arrivals."""
    batch = solve_batch(replace(ds, arrivals=arrivals), cfg)
    assert np.allclose(t_s, batch.t_s, atol=1e-5)
    diff = np.linalg.norm(xyz[:, :ds.dimension] - batch.position_m, axis=1)
    worst = int(np.argmax(diff))
    if ds.truth.trajectory is not None:  # which of the two is off at the worst pose
        tr = ds.truth.trajectory
        truth = np.array([np.interp(t_s[worst], tr.t_s, tr.position_m[:, a]) for a in range(ds.dimension)])
        print(f"worst pose: t {t_s[worst]:.2f} s, online {np.linalg.norm(xyz[worst, :ds.dimension] - truth):.3f} m "
              f"and batch {np.linalg.norm(batch.position_m[worst] - truth):.3f} m from truth; "
              f"{int(np.sum(diff > 0.01))} poses differ by > 1 cm", file=sys.stderr)
    return {"vs_batch_max_m": float(diff.max()), "vs_batch_median_m": float(np.median(diff)),
            "vs_batch_speakers_m": max(float(np.linalg.norm(p - batch.speakers[s])) for s, p in speakers.items())}


def _memory(rss_mb: list, bootstrap_rounds: int) -> dict:
    rss = np.array(rss_mb, dtype=float)
    after = rss[rss[:, 2] > bootstrap_rounds] if len(rss) else rss
    if len(after) < 2:
        return {"rss_first_mb": float("nan"), "rss_last_mb": float("nan"), "rss_per_1000_rounds_mb": float("nan")}
    return {"rss_first_mb": float(after[0, 1]), "rss_last_mb": float(after[-1, 1]),
            "rss_per_1000_rounds_mb": float((after[-1, 1] - after[0, 1]) / max(1, after[-1, 2] - after[0, 2]) * 1000)}


def bench(path: Path, speed: float | None, cfg: dict) -> dict:
    """End to end: recording -> streaming frontend -> session -> results, then the batch comparison."""
    ds = load_dataset(path)
    events: list[tuple[float, float]] = []  # (processing ms, stream delay s) per pose update
    with tempfile.TemporaryDirectory(prefix="fgslam-bench-online-") as out:
        metrics = run_online(ds, out, cfg, speed=speed,
                             listeners=[lambda ev: events.append((ev.latency_ms, ev.delay_s))])
        t_s, xyz = read_tum(Path(out) / "trajectory.tum")
        arrivals = _load_arrivals(Path(out) / "arrivals.csv", "arrivals.csv", ds.speaker_ids, True)
        shutil.copyfile(Path(out) / "arrivals.csv", _arrivals_cache(path))
        axes = ["x_m", "y_m", "z_m"][:ds.dimension]
        tab = read_table(Path(out) / "speakers.csv", "speakers.csv", {"speaker": "str", **{a: "float" for a in axes}},
                         ["speaker", *axes])
    speakers = {sid: np.array([tab.columns[a][i] for a in axes]) for i, sid in enumerate(tab.columns["speaker"])}
    on = metrics["info"]["online"]
    tracked = events[len(events) - on["latency_ms"]["n"]:]  # the rounds after the bootstrap
    return {"mode": "end to end", "dataset": ds.name, "stream_s": on["stream_s"],
            "end_to_end": _stats([lat + 1e3 * delay for lat, delay in tracked]),
            "block_size": cfg["online"].block_size, "lookahead_s": cfg["frontend"].lookahead_s,
            "rounds": metrics["info"]["n_rounds"], "latency": on["latency_ms"], "session": on["session_ms"],
            "delay": on["stream_delay_ms"], "bootstrap_ms": on["bootstrap_latency_ms"], "speed_x": on["speed_x"],
            "rmse_m": metrics.get("trajectory", {}).get("rmse_m"), "rebootstraps": metrics["info"]["rebootstraps"],
            "polish": metrics["info"].get("final_polish") or {}, **_solver(metrics["info"]),
            "lag_s": cfg["online"].lag_s, **_memory(on["rss_mb"], metrics["info"]["bootstrap_rounds"]),
            **_compare(ds, arrivals, cfg, t_s, xyz, speakers)}


def _solver(info: dict) -> dict:
    """The estimator's two largest parts per round: the iSAM2 update (median, p95, mean, ms) and the tracker's
    work before it (prediction, factors, values: median ms)."""
    u = np.asarray(info.get("update_times_s") or [np.nan]) * 1e3
    return {"update": {"median": float(np.median(u)), "p95": float(np.percentile(u, 95)), "mean": float(u.mean())},
            "predict_ms": info.get("predict_ms_median", float("nan"))}


def _arrivals_cache(path: Path) -> Path:
    return Path(f"/tmp/fgslam-online-arrivals-{path.name}.csv")


def replay(path: Path, cfg: dict) -> dict:
    """Estimator only: the streamed arrivals of an earlier end-to-end run fed round by round to the session."""
    ds = load_dataset(path)
    cache = _arrivals_cache(path)
    if not cache.is_file():
        from frontend.pipeline import detect  # same arrivals as the streaming detector

        save_arrivals(detect(ds, progress=False), ds.speaker_ids, cache)
    arr = _load_arrivals(cache, cache.name, ds.speaker_ids, True)
    chirp_s = max(len(waveform(s.chirp, ds.audio.fs_hz, ds.root)) for s in ds.speakers) / ds.audio.fs_hz
    out_s = cfg["frontend"].lookahead_s + cfg["online"].block_size / 2 / ds.audio.fs_hz
    session = OnlineSession(ds, cfg, OdometryStream(ds.odometry) if ds.odometry is not None else None)
    bounds = np.searchsorted(arr.round, np.unique(arr.round))
    latency, cpu, rss = [], [], []
    t0 = time.perf_counter()
    for a, b in zip(bounds, list(bounds[1:]) + [len(arr)]):
        group = [Arrival(int(arr.round[m]), int(arr.speaker[m]), float(arr.t_s[m]), float(arr.snr_db[m]), 1.0, 0.0)
                 for m in range(a, b)]
        tracking = session.tracking
        tic, tic_cpu = time.perf_counter(), time.process_time()
        # stream time when the round is out: the chirp + the look-ahead + half a block
        session.add_round(group, float(arr.t_s[a:b].max()) + chirp_s + out_s)
        if tracking:
            latency.append(1e3 * (time.perf_counter() - tic))
            cpu.append(1e3 * (time.process_time() - tic_cpu))
        if len(latency) % 300 == 1:
            rss.append((float(arr.t_s[a]), rss_mb() or 0.0, session.n_rounds))
    wall = time.perf_counter() - t0
    est = session.estimate()
    lat = np.array(latency)
    stats = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)), "max": float(lat.max()),
             "n": len(lat)}
    c = np.array(cpu)
    cpu_stats = {"median": float(np.median(c)), "p95": float(np.percentile(c, 95)), "max": float(c.max()),
                 "n": len(c)}
    stream_s = float(arr.t_s.max())
    return {"mode": "estimator only (replayed arrivals)", "dataset": ds.name, "stream_s": stream_s,
            "rounds": est.info["n_rounds"], "latency": stats, "session": cpu_stats, "delay": None,
            "bootstrap_ms": 1e3 * session.bootstrap_s, "speed_x": stream_s / wall, "rmse_m": None,
            "polish": est.info.get("final_polish") or {}, **_solver(est.info),
            "rebootstraps": session.rebootstraps, "lag_s": cfg["online"].lag_s,
            **_memory(rss, est.info["bootstrap_rounds"]),
            **_compare(ds, arr, cfg, est.t_s, est.position_m, est.speakers),
            "latency_per_1000": [float(np.median(lat[i:i + 1000])) for i in range(0, len(lat), 1000)],
            "cpu_per_1000": [float(np.median(c[i:i + 1000])) for i in range(0, len(c), 1000)]}


def table(r: dict) -> str:
    lat, ses, dly = r["latency"], r["session"], r["delay"] or {"median": float("nan"), "p95": float("nan")}
    rows = [
        ("mode", r["mode"], f"lag {r['lag_s']:g} s" if r["lag_s"] else "full iSAM2"),
        ("dataset", r["dataset"], ""),
        ("stream (s) / rounds", f"{r['stream_s']:.0f} / {r['rounds']}", ""),
    ]
    if "end_to_end" in r:
        e2e = r["end_to_end"]
        ahead = "whole window" if r["lookahead_s"] >= WHOLE_WINDOW_S else f"{1e3 * r['lookahead_s']:g}"
        rows += [
            ("block (samples) / lookahead (ms)", f"{r['block_size']} / {ahead}", ""),
            ("end to end median (ms)", f"{e2e['median']:.1f}", f"<= {TARGETS['end to end median (ms)']:g}"),
            ("end to end p95 (ms)", f"{e2e['p95']:.1f}", f"<= {TARGETS['end to end p95 (ms)']:g}"),
            ("end to end max (ms)", f"{e2e['max']:.1f}", "(last chirp sample -> pose)"),
        ]
    rows += [
        ("processing median / p95 / max (ms)" if r["delay"] else "latency median / p95 / max (ms)",
         f"{lat['median']:.1f} / {lat['p95']:.1f} / {lat['max']:.1f}", "(block in -> pose out)"),
        ("  estimator part median / p95 / max (ms)" if r["delay"] else "  CPU time median / p95 / max (ms)",
         f"{ses['median']:.1f} / {ses['p95']:.1f} / {ses['max']:.1f}", ""),
        ("  iSAM2 update median / p95 / mean (ms)",
         f"{r['update']['median']:.2f} / {r['update']['p95']:.2f} / {r['update']['mean']:.2f}",
         "(p95: chunks leaving the lag; relinearisation checks, if on)"),
        ("  prediction and factors, median (ms)", f"{r['predict_ms']:.2f}", "(the tracker's work before the update)"),
        ("bootstrap round latency (ms)", f"{r['bootstrap_ms']:.0f}", ""),
        ("stream delay median / p95 (ms)", f"{dly['median']:.1f} / {dly['p95']:.1f}", "(look-ahead + block fill)"),
        ("speed (x real time)", f"{r['speed_x']:.1f}", f">= {TARGETS['speed (x real time)']:g}"),
        ("RSS after bootstrap / at end (MB)", f"{r['rss_first_mb']:.0f} / {r['rss_last_mb']:.0f}",
         "" if np.isfinite(r["rss_first_mb"]) else "(too short: RSS is sampled every 30 s of stream)"),
        ("RSS growth per 1000 rounds (MB)", f"{r['rss_per_1000_rounds_mb']:.1f}", "(graph only)"),
        ("online vs batch, max pose (m)", f"{r['vs_batch_max_m']:.4f}",
         f"<= {TARGETS['online vs batch, max pose (m)']:g}"),
        ("online vs batch, median pose (m)", f"{r['vs_batch_median_m']:.4f}", ""),
        ("online vs batch, max speaker (m)", f"{r['vs_batch_speakers_m']:.4f}", ""),
        ("iSAM2 alone vs final, max / median pose (m)",
         f"{r['polish'].get('moved_max_m', float('nan')):.4f} / {r['polish'].get('moved_median_m', float('nan')):.4f}",
         "(moved by the final batch polish)"),
        ("final batch polish (s)", f"{r['polish'].get('s', float('nan')):.2f}", ""),
        ("trajectory RMSE vs truth (m)", f"{r['rmse_m']:.4f}" if r["rmse_m"] is not None else "-", ""),
        ("iSAM2 re-bootstraps", str(r["rebootstraps"]), ""),
    ]
    if "latency_per_1000" in r:
        rows.append(("latency median per 1000 rounds (ms)", " ".join(f"{v:.1f}" for v in r["latency_per_1000"]), ""))
        rows.append(("CPU median per 1000 rounds (ms)", " ".join(f"{v:.1f}" for v in r["cpu_per_1000"]), ""))
    w = max(len(a) for a, _, _ in rows)
    return "\n".join(f"{a:<{w}}  {b:>16}  {c}" for a, b, c in rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the bundled 30 s room2d sample instead of 10 minutes")
    ap.add_argument("--realtime", action="store_true", help="pace at real time instead of --speed max")
    ap.add_argument("--lag-s", type=float, default=None,
                    help="[online] lag_s: > 0 = fixed-lag smoother of that lag (default: the config default, 15 s), "
                         "0 = full iSAM2")
    ap.add_argument("--relinearize-skip", type=int, default=None,
                    help="[online] relinearize_skip: a relinearisation check every this many updates "
                         "(default: the config default, 0 = none while streaming with a fixed lag)")
    ap.add_argument("--block-size", type=int, default=512, help="samples per audio block (default 512)")
    ap.add_argument("--lookahead-s", type=lambda v: WHOLE_WINDOW_S if v.lower() == "none" else float(v), default=-1.0,
                    help="[frontend] lookahead_s, s ('none': whole search windows; default: the config default)")
    ap.add_argument("--replay", action="store_true",
                    help="estimator only: replay the streamed arrivals of an earlier run (or batch-detected ones)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run this many times (this machine's runs spread by several percent): the table of the "
                         "last run, then the speed of each")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat {args.repeat}: expected at least 1 run")
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        # refused before the minute of simulation
        cfg = _config(args.lag_s, args.block_size, args.lookahead_s, args.relinearize_skip)
    except FgslamError as exc:
        ap.error(str(exc))
    path = REPO / "data" / "room2d" if args.quick else long_recording()
    speeds = []
    for _ in range(args.repeat):
        result = replay(path, cfg) if args.replay else bench(path, 1.0 if args.realtime else None, cfg)
        speeds.append(result["speed_x"])
    print(table(result))
    if args.repeat > 1:
        print(f"speed of each run (x real time): {', '.join(f'{v:.1f}' for v in speeds)}; "
              f"median {np.median(speeds):.1f}, min {min(speeds):.1f}")


if __name__ == "__main__":
    main()
