"""``fgslam chirps N OUT``: the chirp bank of a deployment as playback files, and the recording's dataset.toml."""

from __future__ import annotations

import argparse
import inspect
import logging

from fgslam.cli import out_path
from fgslam.tools.chirpkit import PLAY_ALL, write_kit
from frontend.chirps import DESIGNS

log = logging.getLogger(__name__)
_D = {k: p.default for k, p in inspect.signature(write_kit).parameters.items()}  # (the defaults live there)


def _ids(text: str) -> list[str]:
    return [s.strip() for s in text.split(",")]


def add_parser(sub) -> None:
    p = sub.add_parser("chirps", help="design the speakers' chirps and write the files to play, for a real setup",
                       description="Design a low-cross-talk chirp bank for N speakers and write into the new "
                                   f"folder OUT: {PLAY_ALL} (one channel per speaker), play_<id>.wav (one file "
                                   "per speaker) and the dataset.toml of the recording to come. Play the tracks "
                                   "together, record the microphone into OUT/audio.flac, add the speaker "
                                   "positions you know, then 'fgslam run OUT' (or, live, 'fgslam online OUT --input DEVICE'). Design rules: period >= RT60 / 2, "
                                   "at least ~1.5 kHz of sweep per chirp, and speakers about 1 m or more from "
                                   "the floor and the ceiling (docs/frontend.md, 'Known limits').",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("speakers", metavar="N", type=int, help="number of speakers")
    p.add_argument("out", metavar="OUT", type=out_path, help="new folder to write (must not exist, or be empty)")
    p.add_argument("--band-hz", type=float, nargs=2, default=list(_D["band_hz"]), metavar=("LOW", "HIGH"),
                   help="band shared by the bank, Hz")
    p.add_argument("--chirp-s", type=float, default=_D["chirp_s"], help="chirp length, s")
    p.add_argument("--taper", type=float, default=_D["taper"], help="Tukey window fraction of each chirp, 0..1")
    p.add_argument("--design", choices=DESIGNS, default=_D["design"],
                   help="disjoint sub-bands, or up- and down-sweeps sharing sub-bands (docs/frontend.md)")
    p.add_argument("--period-s", type=float, default=_D["period_s"], help="emission period, s")
    p.add_argument("--fs-hz", type=int, default=_D["fs_hz"], help="sample rate of the playback (record at the same)")
    p.add_argument("--loop-s", type=float, default=_D["loop_s"],
                   help="length of the playback files, s (whole periods: they loop without a seam)")
    p.add_argument("--level", type=float, default=_D["level"], help="peak level of each track, fraction of full scale")
    p.add_argument("--dimension", type=int, choices=(2, 3), default=_D["dimension"], help="dimension written to dataset.toml")
    p.add_argument("--ids", type=_ids, default=None, metavar="ID,ID,...", help="speaker ids (default S1..SN)")
    p.add_argument("--rt60-s", type=float, default=None,
                   help="the room's reverberation time, if known: warns when the period is below RT60 / 2")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    kit = write_kit(args.out, args.speakers, tuple(args.band_hz), args.chirp_s, args.taper, args.design,
                    args.fs_hz, args.period_s, args.loop_s, args.level, args.dimension, args.ids, args.rt60_s)
    print(f"{'speaker':<10} {'f0 Hz':>9} {'f1 Hz':>9}")
    for sid, c in zip(kit.ids, kit.chirps):
        print(f"{sid:<10} {c.f0_hz:>9.1f} {c.f1_hz:>9.1f}")
    print(f"worst cross-talk {kit.worst_cross_talk_db:.1f} dB; {kit.n_periods} periods of {args.period_s:g} s; "
          f"written to {kit.out}")
    return 0
