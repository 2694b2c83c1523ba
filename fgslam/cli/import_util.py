"""``fgslam import util FLIGHT.csv --anchors ANCHORS.npz --out DATASET``: a UTIL UWB-TDOA flight as a dataset."""

from __future__ import annotations

import argparse
import math

from fgslam.cli import out_path
from fgslam.errors import ConfigError
from fgslam.tools.util_import import TAG_LEVER_ARM_M, import_util


def add_parser(sub) -> None:
    p = sub.add_parser("import", help="convert data from other sources into a dataset",
                       description="Convert data recorded elsewhere into the fgslam dataset format.")
    kinds = p.add_subparsers(dest="source", metavar="SOURCE", required=True)
    u = kinds.add_parser("util", help="a UTIL UWB-TDOA flight (release CSV layout)",
                         description="Convert one UTIL flight CSV into a 3D dataset: tdoa.csv, the anchors as "
                                     "speakers A0..A7 with known positions, the tag position (Vicon pose with "
                                     "the lever arm applied) as groundtruth/trajectory.csv, the IMU streams "
                                     "in the extra file imu.csv and the downward laser range in tof.csv. "
                                     "See docs/util.md.")
    u.add_argument("flight", metavar="FLIGHT.csv", help="UTIL flight CSV")
    u.add_argument("--anchors", metavar="ANCHORS.npz", required=True,
                   help="anchor positions: .npz with 'an_pos' (K x 3, m), row i = anchor id i")
    u.add_argument("--out", metavar="DATASET", type=out_path, required=True, help="output dataset folder (new or empty)")
    u.add_argument("--unknown-anchors", metavar="IDS", default="",
                   help="comma-separated anchor ids to declare position-less, e.g. 4,5,6,7 (for mapping; "
                        "their truth stays in groundtruth/speakers.csv)")
    u.add_argument("--lever-arm-m", metavar="X,Y,Z", default=",".join(str(v) for v in TAG_LEVER_ARM_M),
                   help="tag position in the body frame, m (default: %(default)s)")
    u.add_argument("--name", help="dataset name (default: the flight file's stem)")
    u.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder (one holding dataset.toml)")
    u.set_defaults(func=run)


def _numbers(text: str, what: str, kind: type) -> tuple:
    try:
        return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"{what} = '{text}', expected comma-separated {kind.__name__} values") from None


def run(args: argparse.Namespace) -> int:
    lever = _numbers(args.lever_arm_m, "--lever-arm-m", float)
    if len(lever) != 3 or not all(math.isfinite(v) for v in lever):
        raise ConfigError(f"--lever-arm-m = '{args.lever_arm_m}', expected 3 finite numbers x,y,z in m")
    import_util(args.flight, args.anchors, args.out, unknown_anchors=_numbers(args.unknown_anchors,
                "--unknown-anchors", int), lever_arm_m=lever, name=args.name, overwrite=args.overwrite)
    return 0
