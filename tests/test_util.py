"""UTIL UWB-TDOA importer (synthetic files of the release layout) and the four real flights.

Tolerances (physical units):
- Importer: values round-trip exactly (float text); the tag lever arm is applied with the
  body rotation, to 1e-9 m; IMU units converted (g -> m/s^2, deg/s -> rad/s) to 1e-9.
- Real flights (only where ``../shared/datasets/util-uwb-tdoa`` exists; flight part, tag
  height > 0.3 m, no truth in the solver): batch track RMSE <= 0.30 m on every flight
  (measured 0.18-0.26 m), iSAM2 on 0425-traj2 <= 0.25 m (measured 0.14 m); with anchors A4..A7
  unknown on 0425-traj2, RMSE <= 0.40 m (measured 0.29 m) and every mapped anchor within 2.5 m
  horizontally-and-vertically (measured up to 1.9 m: the flights are nearly level, so anchor
  heights are weakly observable; the 0.3 m target is not met).
  With the downward laser range (the default ``height_file = "auto"`` takes the importer's
  ``tof.csv``; its offset estimated): RMSE <= 0.20 m on every flight (measured 0.117-0.188 m).
  The other real-flight tests use the range differences only (``height_file = ""``).
  These are regression bounds; the targets are measured by experiments/bench/util.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgslam.backend.pairwise import PairwiseConfig, solve_pairwise
from fgslam.cli.main import main
from fgslam.errors import DatasetError
from fgslam.tools.csvtable import FLOAT, STR, read_table
from fgslam.tools.dataset import load_dataset
from fgslam.tools.results import compute_metrics
from fgslam.tools.results import scoring_mask
from fgslam.tools.util_import import IMU_FILE, TAG_LEVER_ARM_M, TOF_FILE, import_util

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "util-uwb-tdoa"
FLIGHTS = ("0425-traj1", "0425-traj2", "0425-traj13", "0425-traj14")
REAL_RMSE_TOL_M = 0.30
REAL_MAP_RMSE_TOL_M = 0.40
REAL_MAP_ANCHOR_TOL_M = 2.5
REAL_ISAM2_RMSE_TOL_M = 0.25
REAL_TOF_RMSE_TOL_M = 0.20

HEADER = ("t_tdoa,idA,idB,tdoa_meas,t_acc,acc_x,acc_y,acc_z,t_gyro,gyro_x,gyro_y,gyro_z,t_tof,tof,t_flow,"
          "deltaX,deltaY,t_baro,baro,t_pose,pose_x,pose_y,pose_z,pose_qx,pose_qy,pose_qz,pose_qw")
ANCHORS_M = np.array([[-3.0, -4.0, 0.2], [-3.2, 3.8, 2.9], [3.7, 3.7, 0.2], [4.1, -4.3, 3.2],
                      [-3.0, -4.4, 3.0], [3.9, -3.8, 0.2], [4.1, 3.9, 3.1], [-3.2, 3.3, 0.2]])


def _write_flight(path: Path, n_tdoa: int = 40, n_pose: int = 25, n_imu: int = 30) -> dict:
    """A small flight CSV in the UTIL release layout (streams of different lengths, nan padded)."""
    rng = np.random.default_rng(0)
    n = max(n_tdoa, n_pose, n_imu)
    cols = {h: np.full(n, np.nan) for h in HEADER.split(",")}
    t = np.sort(rng.uniform(0, 2, n_tdoa))
    a = rng.integers(0, 8, n_tdoa)
    b = (a + 1) % 8
    cols["t_tdoa"][:n_tdoa], cols["idA"][:n_tdoa], cols["idB"][:n_tdoa] = t, a, b
    cols["tdoa_meas"][:n_tdoa] = rng.normal(0, 1, n_tdoa)
    tp = np.linspace(0, 2, n_pose)
    yaw = np.linspace(0, np.pi / 2, n_pose)
    quat = Rotation.from_euler("z", yaw[:, None]).as_quat()  # x, y, z, w
    for i, c in enumerate(("pose_x", "pose_y", "pose_z")):
        cols[c][:n_pose] = rng.uniform(-1, 1, n_pose)
    for i, c in enumerate(("pose_qx", "pose_qy", "pose_qz", "pose_qw")):
        cols[c][:n_pose] = quat[:, i]
    cols["t_pose"][:n_pose] = tp
    ti = np.linspace(0, 2, n_imu)
    cols["t_acc"][:n_imu], cols["t_gyro"][:n_imu] = ti, ti + 0.001
    for c in ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z"):
        cols[c][:n_imu] = rng.normal(0, 1, n_imu)
    cols["t_tof"][:n_imu], cols["tof"][:n_imu] = ti + 0.002, rng.uniform(0, 2, n_imu)
    lines = [HEADER] + [",".join("nan" if np.isnan(cols[h][r]) else f"{cols[h][r]:.6f}" for h in cols)
                        for r in range(n)]
    path.write_text("\n".join(lines) + "\n")
    return cols


@pytest.fixture
def util_files(tmp_path):
    csv = tmp_path / "flight.csv"
    cols = _write_flight(csv)
    npz = tmp_path / "anchors.npz"
    np.savez(npz, an_pos=ANCHORS_M)
    return csv, npz, cols


def test_import_writes_a_valid_dataset(util_files, tmp_path):
    csv, npz, cols = util_files
    out = tmp_path / "ds"
    import_util(csv, npz, out, unknown_anchors=(4, 7))
    ds = load_dataset(out)
    assert ds.dimension == 3 and ds.speaker_ids == [f"A{i}" for i in range(8)]
    assert ds.speakers[4].position is None and ds.speakers[7].position is None
    np.testing.assert_array_equal(ds.speakers[0].position, ANCHORS_M[0])
    np.testing.assert_array_equal(ds.truth.speakers["A7"], ANCHORS_M[7])
    n = 40
    np.testing.assert_allclose(ds.tdoa.t_s, np.round(cols["t_tdoa"][:n], 6))
    np.testing.assert_array_equal(ds.tdoa.speaker_a, cols["idA"][:n].astype(int))
    np.testing.assert_allclose(ds.tdoa.range_diff_m, np.round(cols["tdoa_meas"][:n], 6))
    # tag = body position + R(q) @ lever arm
    pose = np.column_stack([np.round(cols[c][:25], 6) for c in ("pose_x", "pose_y", "pose_z", "pose_qx",
                                                                 "pose_qy", "pose_qz", "pose_qw")])
    q = pose[:, 3:] / np.linalg.norm(pose[:, 3:], axis=1)[:, None]
    tag = pose[:, :3] + Rotation.from_quat(q).apply(TAG_LEVER_ARM_M)
    np.testing.assert_allclose(ds.truth.trajectory.position_m, tag, atol=1e-9)
    # scoring: flight part = true tag height above 0.3 m; other datasets get no mask
    np.testing.assert_array_equal(scoring_mask(ds, ds.truth.trajectory.t_s), tag[:, 2] > 0.3)
    ds.extra.pop("scoring")
    assert scoring_mask(ds, ds.truth.trajectory.t_s) is None
    # IMU in SI units, in the documented extra file
    imu = read_table(out / IMU_FILE, IMU_FILE, {"t_s": FLOAT, "sensor": STR, "x": FLOAT, "y": FLOAT, "z": FLOAT},
                     ["t_s", "sensor", "x", "y", "z"]).columns
    acc, gyro = imu["sensor"] == "accel_mps2", imu["sensor"] == "gyro_radps"
    assert acc.sum() == gyro.sum() == 30
    np.testing.assert_allclose(imu["x"][acc], np.round(cols["acc_x"][:30], 6) * 9.80665, atol=1e-9)
    np.testing.assert_allclose(imu["z"][gyro], np.deg2rad(np.round(cols["gyro_z"][:30], 6)), atol=1e-9)
    assert np.all(np.diff(imu["t_s"]) >= 0)
    # the downward laser range (ToF) in its extra file, m
    tof = read_table(out / TOF_FILE, TOF_FILE, {"t_s": FLOAT, "range_m": FLOAT}, ["t_s", "range_m"]).columns
    np.testing.assert_allclose(tof["range_m"], np.round(cols["tof"][:30], 6), atol=1e-9)
    assert ds.extra["source"]["tof_file"] == TOF_FILE


def _expect_error(csv, npz, tmp_path, match):
    with pytest.raises(DatasetError, match=match):
        import_util(csv, npz, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_truncated_file_names_the_line(util_files, tmp_path):
    csv, npz, _ = util_files
    text = csv.read_text()
    csv.write_text(text[: len(text) - 40])  # cut inside the last row
    _expect_error(csv, npz, tmp_path, r"flight\.csv: line 41: expected 27 .*got 18 \(truncated")


def test_bad_inputs_give_clear_errors(util_files, tmp_path):
    csv, npz, _ = util_files
    lines = csv.read_text().splitlines()
    bad = tmp_path / "bad_value.csv"
    bad.write_text("\n".join(lines[:5] + [lines[5].replace(lines[5].split(",")[3], "abc", 1)] + lines[6:]))
    _expect_error(bad, npz, tmp_path, r"line 6: value 4 = 'abc' is not a number")
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("\n".join([lines[0].replace("tdoa_meas", "tdoa")] + lines[1:]))
    _expect_error(nocol, npz, tmp_path, r"missing column 'tdoa_meas'")
    ids = tmp_path / "ids.csv"
    row = lines[1].split(",")
    row[2] = "9"
    ids.write_text("\n".join([lines[0], ",".join(row)] + lines[2:]))
    _expect_error(ids, npz, tmp_path, r"line 2: idA = .*, idB = 9, expected two different anchor ids 0..7")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    _expect_error(empty, npz, tmp_path, "empty file")
    npz_bad = tmp_path / "a.npz"
    np.savez(npz_bad, pos=ANCHORS_M)
    _expect_error(csv, npz_bad, tmp_path, "no array 'an_pos'")
    _expect_error(tmp_path / "missing.csv", npz, tmp_path, "not found")
    with pytest.raises(DatasetError, match="at least 4 known"):
        import_util(csv, npz, tmp_path / "bad", unknown_anchors=(0, 1, 2, 3, 4))


def test_cli_import_util(util_files, tmp_path, capsys):
    csv, npz, _ = util_files
    out = tmp_path / "cli"
    assert main(["-q", "import", "util", str(csv), "--anchors", str(npz), "--out", str(out),
                 "--unknown-anchors", "4,5,6,7"]) == 0
    assert sum(s.position is None for s in load_dataset(out).speakers) == 4
    assert main(["import", "util", str(csv), "--anchors", str(npz), "--out", str(out)]) == 2  # exists
    assert "exists" in capsys.readouterr().err
    assert main(["import", "util", str(csv), "--anchors", str(npz), "--out", str(tmp_path / "x"),
                 "--unknown-anchors", "4,x"]) == 2


def test_overwrite_replaces_only_a_dataset(util_files, tmp_path, monkeypatch, capsys):
    """--overwrite replaces a dataset folder; it refuses (and leaves alone) any other folder, a file, the
    current folder; a truncated .npz and a non-finite lever arm are one-line errors."""
    csv, npz, _ = util_files
    args = ["import", "util", str(csv), "--anchors", str(npz), "--overwrite", "--out"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    assert main([*args, str(mine)]) == 2
    assert (mine / "notes.txt").read_text() == "precious"
    ds_dir = tmp_path / "ds"
    assert main([*args, str(ds_dir)]) == 0
    (ds_dir / "extra.txt").write_text("old")
    assert main([*args, str(ds_dir)]) == 0  # a dataset folder is replaced as a whole
    assert (ds_dir / "dataset.toml").is_file() and not (ds_dir / "extra.txt").exists()
    inside = ds_dir / "flight.csv"  # the inputs inside the folder to replace would go with it
    inside.write_bytes(csv.read_bytes())
    assert main(["import", "util", str(inside), "--anchors", str(npz), "--overwrite", "--out", str(ds_dir)]) == 2
    assert inside.is_file() and "lies inside the output folder" in capsys.readouterr().err
    monkeypatch.chdir(ds_dir)
    assert main([*args, "."]) == 2
    assert "is the current folder" in capsys.readouterr().err
    assert (ds_dir / "dataset.toml").is_file()
    truncated = tmp_path / "t.npz"
    truncated.write_bytes(npz.read_bytes()[:100])
    assert main(["import", "util", str(csv), "--anchors", str(truncated), "--out", str(tmp_path / "t")]) == 2
    assert main(["import", "util", str(csv), "--anchors", str(npz), "--out", str(tmp_path / "n"),
                 "--lever-arm-m=nan,0,0"]) == 2
    err = capsys.readouterr().err
    assert "unreadable .npz" in err and "expected 3 finite numbers" in err


# --------------------------------------------------------------------------- real flights
def _real(flight: str, tmp_path: Path, unknown=()):
    if not SHARED.is_dir():
        pytest.skip(f"UTIL flights not found at {SHARED} (../shared beside the repository)")
    out = tmp_path / flight
    return import_util(SHARED / f"{flight}.csv", SHARED / "anchors_0425.npz", out, unknown_anchors=unknown)


@pytest.mark.slow
@pytest.mark.parametrize("flight", FLIGHTS)
def test_real_flight_batch(flight, tmp_path):
    ds = load_dataset(_real(flight, tmp_path).root)
    est = solve_pairwise(ds, PairwiseConfig(height_file=""))  # range differences only
    mask = scoring_mask(ds, est.t_s)  # read back from dataset.toml's [scoring] table
    truth_z = np.interp(est.t_s, ds.truth.trajectory.t_s, ds.truth.trajectory.position_m[:, 2])
    assert np.all(truth_z[mask] > 0.3) and np.all(truth_z[~mask] <= 0.3)
    metrics = compute_metrics(ds, est, mask)
    assert metrics["trajectory"]["n"] > 200
    assert metrics["trajectory"]["rmse_m"] <= REAL_RMSE_TOL_M


@pytest.mark.slow
@pytest.mark.parametrize("flight", FLIGHTS)
def test_real_flight_with_tof_heights(flight, tmp_path):
    ds = load_dataset(_real(flight, tmp_path).root)
    est = solve_pairwise(ds, PairwiseConfig())  # the default ("auto") takes the importer's tof.csv
    metrics = compute_metrics(ds, est, scoring_mask(ds, est.t_s))
    assert metrics["trajectory"]["rmse_m"] <= REAL_TOF_RMSE_TOL_M
    assert est.info["n_heights"] > 500 and 0.0 < est.info["height_offset_m"] < 0.4


@pytest.mark.slow
def test_real_flight_isam2(tmp_path):
    ds = load_dataset(_real("0425-traj2", tmp_path).root)
    est = solve_pairwise(ds, PairwiseConfig(height_file=""), solver="isam2")
    metrics = compute_metrics(ds, est, scoring_mask(ds, est.t_s))
    assert metrics["trajectory"]["rmse_m"] <= REAL_ISAM2_RMSE_TOL_M
    assert len(est.info["online_position_m"]) == len(est.info["online_t_s"]) == est.info["n_knots"]


@pytest.mark.slow
def test_real_flight_mapping(tmp_path):
    unknown = (4, 5, 6, 7)
    ds = load_dataset(_real("0425-traj2", tmp_path, unknown).root)
    est = solve_pairwise(ds, PairwiseConfig(height_file=""))
    metrics = compute_metrics(ds, est, scoring_mask(ds, est.t_s))
    assert metrics["trajectory"]["rmse_m"] <= REAL_MAP_RMSE_TOL_M
    for i in unknown:
        assert metrics["speakers"][f"A{i}"] <= REAL_MAP_ANCHOR_TOL_M
