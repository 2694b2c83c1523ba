"""Benchmark of the audio frontend on simulated rooms.

Grid: RT60 0.15 / 0.3 / 0.5 s x in-band SNR 20 / 10 / 5 / 0 dB x 4 speakers
(6 m x 4.5 m x 3 m room) and 6 speakers (8 m x 6 m x 3 m hall). For each
dataset: detection rate, median and 95th-percentile absolute range error
(m, |t - t_true| * c) against ``groundtruth/arrivals.csv``, share of errors
over 10 cm, and speed as multiples of real time in CPU time (``time.process_time``,
one thread; batch includes the set-up and reading the FLAC file, streaming the set-up
and feeding 4096-sample blocks from memory; "read x" is reading the file alone, which
batch includes and streaming does not; the set-up's filter bank is built once per chirp
bank and process, in the first row of each speaker count: ``MatchedFilterBank.shared``).

Simulated datasets are cached in /tmp/fgslam-bench-cache/bank-<digest of the chirp bank design>.

    python experiments/bench/frontend.py            # full grid, 30 s recordings
    python experiments/bench/frontend.py --quick    # RT60 0.3 / 0.5, SNR 5 dB, 20 s
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: CPU time = time on one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# this script is called frontend.py: keep its folder off the path so 'frontend' is the package
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402

from fgslam.sim import Scenario, bank_digest, simulate  # noqa: E402
from fgslam.tools.dataset import Arrivals, load_dataset  # noqa: E402
from frontend.pipeline import FrontendConfig, detect, to_arrivals  # noqa: E402
from frontend.stream import StreamingDetector  # noqa: E402

#: one folder per chirp-bank design, so a changed design is simulated anew
CACHE = Path("/tmp/fgslam-bench-cache") / f"bank-{bank_digest()}"
ROOMS = {4: [6.0, 4.5, 3.0], 6: [8.0, 6.0, 3.0]}
PERIOD_S = Scenario.period_s  #: the simulator's emission period (0.1 s); --period-s for others
TARGETS = "targets (RT60 <= 0.5 s, SNR >= 5 dB): detection >= 99 %, median <= 5 mm, p95 <= 2 cm, >10 cm <= 0.5 %"


def dataset(rt60_s: float, snr_db: float, n_speakers: int, duration_s: float, seed: int,
            period_s: float = PERIOD_S, directivity: float = 0.0) -> Path:
    """The cached simulated dataset for one grid cell (simulated on first use)."""
    name = f"fe_rt{rt60_s:g}_snr{snr_db:g}_n{n_speakers}_d{duration_s:g}_s{seed}"
    path = CACHE / (name + ("" if period_s == PERIOD_S else f"_p{period_s:g}") + (f"_a{directivity:g}" if directivity else ""))
    if not (path / "dataset.toml").is_file():
        sc = Scenario(seed=seed, rt60_s=rt60_s, snr_db=snr_db, speakers=n_speakers, room_m=ROOMS[n_speakers],
                      duration_s=duration_s, latency_ms=1.0, period_s=period_s, speaker_directivity=directivity)
        simulate(sc, path, progress=False)
    return path


def score(ds, arr) -> dict:
    """Detection rate and range errors (m) of ``arr`` against the dataset's true arrivals."""
    gt = ds.truth.arrivals
    n = len(ds.speakers)
    truth = dict(zip(gt.round * n + gt.speaker, gt.t_s))
    found = dict(zip(arr.round * n + arr.speaker, arr.t_s))
    common = [k for k in truth if k in found]
    err_m = np.abs(np.array([found[k] - truth[k] for k in common])) * ds.speed_of_sound_mps
    return {"detected": len(common) / len(truth), "spurious": len(set(found) - set(truth)),
            "median_m": float(np.median(err_m)) if len(err_m) else np.nan,
            "p95_m": float(np.percentile(err_m, 95)) if len(err_m) else np.nan,
            "over_10cm": float(np.mean(err_m > 0.10)) if len(err_m) else np.nan, "n": len(truth)}


def stream_speed(ds, cfg: FrontendConfig, block: int = 4096) -> tuple[float, Arrivals, float]:
    """Real-time factors of the streaming detector fed ``block`` samples from memory, its arrivals, and the
    real-time factor of reading (decoding) the audio file alone."""
    t0 = time.process_time()
    x = ds.audio.read()
    read_x = len(x) / ds.audio.fs_hz / (time.process_time() - t0)
    t0 = time.process_time()
    det = StreamingDetector(ds, ds.audio.fs_hz, cfg)
    found = []
    for s in range(0, len(x), block):
        found += det.push(x[s:s + block])
    found += det.flush()
    dt = time.process_time() - t0
    return len(x) / ds.audio.fs_hz / dt, to_arrivals(found), read_x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small subset (RT60 0.3/0.5, SNR 5 dB, 20 s)")
    ap.add_argument("--duration-s", type=float, default=None, help="recording length (default 30, quick 20)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--period-s", type=float, default=PERIOD_S,
                    help="emission period of the simulated recordings (default %(default)g s); with a period "
                         "short against RT60 the previous rounds' echoes of the same chirps limit the timing "
                         "(docs/frontend.md, 'Echoes of earlier rounds')")
    ap.add_argument("--speaker-directivity", type=float, default=0.0, metavar="A",
                    help="simulated speakers' first-order pattern (1 - A) + A cos(angle): 0 omni (default), 0.5 "
                         "cardioid (docs/frontend.md, 'Echoes of the wall behind a speaker')")
    args = ap.parse_args()
    rt60s, snrs = ((0.3, 0.5), (5.0,)) if args.quick else ((0.15, 0.3, 0.5), (20.0, 10.0, 5.0, 0.0))
    duration_s = args.duration_s or (20.0 if args.quick else 30.0)
    cfg = FrontendConfig()
    print(f"{duration_s:g} s recordings, emission period {args.period_s:g} s, seed {args.seed}"
          + (f", speaker directivity {args.speaker_directivity:g}" if args.speaker_directivity else ""))
    print(f"{'spk':>3} {'RT60':>5} {'SNR':>4} {'det %':>7} {'med mm':>7} {'p95 mm':>7} {'>10cm %':>7} "
          f"{'batch x':>8} {'stream x':>8} {'|s-b| us':>8} {'read x':>7}")
    for n in (4, 6):
        for rt in rt60s:
            for snr in snrs:
                ds = load_dataset(dataset(rt, snr, n, duration_s, args.seed, args.period_s,
                                          args.speaker_directivity))
                t0 = time.process_time()
                arr = detect(ds, cfg, progress=False)
                batch_x = ds.audio.duration_s / (time.process_time() - t0)
                stream_x, arr_s, read_x = stream_speed(ds, cfg)
                same = len(arr_s) == len(arr) and np.array_equal(arr_s.round, arr.round) \
                    and np.array_equal(arr_s.speaker, arr.speaker)
                diff_us = float(np.max(np.abs(arr_s.t_s - arr.t_s))) * 1e6 if same and len(arr) else np.inf
                s = score(ds, arr)
                print(f"{n:>3} {rt:>5.2f} {snr:>4.0f} {100 * s['detected']:>7.2f} {1e3 * s['median_m']:>7.2f} "
                      f"{1e3 * s['p95_m']:>7.2f} {100 * s['over_10cm']:>7.2f} {batch_x:>8.0f} {stream_x:>8.0f} "
                      f"{diff_us:>8.3f} {read_x:>7.0f}", flush=True)
    print(TARGETS)


if __name__ == "__main__":
    main()
