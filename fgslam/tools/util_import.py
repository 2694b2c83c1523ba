"""Import a UTIL UWB-TDOA flight (release CSV layout) into an fgslam dataset.

The UTIL dataset (Zhao et al., IJRR 2024) logs a Crazyflie's UWB tag measuring
range differences between 8 fixed anchors. The maths is that of acoustic TDOA
with anchors as speakers and the tag as microphone, so a flight becomes a 3D
dataset with ``tdoa.csv``, the anchors as speakers with known positions, and the
tag position (Vicon pose with the lever arm applied) as ground truth.

The flight CSV has one header row and independent streams side by side, each
padded with ``nan`` after it ends:
``t_tdoa, idA, idB, tdoa_meas`` (s, -, -, m; ``tdoa_meas = |p - a_B| - |p - a_A|``),
``t_acc, acc_x..z`` (g), ``t_gyro, gyro_x..z`` (deg/s), ``t_pose, pose_x..z,
pose_qx, pose_qy, pose_qz, pose_qw`` (Vicon body pose), ``t_tof, tof`` (m, downward
laser range, kept in an extra file), and further streams (flow, baro) that are not imported. See ``docs/util.md``.
"""

from __future__ import annotations

import io
import logging
import shutil
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fgslam.errors import DatasetError
from fgslam.tools.atomic import atomic_dir
from fgslam.tools.csvtable import write_table
from fgslam.tools.dataset import Dataset, GroundTruth, Speaker, Tdoa, Track, save_dataset

log = logging.getLogger(__name__)

#: UWB tag position in the vehicle body frame, m (UTIL README)
TAG_LEVER_ARM_M = (-0.01245, 0.00127, 0.0908)
#: the flight part is scored: true tag height above this, m (README of the UTIL data)
FLIGHT_MIN_HEIGHT_M = 0.3
#: extra file holding the IMU streams (not part of the dataset format; the loader ignores it)
IMU_FILE = "imu.csv"
#: extra file holding the downward laser range (ToF) stream: ``t_s, range_m`` (the loader ignores it)
TOF_FILE = "tof.csv"
GRAVITY_MPS2 = 9.80665

TDOA_COLS = ("t_tdoa", "idA", "idB", "tdoa_meas")
POSE_COLS = ("t_pose", "pose_x", "pose_y", "pose_z", "pose_qx", "pose_qy", "pose_qz", "pose_qw")
ACC_COLS = ("t_acc", "acc_x", "acc_y", "acc_z")
GYRO_COLS = ("t_gyro", "gyro_x", "gyro_y", "gyro_z")
TOF_COLS = ("t_tof", "tof")


def anchor_id(index: int) -> str:
    """Speaker id of UTIL anchor ``index`` (``"A0"`` .. ``"A7"``)."""
    return f"A{index}"


def read_util_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a UTIL flight CSV into columns, each with its ``nan`` padding removed later by stream.

    Returns
    -------
    dict of str to ndarray (N,)
        Every column of the file as float64 (``nan`` where a stream has ended).

    Raises
    ------
    DatasetError
        Missing file, missing columns, a line with the wrong number of values
        (e.g. a truncated file) or a value that is not a number, naming the line.
    """
    path = Path(path)
    name = path.name
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found, expected a UTIL flight CSV") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{name}: cannot read ({exc.__class__.__name__}: {exc})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise DatasetError(f"{name}: empty file, expected a header row starting with 't_tdoa,idA,idB,tdoa_meas'")
    header = [h.strip() for h in lines[0].split(",")]
    for col in TDOA_COLS + POSE_COLS:
        if col not in header:
            raise DatasetError(f"{name}: line 1: missing column '{col}', expected the UTIL release layout "
                               f"({', '.join(TDOA_COLS)}, ..., {', '.join(POSE_COLS)})")
    if len(lines) < 2:
        raise DatasetError(f"{name}: no data rows after the header")
    try:
        data = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    except ValueError:
        raise _locate_bad_line(lines, len(header), name) from None
    if data.shape[1] != len(header):
        raise _locate_bad_line(lines, len(header), name)
    return {col: data[:, j] for j, col in enumerate(header)}


def _locate_bad_line(lines: list[str], n_cols: int, name: str) -> DatasetError:
    for lineno, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        cells = raw.split(",")
        if len(cells) != n_cols:
            hint = " (truncated file?)" if lineno == len(lines) else ""
            return DatasetError(f"{name}: line {lineno}: expected {n_cols} comma-separated values as in the "
                                f"header, got {len(cells)}{hint}")
        for j, cell in enumerate(cells):
            try:
                float(cell)
            except ValueError:
                return DatasetError(f"{name}: line {lineno}: value {j + 1} = '{cell.strip()}' "
                                    "is not a number (expected a number or nan)")
    return DatasetError(f"{name}: unreadable numeric table")


def _stream(cols: dict[str, np.ndarray], names: tuple[str, ...], name: str) -> np.ndarray:
    """Rows of one stream (N, len(names)): the leading rows where the stream's time is not nan."""
    block = np.column_stack([cols[c] for c in names])
    valid = ~np.isnan(block[:, 0])
    n = int(np.argmin(valid)) if not valid.all() else len(valid)
    if valid[n:].any():
        raise DatasetError(f"{name}: line {n + 2 + int(np.argmax(valid[n:]))}: column '{names[0]}' resumes "
                           "after nan padding, expected one block of rows per stream")
    block = block[:n]
    bad = np.nonzero(~np.isfinite(block).all(axis=1))[0]
    if len(bad):
        raise DatasetError(f"{name}: line {bad[0] + 2}: stream '{names[0]}' has a nan or infinite value "
                           f"in columns {', '.join(names)}")
    order_bad = np.nonzero(np.diff(block[:, 0]) < 0)[0]
    if len(order_bad):
        raise DatasetError(f"{name}: line {order_bad[0] + 3}: column '{names[0]}' goes back in time, "
                           "expected non-decreasing times")
    return block


def read_anchors(path: str | Path) -> np.ndarray:
    """Anchor positions (K, 3), m, from a UTIL ``anchors_*.npz`` (key ``an_pos``; row i = anchor id i)."""
    path = Path(path)
    try:
        with np.load(path) as npz:
            if "an_pos" not in npz.files:
                raise DatasetError(f"{path.name}: no array 'an_pos', expected the anchor positions "
                                   f"(found {', '.join(npz.files) or 'nothing'})")
            pos = np.asarray(npz["an_pos"], dtype=np.float64)
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found, expected a .npz file with the anchor positions 'an_pos'") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:  # (a truncated file: BadZipFile)
        raise DatasetError(f"{path.name}: unreadable .npz ({exc})") from None
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) < 2 or not np.isfinite(pos).all():
        raise DatasetError(f"{path.name}: 'an_pos' has shape {pos.shape}, expected K x 3 finite positions (m)")
    return pos


def tag_positions(pose: np.ndarray, lever_arm_m: np.ndarray) -> np.ndarray:
    """Tag positions (N, 3) from body poses ``pose`` (N, 7: x, y, z, qx, qy, qz, qw): ``p + R(q) @ t_tag``."""
    quat = pose[:, 3:7]
    norm = np.linalg.norm(quat, axis=1)
    if np.any(norm < 0.5):
        raise DatasetError("pose quaternion with norm < 0.5, expected unit quaternions (qx, qy, qz, qw)")
    return pose[:, :3] + Rotation.from_quat(quat / norm[:, None]).apply(lever_arm_m)


def util_dataset(flight_csv: str | Path, anchors_npz: str | Path, unknown_anchors: tuple[int, ...] = (),
                 lever_arm_m: tuple[float, float, float] = TAG_LEVER_ARM_M,
                 name: str | None = None) -> tuple[Dataset, tuple | None, np.ndarray | None]:
    """Build the dataset of one UTIL flight.

    Parameters
    ----------
    flight_csv : path
        UTIL flight CSV (release layout).
    anchors_npz : path
        ``.npz`` with ``an_pos`` (K, 3), m, in the Vicon (map) frame.
    unknown_anchors : tuple of int
        Anchor ids whose position is withheld from the dataset (to be mapped);
        their true positions stay in ``groundtruth/speakers.csv``.
    lever_arm_m : (3,)
        Tag position in the body frame, m.
    name : str, optional
        Dataset name (default: the flight file's stem).

    Returns
    -------
    Dataset
        3D, ``tdoa`` filled (speakers ``"A0"``..), truth trajectory (tag) and anchors.
    imu : ndarray, (M, 5) object or None
        Rows ``t_s, sensor, x, y, z`` of the IMU streams (SI units), for :data:`IMU_FILE`.
    tof : ndarray, (T, 2) or None
        Rows ``t_s, range_m`` of the downward laser range, for :data:`TOF_FILE`.
    """
    flight_csv = Path(flight_csv)
    fname = flight_csv.name
    anchors = read_anchors(anchors_npz)
    n_anchors = len(anchors)
    for a in unknown_anchors:
        if not 0 <= a < n_anchors:
            raise DatasetError(f"{Path(anchors_npz).name}: unknown anchor id {a}, expected ids 0..{n_anchors - 1}")
    if len(set(unknown_anchors)) > n_anchors - 4:
        raise DatasetError(f"{Path(anchors_npz).name}: {len(set(unknown_anchors))} of {n_anchors} anchors declared "
                           "unknown, expected at least 4 known anchors to fix the 3D map frame")
    cols = read_util_csv(flight_csv)

    # TDOA stream: ids must be integers naming anchors of the npz
    tdoa = _stream(cols, TDOA_COLS, fname)
    if len(tdoa) == 0:
        raise DatasetError(f"{fname}: no TDOA rows (column 't_tdoa' is all nan)")
    ids = tdoa[:, 1:3]
    bad = np.nonzero((ids != np.round(ids)).any(axis=1) | (ids < 0).any(axis=1) | (ids >= n_anchors).any(axis=1)
                     | (ids[:, 0] == ids[:, 1]))[0]
    if len(bad):
        r = bad[0]
        raise DatasetError(f"{fname}: line {r + 2}: idA = {ids[r, 0]:g}, idB = {ids[r, 1]:g}, expected two "
                           f"different anchor ids 0..{n_anchors - 1} (the rows of 'an_pos')")
    ids = ids.astype(np.int64)

    # truth: tag position from the Vicon body pose, lever arm applied; repeated pose times dropped
    pose = _stream(cols, POSE_COLS, fname)
    if len(pose) < 2:
        raise DatasetError(f"{fname}: fewer than 2 Vicon pose rows, expected the motion-capture truth")
    keep = np.concatenate([[True], np.diff(pose[:, 0]) > 0])
    pose = pose[keep]
    tag_m = tag_positions(pose[:, 1:], np.asarray(lever_arm_m, dtype=np.float64))
    truth_track = Track(t_s=pose[:, 0], position_m=tag_m,
                        extra={"qx": pose[:, 4], "qy": pose[:, 5], "qz": pose[:, 6], "qw": pose[:, 7]})

    unknown = set(int(a) for a in unknown_anchors)
    speakers = [Speaker(id=anchor_id(i), position=None if i in unknown else anchors[i].copy())
                for i in range(n_anchors)]
    ds = Dataset(
        name=name or flight_csv.stem, dimension=3, speakers=speakers,
        tdoa=Tdoa(t_s=tdoa[:, 0], speaker_a=ids[:, 0], speaker_b=ids[:, 1], range_diff_m=tdoa[:, 3]),
        truth=GroundTruth(trajectory=truth_track, speakers={anchor_id(i): anchors[i].copy()
                                                            for i in range(n_anchors)}),
        extra={"source": {"kind": "util-uwb-tdoa", "flight": fname, "tag_lever_arm_m": list(map(float, lever_arm_m)),
                          "unknown_anchors": sorted(unknown), "imu_file": IMU_FILE,
                          "tof_file": TOF_FILE},
               "scoring": {"min_height_m": FLIGHT_MIN_HEIGHT_M}})

    imu = None
    if all(c in cols for c in ACC_COLS + GYRO_COLS):
        acc = _stream(cols, ACC_COLS, fname)
        gyro = _stream(cols, GYRO_COLS, fname)
        acc[:, 1:] *= GRAVITY_MPS2
        gyro[:, 1:] = np.deg2rad(gyro[:, 1:])
        t = np.concatenate([acc[:, 0], gyro[:, 0]])
        sensor = np.array(["accel_mps2"] * len(acc) + ["gyro_radps"] * len(gyro), dtype=object)
        xyz = np.vstack([acc[:, 1:], gyro[:, 1:]])
        order = np.argsort(t, kind="stable")
        imu = (t[order], sensor[order], xyz[order])
    tof = _stream(cols, TOF_COLS, fname) if all(c in cols for c in TOF_COLS) else None
    if tof is None or len(tof) == 0:
        tof = None
        del ds.extra["source"]["tof_file"]
    return ds, imu, tof


def import_util(flight_csv: str | Path, anchors_npz: str | Path, out: str | Path,
                unknown_anchors: tuple[int, ...] = (), lever_arm_m: tuple[float, float, float] = TAG_LEVER_ARM_M,
                name: str | None = None, overwrite: bool = False) -> Dataset:
    """Convert a UTIL flight into the dataset folder ``out`` (written atomically as a whole).

    Writes ``dataset.toml``, ``tdoa.csv``, ``groundtruth/trajectory.csv`` (tag
    position, with the body quaternion as extra columns), ``groundtruth/speakers.csv``
    and the extra file :data:`IMU_FILE` (``t_s, sensor, x, y, z``; sensor
    ``accel_mps2`` in m/s^2 or ``gyro_radps`` in rad/s, body frame) and, where the flight
    has the ToF stream, :data:`TOF_FILE` (``t_s, range_m``).

    Raises
    ------
    DatasetError
        Bad or truncated input, or ``out`` exists and is not empty (without ``overwrite``).
    """
    out = Path(out)
    replace = out.exists() and not (out.is_dir() and not any(out.iterdir()))
    if replace and not (overwrite and out.is_dir() and (out / "dataset.toml").is_file()):
        raise DatasetError(f"{out}: exists and is not an empty folder, expected a new output folder"
                           + (" or a dataset folder to replace" if overwrite else
                              " (--overwrite replaces a dataset folder)"))
    if replace and out.is_symlink():
        raise DatasetError(f"{out}: is a symbolic link, expected a dataset folder to replace")
    here = Path.cwd().resolve()
    if out.resolve() == here or out.resolve() in here.parents:
        raise DatasetError(f"{out}: is the current folder or holds it, expected another output folder")
    for src in (Path(flight_csv), Path(anchors_npz)):  # replacing the folder would delete the inputs too
        if replace and out.resolve() in src.resolve().parents:
            raise DatasetError(f"{src}: lies inside the output folder {out}, expected inputs outside it")
    ds, imu, tof = util_dataset(flight_csv, anchors_npz, unknown_anchors, lever_arm_m, name)
    with atomic_dir(out) as tmp:
        save_dataset(ds, tmp)
        if imu is not None:
            t, sensor, xyz = imu
            write_table(tmp / IMU_FILE, {"t_s": t, "sensor": sensor, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]},
                        comment="IMU streams of the UTIL flight, body frame: accel_mps2 in m/s^2, gyro_radps in "
                                "rad/s (not part of the fgslam dataset format)")
        if tof is not None:
            write_table(tmp / TOF_FILE, {"t_s": tof[:, 0], "range_m": tof[:, 1]},
                        comment="downward laser range (ToF) of the UTIL flight, m, along the body's -z axis "
                                "(not part of the fgslam dataset format)")
        if replace:  # the new dataset is complete: the old one goes just before the rename
            shutil.rmtree(out)
    log.info("%s: %d TDOA rows, %d truth poses, %d anchors (%d unknown) -> %s", Path(flight_csv).name,
             len(ds.tdoa), len(ds.truth.trajectory), len(ds.speakers), len(set(unknown_anchors)), out)
    ds.root = out
    return ds

