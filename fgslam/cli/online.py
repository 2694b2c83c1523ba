"""``fgslam online DATASET --out DIR``: play a recording (or a sound card) as a stream, a pose per round."""

from __future__ import annotations

import argparse
import math
import logging
import sys

from fgslam.cli import out_path
from fgslam.errors import ConfigError

log = logging.getLogger(__name__)

EXIT_INTERRUPTED = 130


def _speed(text: str) -> float | None:
    if text in ("max", "inf"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}', expected 'max' or a positive factor (1 = real time)") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"'{text}', expected 'max' or a positive factor (1 = real time)")
    return value


def _device(text: str) -> int | str:
    return int(text) if text.isdigit() else text


def add_parser(sub) -> None:
    p = sub.add_parser(
        "online", help="online mode: stream the audio through the frontend, update iSAM2 per round",
        description="Play DATASET's recording as a stream of audio blocks (paced at real time, or as fast as "
                    "possible with --speed max), or listen to a sound card (--input), through the streaming "
                    "frontend; update the factor graph with iSAM2 as each emission round completes. A status "
                    "line shows round, position, speakers with sigma and latency. At the end, or on Ctrl-C, "
                    "the results of 'fgslam run' are written to DIR (plus arrivals.csv).")
    p.add_argument("dataset", metavar="DATASET",
                   help="dataset folder; with --input only its dataset.toml is used (chirps, schedule, speakers)")
    p.add_argument("--out", metavar="DIR", type=out_path, required=True, help="results folder")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="FACTOR",
                   help="pacing of a recording: 1 = real time (default), 'max' = as fast as possible")
    p.add_argument("--input", type=_device, default=None, metavar="DEVICE",
                   help="live input: sounddevice device index or name substring (needs: pip install "
                        "'fgslam[live]'); list devices with 'python -m sounddevice'")
    p.add_argument("--fs-hz", type=float, default=None, help="sample rate of --input, Hz (default 48000)")
    p.add_argument("--channel", type=int, default=None,
                   help="0-based input channel of the microphone for --input (default 0)")
    p.add_argument("--no-odometry", action="store_true", help="do not feed odometry.csv")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML run configuration ([frontend], [graph], [init], [isam2], [online] sections)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax for the value); repeatable, "
                        "e.g. --set online.lag_s=10")
    status = p.add_mutually_exclusive_group()
    status.add_argument("--status", dest="status", action="store_true", default=None,
                        help="show the status line even when stderr is not a terminal")
    status.add_argument("--no-status", dest="status", action="store_false", help="no status line")
    p.add_argument("--view", action="store_true", help="live plot of track and speakers (matplotlib window)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fgslam.online.run import StatusLine, run_online
    from fgslam.cli.run import apply_overrides
    from fgslam.config import read_toml
    from fgslam.online.source import SoundDeviceSource, load_description
    from fgslam.runner import load_run_config
    from fgslam.tools.dataset import load_dataset

    sections = load_run_config(apply_overrides(read_toml(args.config) if args.config else {}, args.overrides),
                               args.config or "--set")
    listeners = []
    source = None
    if args.input is not None:
        ds = load_description(args.dataset)
        ds.emission.first_s = None  # the live recording clock starts now: no rough first emission
        channel = args.channel if args.channel is not None else 0
        fs_hz = 48000.0 if args.fs_hz is None else args.fs_hz
        if not (math.isfinite(fs_hz) and fs_hz >= 8000):
            raise ConfigError(f"--fs-hz {fs_hz:g}: expected the sound card's sample rate, 8000 Hz or more")
        source = SoundDeviceSource(args.input, fs_hz, sections["online"].block_size, channel)
        source.check()  # sounddevice installed, the device and channel there: before anything is said or built
    else:
        for flag, value, instead in (("--channel", args.channel, "key 'audio.channel' in dataset.toml"),
                                     ("--fs-hz", args.fs_hz, "the audio file's own rate")):
            if value is not None:
                raise ConfigError(f"{flag} is for --input; a recording's is {instead}")
        ds = load_dataset(args.dataset)
    show = sys.stderr.isatty() if args.status is None else args.status
    line = StatusLine(sys.stderr, sections["online"].status_interval_s, sections["online"].sigma_interval_s) \
        if show else None
    if line is not None:
        listeners.append(line)
    if args.view:
        from fgslam.online.view import LiveView

        listeners.append(LiveView(ds))
    try:
        metrics = run_online(ds, args.out, sections, source=source, speed=args.speed,
                             use_odometry=not args.no_odometry, listeners=listeners)
    finally:
        if line is not None:
            line.close()
    online = metrics["info"]["online"]
    lat = online["latency_ms"]
    if lat.get("n"):
        log.info("%s: %d rounds, latency median %.1f ms, p95 %.1f ms, max %.1f ms; %.1fx real time",
                 args.out, metrics["info"].get("n_rounds", 0), lat["median"], lat["p95"], lat["max"],
                 online["speed_x"] or 0.0)
    if online["interrupted"]:
        print(f"fgslam online: interrupted, results so far written to {args.out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0
