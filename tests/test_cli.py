"""Command line: help for every command, exit codes, one-line errors without tracebacks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fgslam.cli.main import build_parser, main

DATA = Path(__file__).resolve().parents[1] / "data"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fgslam.cli.main", *args], capture_output=True, text=True)


def test_every_command_has_help(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"simulate", "info", "validate"} <= set(sub.choices)
    for name, p in sub.choices.items():
        assert "usage:" in p.format_help()
        assert p.description, name
        for action in p._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, f"{name} {action.option_strings} has no help"


def test_simulate_then_validate_and_info(tmp_path, capsys):
    out = tmp_path / "new"
    assert main(["-q", "simulate", str(out), "--seed", "1", "--duration-s", "1.5", "--no-progress"]) == 0
    assert main(["validate", str(out)]) == 0
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "speakers  4" in text and "groundtruth/arrivals.csv" in text


def test_list_options_leave_the_positional_alone():
    """``--band-hz LOW HIGH OUT``: a fixed-length option does not swallow the dataset folder after it."""
    args = build_parser().parse_args(["simulate", "--band-hz", "13500", "23500", "out", "--room-m", "8", "6", "3"])
    assert args.band_hz == [13500.0, 23500.0] and args.room_m == [8.0, 6.0, 3.0] and str(args.out) == "out"


def test_scenario_file_and_flags(tmp_path):
    scen = tmp_path / "scenario.toml"
    scen.write_text("speakers = 3\nduration_s = 1.2\nrt60_s = 0.2\n")
    out = tmp_path / "s"
    assert main(["-q", "simulate", str(out), "--scenario", str(scen), "--speakers", "5", "--no-progress"]) == 0
    from fgslam.tools.dataset import load_dataset
    assert len(load_dataset(out).speakers) == 5


@pytest.mark.parametrize("args,expected", [
    (["validate", "/nonexistent/folder"], "not a folder"),
    (["info", "/nonexistent/folder"], "not a folder"),
    (["simulate", "/tmp/x", "--scenario", "/nonexistent.toml"], "not found"),
    (["simulate", "/tmp/x", "--dimension", "5"], "invalid choice"),
    (["run"], "required: DATASET"),
    (["online", str(DATA / "room2d"), "--out", "/nonexistent/out", "--set", "online.block_size=0"],
     "[online] block_size = 0, expected at least 64"),
    # refused before the stream opens (it used to come at the bootstrap, after a screenful of progress)
    (["online", str(DATA / "room2d"), "--out", "/nonexistent/out", "--speed", "max", "--set", "online.lag_s=0.1"],
     "[online] lag_s = 0.1, expected 0 (full iSAM2) or at least 3 emission periods"),
    (["online", str(DATA / "room2d"), "--out", "/nonexistent/out", "--set", "online.lag_s=-1"],
     "[online] lag_s = -1.0, expected 0 (full iSAM2) or a lag in seconds"),
    # TOML's nan: every float setting refuses it (lag_s = nan used to run a smoother with a NaN lag)
    (["online", str(DATA / "room2d"), "--out", "/nonexistent/out", "--speed", "max", "--set", "online.lag_s=nan"],
     "[online] lag_s = nan, expected a finite number"),
    (["run", str(DATA / "room2d"), "--out", "/nonexistent/out", "--set", "frontend.oversample=0.5"],
     "[frontend] oversample = 0.5, expected >= 1"),
    # a block of 0 samples used to hang the detector, -1 to crash it
    (["run", str(DATA / "room2d"), "--out", "/nonexistent/out", "--set", "frontend.block_size=0"],
     "[frontend] block_size = 0, expected at least 64"),
    (["run", str(DATA / "room2d"), "--backend", "pf", "--out", "/nonexistent/out", "--set", "pf.seed=-1"],
     "[pf] seed = -1, expected an integer >= 0"),
    # output paths: an empty one (the current folder), a file, below a file, the dataset's own folder
    (["run", str(DATA / "room2d"), "--out", ""], "expected a path"),
    (["run", str(DATA / "room2d"), "--out", str(DATA / "room2d" / "dataset.toml")], "exists and is not a folder"),
    (["run", str(DATA / "room2d"), "--out", str(DATA / "room2d" / "dataset.toml" / "sub")], "Not a directory"),
    (["run", str(DATA / "room2d"), "--out", str(DATA / "room2d")], "is the dataset's own folder"),
    (["detect", str(DATA / "room2d"), "--out", str(DATA / "room2d")], "is a folder, expected a CSV file name"),
    (["sweep", "x.toml", "--workers", "0"], "expected a positive number of workers"),
    # checked before the frontend runs (its log lines came first)
    (["run", str(DATA / "room2d"), "--out", "/nonexistent/out", "--set", "graph.reference_speaker=S9"],
     "[graph] reference_speaker = 'S9', expected one of S0, S1, S2, S3"),
    (["simulate", "/nonexistent/x", "--dimension", "2", "--speaker-positions", "1,1,1", "2,2,1.2", "3,3,1.2",
      "4,1,1.2"], "in 2D every speaker is at height_m = 1.2"),
    # these were tracebacks (pyroomacoustics' "source must be added inside the room", ZeroDivisionError)
    (["simulate", "/nonexistent/x", "--height-m", "5"], "height_m = 5.0, expected a height inside the room"),
    (["simulate", "/nonexistent/x", "--truth-rate-hz", "0"], "truth_rate_hz = 0.0, expected a positive rate"),
    (["simulate", "/nonexistent/x", "--band-hz", "20000", "20100"], "expected a band that gives each of the 4"),
    (["online", str(DATA / "room2d"), "--out", "/nonexistent/out", "--fs-hz", "44100"], "--fs-hz is for --input"),
    (["sweep", str(DATA.parent / "experiments" / "sweeps" / "reverb_snr.toml"), "--scheduler", "notanaddress"],
     "--scheduler 'notanaddress': missing port number"),
])
def test_bad_input_one_line_exit_2(args, expected):
    res = run_cli(*args)
    assert res.returncode == 2, res.stderr
    assert expected in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_bad_scenario_value_exit_2(tmp_path):
    scen = tmp_path / "bad.toml"
    scen.write_text("rt60_s = 'long'\n")
    res = run_cli("simulate", str(tmp_path / "o"), "--scenario", str(scen))
    assert res.returncode == 2 and "rt60_s = 'long', expected a number" in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["room2d", "hall3d"])
def test_bundled_datasets_validate(name):
    if not (DATA / name).is_dir():
        pytest.fail(f"bundled dataset data/{name} is missing")
    assert main(["-q", "validate", str(DATA / name)]) == 0


def test_failed_run_leaves_no_output_folder(tmp_path, capsys):
    # refused before the frontend runs: the dataset's period is known from dataset.toml
    out = tmp_path / "new" / "run"
    assert main(["-q", "run", str(DATA / "room2d"), "--backend", "isam2", "--out", str(out),
                 "--set", "isam2.lag_s=0.1"]) == 2
    assert "[isam2] lag_s = 0.1" in capsys.readouterr().err
    assert not out.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "note.txt").write_text("mine")
    assert main(["-q", "run", str(DATA / "room2d"), "--backend", "isam2", "--out", str(kept),
                 "--set", "isam2.lag_s=0.1"]) == 2
    assert [p.name for p in kept.iterdir()] == ["note.txt"]  # a folder that existed is left as it was


def test_run_config_is_reusable(tmp_path, capsys):
    """A run's own config.toml (with its [run] record) is a valid --config, for run and detect alike;
    an unknown section is refused by both."""
    from fgslam.backend.synthetic import SyntheticConfig, make_dataset
    from fgslam.tools.dataset import save_dataset

    ds, _ = make_dataset(SyntheticConfig(seed=2, duration_s=8.0))
    save_dataset(ds, tmp_path / "ds")
    first, again = tmp_path / "first", tmp_path / "again"
    assert main(["-q", "run", str(tmp_path / "ds"), "--out", str(first), "--set", "graph.range_sigma_m=0.004"]) == 0
    assert "[run]" in (first / "config.toml").read_text()
    assert main(["-q", "run", str(tmp_path / "ds"), "--out", str(again), "--config", str(first / "config.toml")]) == 0
    assert (again / "trajectory.tum").read_text() == (first / "trajectory.tum").read_text()
    assert "range_sigma_m = 0.004" in (again / "config.toml").read_text()
    bogus = tmp_path / "bogus.toml"
    bogus.write_text("[bogus]\nx = 1\n")
    capsys.readouterr()
    for cmd in (["run", str(tmp_path / "ds"), "--out", str(tmp_path / "o")], ["detect", str(DATA / "room2d"),
                                                                           "--out", str(tmp_path / "a.csv")]):
        assert main(["-q", *cmd, "--config", str(bogus)]) == 2
        assert f"{bogus}: unknown section [bogus]" in capsys.readouterr().err


def test_sigterm_ends_like_ctrl_c(tmp_path):
    """SIGTERM (a process manager stopping a live run) ends the command as Ctrl-C does: exit 130, one line,
    and no half-written results folder (the online mode writes what it has, complete)."""
    import json
    import signal
    import time

    out = tmp_path / "live"
    proc = subprocess.Popen([sys.executable, "-m", "fgslam.cli.main", "online", str(DATA / "room2d"),
                             "--out", str(out), "--speed", "1"], stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:  # start-up (imports, kernels compiled or loaded) can take long on a loaded machine
        seen.append(line)
        if "stream open" in line:
            break
    time.sleep(3.0)  # a few seconds of the 30 s recording, paced at real time
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    err = "".join(seen) + err
    assert proc.returncode == 130 and "Traceback" not in err and "interrupted" in err, err[-2000:]
    assert json.loads((out / "metrics.json").read_text())["info"]["online"]["interrupted"]


def test_detect_creates_nothing_before_its_checks(tmp_path, capsys):
    out = tmp_path / "sub" / "a.csv"
    assert main(["-q", "detect", str(tmp_path / "no_dataset"), "--out", str(out)]) == 2
    assert not (tmp_path / "sub").exists() and not (tmp_path / "no_dataset").exists()


def _copy_room(tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(DATA / "room2d", tmp_path / "r")
    return tmp_path / "r"


def _edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))


def test_chirps_the_frontend_cannot_use_are_refused_up_front(tmp_path):
    """A period too short for the chirps (a traceback, poor detection, or a detector stuck for minutes), an
    all-zero chirp file (an IndexError): validate, detect and run each say so in one line."""
    import numpy as np
    import soundfile as sf

    ds = _copy_room(tmp_path)
    _edit(ds / "dataset.toml", "duration_s = 0.01", "duration_s = 0.09")
    silent = _copy_room(tmp_path / "s")
    sf.write(silent / "zero.wav", np.zeros(480), 48000)
    toml = (silent / "dataset.toml").read_text()
    start = toml.index("[speakers.chirp]")
    end = toml.index("[[speakers]]", start)
    (silent / "dataset.toml").write_text(toml[:start] + '[speakers.chirp]\nkind = "file"\nfile = "zero.wav"\n\n'
                                         + toml[end:])
    short = _copy_room(tmp_path / "p")  # 10 ms chirps every 30 ms: 57 % detection; every 11 ms: stuck
    _edit(short / "dataset.toml", "period_s = 0.1", "period_s = 0.03")
    (short / "groundtruth" / "arrivals.csv").unlink()  # (its rounds follow the true period)
    for folder, expected in ((ds, "emission.period_s = 0.1 s, expected at least 0.18 s for chirps of 0.09 s"),
                             (short, "emission.period_s = 0.03 s, expected at least 0.04 s for chirps of 0.01 s"),
                             (silent, "zero.wav: every sample is 0")):
        for args in (["validate", str(folder)], ["detect", str(folder), "--out", str(tmp_path / "a.csv")],
                     ["run", str(folder), "--out", str(tmp_path / "out")]):
            res = run_cli(*args)
            assert res.returncode == 2 and expected in res.stderr, (args, res.stderr)
            assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "a.csv").exists()


def test_speaker_ids_are_text_but_name_no_path(tmp_path):
    """Ids are any text a CSV row holds (the format: "unique text id"); an id '../../x' made the pf backend
    write outside --out, '#S0' was read back from speakers.csv as a comment."""
    ds = _copy_room(tmp_path)
    _edit(ds / "dataset.toml", 'id = "S1"', 'id = "../../x"')
    _edit(ds / "groundtruth" / "speakers.csv", "\nS1,", "\n../../x,")
    (ds / "groundtruth" / "arrivals.csv").unlink()  # (its ids too; optional)
    out = tmp_path / "deep" / "er" / "out"
    res = run_cli("run", str(ds), "--backend", "pf", "--out", str(out), "--no-progress")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (out / "maps").iterdir() if p.suffix == ".npy") == ["S2.npy", "S3.npy", "_.._x_0.npy"]
    assert not list(tmp_path.glob("**/x.npy")) and "../../x" in (out / "speakers.csv").read_text()
    _edit(ds / "dataset.toml", 'id = "../../x"', 'id = "#S1"')
    res = run_cli("validate", str(ds))
    assert res.returncode == 2 and "key 'speakers[1].id' = '#S1', expected a text id that a CSV row holds" in res.stderr


def test_outputs_never_replace_the_dataset_own_files(tmp_path):
    ds = _copy_room(tmp_path)
    before = (ds / "groundtruth" / "speakers.csv").read_text()
    res = run_cli("detect", str(ds), "--force", "--out", str(ds / "audio.flac"))
    assert res.returncode == 2 and "is one of the dataset's own input files" in res.stderr
    res = run_cli("run", str(ds), "--out", str(ds / "groundtruth"))
    assert res.returncode == 2 and "is the dataset's own folder (or its groundtruth/)" in res.stderr
    assert (ds / "groundtruth" / "speakers.csv").read_text() == before
    assert run_cli("validate", str(ds)).returncode == 0


def test_odometry_gap_refused(tmp_path):
    """12 s without odometry rows used to be interpolated in a straight line: 85 cm RMSE, exit 0."""
    ds = _copy_room(tmp_path)
    lines = (ds / "odometry.csv").read_text().splitlines()
    (ds / "odometry.csv").write_text("\n".join(lines[:300] + lines[900:]) + "\n")
    res = run_cli("run", str(ds), "--out", str(tmp_path / "out"), "--no-progress")
    assert res.returncode == 2 and "odometry.csv: no rows between t = 5.96 and 17.98 s" in res.stderr
    assert not (tmp_path / "out").exists()


def test_compare_goes_on_after_an_internal_error(tmp_path, monkeypatch):
    """A run that fails for any reason is a row of the report (an unexpected exception used to end compare
    with a traceback and a half-written folder)."""
    import fgslam.compare as cmp

    real = cmp.run_dataset

    def flaky(ds, backend, out, **kw):
        if backend == "isam2":
            raise ValueError("simulated defect")
        return real(ds, backend, out, **kw)

    monkeypatch.setattr(cmp, "run_dataset", flaky)
    result = cmp.compare([DATA / "room2d"], ["batch", "isam2"], out_dir=tmp_path / "cmp", progress=False)
    assert result.failed == ["isam2 on room2d"]
    summary = result.md_path.read_text()
    assert "internal error (ValueError: simulated defect)" in summary
    assert (tmp_path / "cmp" / "room2d" / "batch" / "trajectory.tum").is_file()
