"""``fgslam simulate OUT``: a simulated recording as a dataset folder.

Every scenario field is a flag (``room_m`` -> ``--room-m``); ``--scenario FILE``
reads the same keys from a TOML file; flags override the file.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing

from fgslam.cli import out_path
from fgslam.config import read_toml, section_from_dict
from fgslam.sim import Scenario, simulate
from fgslam.sim.scenario import scenario_fields


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a recording (room acoustics, moving microphone, odometry)",
                       description="Simulate a recording of chirping speakers in a shoebox room (pyroomacoustics "
                                   "image sources) heard by a moving microphone, and write it as a dataset folder "
                                   "OUT: audio.flac, dataset.toml, odometry.csv and groundtruth/. "
                                   "Deterministic for a given --seed.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("out", metavar="OUT", type=out_path, help="new dataset folder to write (must not exist, or be empty)")
    p.add_argument("--scenario", metavar="FILE", help="TOML file with scenario keys (same names as the options, "
                                                      "with underscores); options given here override it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    hints = typing.get_type_hints(Scenario)
    for f in scenario_fields():
        hint = hints[f.name]
        kw: dict = {"help": f.metadata["help"], "dest": f.name, "default": argparse.SUPPRESS}
        origin = typing.get_origin(hint)
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is typing.Literal:
            kw.update(type=int, choices=typing.get_args(hint))
        elif origin is list:
            inner = typing.get_args(hint)[0]
            if typing.get_origin(inner) is list:
                kw.update(type=_point, nargs="+", metavar="X,Y,Z")
            else:  # a fixed count (room x, y, z; band low, high): a positional after it is not swallowed
                kw.update(type=float, nargs=len(f.default_factory()) or "+", metavar="V")
        else:
            base = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
            kw["type"] = base[0]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if "(default:" not in kw["help"]:  # (a field may say what its None means)
            kw["help"] += f" (default: {default})"
        p.add_argument(_flag(f.name), **kw)
    p.set_defaults(func=run)


def _point(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not X,Y,Z in m") from None


def run(args: argparse.Namespace) -> int:
    doc = read_toml(args.scenario) if args.scenario else {}
    names = {f.name for f in scenario_fields()}
    doc.update({k: v for k, v in vars(args).items() if k in names})
    scenario = section_from_dict(Scenario, doc, args.scenario or "scenario")
    simulate(scenario, args.out, progress=not args.no_progress)
    return 0
