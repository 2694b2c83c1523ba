"""Online mode: streaming frontend + incremental iSAM2 against the batch solve, lossy sources, Ctrl-C.

Tolerances (physical units):

* online vs batch on the same (streamed) arrivals: every pose and every
  speaker within ``ONLINE_VS_BATCH_M`` = 1 cm (the issue's target); the final polish
  ends in the batch solve's own optimum, poses and speakers within ``POLISH_VS_BATCH_M`` = 0.5 mm
  (both pass through the Huber optimum: 1.3 mm apart without it on this sample); iSAM2's
  own last estimate (before the final batch polish) within ``ISAM2_ALONE_M`` = 2 cm
  at the default 15 s lag, without relinearisation while streaming (measured 11.5 mm:
  the rounds that left the window keep their estimate as streamed; 6.9 mm with a
  relinearisation check every 5 updates; 3.9 mm at 30 s, where no round of
  this 30 s sample leaves the window; ``LAG_ALONE_M`` = 5 cm for a 10 s fixed lag,
  whose old poses are frozen while the map still moves by ~3 cm on this short sample);
* after dropped blocks and a silent gap, the poses of the last
  ``RECOVER_SPAN_S`` = 5 s within ``RECOVERED_M`` = 2 cm of the undisturbed run
  (both then see the same audio; the undisturbed run is itself 1-5 cm from truth
  near the end of this 30 s sample);
* interrupted runs: every written pose within ``INTERRUPTED_M`` = 10 cm of truth
  (20 cm for a stream that ends after 2 m of path, where the batch solution is that loose).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from fgslam.backend.solve import solve_batch
from fgslam.cli.main import main
from fgslam.core.metrics import interpolate_track
from fgslam.errors import AudioError
from fgslam.online import run as online_run
from fgslam.online.run import run_online
from fgslam.runner import load_run_config
from fgslam.online.source import (ArraySource, Block, OdometryStream, RecordingSource, SoundDeviceSource,
                                  load_description)
from fgslam.tools.csvtable import read_table
from fgslam.tools.dataset import Arrivals, load_dataset, replace
from fgslam.tools.results import read_tum

DATA = Path(__file__).resolve().parents[1] / "data"
ONLINE_VS_BATCH_M = 0.01
POLISH_VS_BATCH_M = 0.5e-3
ISAM2_ALONE_M = 0.02
LAG_ALONE_M = 0.05
RECOVERED_M = 0.02
RECOVER_SPAN_S = 5.0
INTERRUPTED_M = 0.10
#: a shorter bootstrap window (6 s of this sample, 3 m of path) keeps the lossy-stream tests short
SHORT = {"init": {"window_rounds": 60}}


@pytest.fixture(scope="module")
def room():
    return load_dataset(DATA / "room2d")


@pytest.fixture(scope="module")
def full_run(room, tmp_path_factory):
    out = tmp_path_factory.mktemp("online")
    metrics = run_online(room, out, None, speed=None)
    return out, metrics


def _arrivals(out: Path, ds) -> Arrivals:
    t = read_table(out / "arrivals.csv", "arrivals.csv", {"round": "int", "speaker": "str", "t_s": "float"},
                   ["round", "speaker", "t_s"])
    spk = np.array([ds.speaker_index(s) for s in t.columns["speaker"]])
    return Arrivals(round=t.columns["round"], speaker=spk, t_s=t.columns["t_s"])


def _truth_error(ds, t_s, xyz):
    truth = ds.truth.trajectory
    return np.linalg.norm(xyz[:, :ds.dimension] - interpolate_track(t_s, truth.t_s, truth.position_m), axis=1)


def test_online_equals_batch_on_the_same_arrivals(room, full_run):
    out, metrics = full_run
    online = metrics["info"]["online"]
    assert not online["interrupted"] and online["gaps"] == 0
    assert online["latency_ms"]["n"] > 100  # one pose per round after the bootstrap
    batch = solve_batch(replace(room, arrivals=_arrivals(out, room)), load_run_config(None))
    t_s, xyz = read_tum(out / "trajectory.tum")
    assert np.allclose(t_s, batch.t_s, atol=1e-6)
    assert np.linalg.norm(xyz[:, :2] - batch.position_m, axis=1).max() < POLISH_VS_BATCH_M
    assert batch.info["huber_detour"]  # the sample's echoes
    spk = read_table(out / "speakers.csv", "speakers.csv", {"speaker": "str", "x_m": "float", "y_m": "float"},
                     ["speaker", "x_m", "y_m"])
    for sid, x, y in zip(spk.columns["speaker"], spk.columns["x_m"], spk.columns["y_m"]):
        assert np.hypot(x - batch.speakers[sid][0], y - batch.speakers[sid][1]) < POLISH_VS_BATCH_M, sid
    # the results a 'fgslam run' writes
    assert {"trajectory.tum", "speakers.csv", "metrics.json", "config.toml", "arrivals.csv"} <= \
        {p.name for p in out.iterdir()}
    assert metrics["trajectory"]["rmse_m"] < 0.05
    assert metrics["info"]["final_polish"]["moved_max_m"] < ISAM2_ALONE_M


def test_fixed_lag_smoother_marginalises_and_ends_at_the_batch_solution(room, tmp_path):
    metrics = run_online(room, tmp_path, {"online": {"lag_s": 10.0}}, speed=None)
    info = metrics["info"]
    assert info["backend"] == "online-fixed-lag" and info["marginalised_rounds"] > 150
    assert info["final_polish"]["moved_max_m"] < LAG_ALONE_M
    batch = solve_batch(replace(room, arrivals=_arrivals(tmp_path, room)), load_run_config(None))
    t_s, xyz = read_tum(tmp_path / "trajectory.tum")
    assert np.linalg.norm(xyz[:, :2] - batch.position_m, axis=1).max() < ONLINE_VS_BATCH_M


class _Lossy:
    """The recording with some blocks dropped (a jump in ``start``) and a span zeroed (silence)."""

    def __init__(self, ds, drop_s: list[float], silent_s: tuple[float, float], end_s: float):
        self.inner = RecordingSource(ds.audio, 4096, None)
        self.fs_hz = self.inner.fs_hz
        self.drop_s, self.silent_s, self.end_s = drop_s, silent_s, end_s

    def __iter__(self):
        for b in self.inner:
            t0, t1 = b.start / self.fs_hz, (b.start + len(b.samples)) / self.fs_hz
            if t0 >= self.end_s:
                return
            if any(t0 <= d < t1 for d in self.drop_s):
                continue
            s = b.samples.copy()
            lo = int(np.clip(self.silent_s[0] * self.fs_hz - b.start, 0, len(s)))
            hi = int(np.clip(self.silent_s[1] * self.fs_hz - b.start, 0, len(s)))
            s[lo:hi] = 0.0
            yield Block(b.start, s)


def test_dropped_blocks_and_silent_gap_keep_running_and_recover(room, full_run, tmp_path):
    source = _Lossy(room, drop_s=[16.2, 16.9, 20.5], silent_s=(17.5, 19.0), end_s=40.0)
    metrics = run_online(room, tmp_path, None, source=source)
    online = metrics["info"]["online"]
    assert online["gaps"] == 3 and not online["interrupted"]
    assert online["latency_ms"]["n"] > 100  # a pose per round after the gap too
    t_s, xyz = read_tum(tmp_path / "trajectory.tum")
    silent = (t_s > 17.5 + 0.02) & (t_s < 19.0 - 0.02)
    assert not silent.any()  # nothing invented inside the silence
    # after the gap: the same track as the undisturbed run, to the end of the recording
    t_ref, xyz_ref = read_tum(full_run[0] / "trajectory.tum")
    assert t_s.max() == pytest.approx(t_ref.max(), abs=1e-3)
    late = t_s > t_s.max() - RECOVER_SPAN_S
    ref = np.column_stack([np.interp(t_s[late], t_ref, xyz_ref[:, a]) for a in range(2)])
    assert np.linalg.norm(xyz[late, :2] - ref, axis=1).max() < RECOVERED_M


class _InterruptAt:
    """A recording source that raises Ctrl-C (SIGINT to this process) once ``at_s`` of stream has passed."""

    def __init__(self, ds, at_s: float, block_size: int = 4096, speed=None):
        self.inner = RecordingSource(ds.audio, block_size, speed)
        self.fs_hz, self.at_s = self.inner.fs_hz, at_s

    def __iter__(self):
        for b in self.inner:
            yield b
            if (b.start + len(b.samples)) / self.fs_hz >= self.at_s:
                os.kill(os.getpid(), signal.SIGINT)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to self")
def test_ctrl_c_writes_valid_results_and_exits_130(room, tmp_path, monkeypatch, capsys):
    at_s = 8.5
    monkeypatch.setattr(online_run, "RecordingSource", lambda audio, bs, speed: _InterruptAt(room, at_s, bs))
    out = tmp_path / "out"
    config = tmp_path / "short.toml"
    config.write_text("[init]\nwindow_rounds = 60\n")
    assert main(["online", str(DATA / "room2d"), "--out", str(out), "--speed", "max", "--no-status",
                 "--config", str(config)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"fgslam online: interrupted, results so far written to {out}"
    t_s, xyz = read_tum(out / "trajectory.tum")
    assert 75 <= len(t_s) <= 86 and t_s.max() < at_s + 0.1  # up to the last block pushed
    assert _truth_error(room, t_s, xyz).max() < INTERRUPTED_M
    spk = read_table(out / "speakers.csv", "speakers.csv", {"speaker": "str"}, ["speaker"])
    assert list(spk.columns["speaker"]) == room.speaker_ids
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["info"]["online"]["interrupted"] is True
    assert (out / "config.toml").read_text().startswith("[run]")


def test_stream_ending_before_the_bootstrap_window_still_estimates(room, tmp_path):
    fs = room.audio.fs_hz
    source = ArraySource(room.audio.read(0, int(4.5 * fs)), fs, 4096)
    metrics = run_online(room, tmp_path, SHORT, source=source)
    t_s, xyz = read_tum(tmp_path / "trajectory.tum")
    assert 35 <= len(t_s) < 60  # fewer rounds than the 60-round window: bootstrapped at the end
    assert metrics["info"]["online"]["latency_ms"]["n"] == 0
    # with 2 m of path the solution itself is loose (~10 cm); what the run wrote is that solution
    batch = solve_batch(replace(room, arrivals=_arrivals(tmp_path, room)), load_run_config(SHORT))
    assert np.linalg.norm(xyz[:, :2] - batch.position_m, axis=1).max() < ONLINE_VS_BATCH_M
    assert _truth_error(room, t_s, xyz).max() < 2 * INTERRUPTED_M


def test_odometry_stream_hands_out_only_the_past(room):
    odo = OdometryStream(room.odometry)
    part = odo.until(1.0)
    assert part.t_s.max() <= 1.0 and part.t_s.max() > 1.0 - 0.021
    window = odo.until(5.0, since_s=4.0)
    assert window.t_s[0] <= 4.0 < window.t_s[1] and window.t_s[-1] <= 5.0
    assert odo.until(0.0) is None  # a single sample is no odometry yet


def test_recording_source_blocks_are_the_recording_cut_at_block_size(room):
    # chunked decoding (several blocks per file read) hands out exactly the block-by-block reads:
    # consecutive starts, every block full but the last, samples bit-identical to Audio.read
    n = 700  # does not divide RecordingSource.CHUNK_SAMPLES: chunk ends are not block ends of the default size
    blocks = list(RecordingSource(room.audio, n, None))
    starts = np.array([b.start for b in blocks])
    assert np.array_equal(starts, np.arange(len(blocks)) * n)
    assert all(len(b.samples) == n for b in blocks[:-1]) and 1 <= len(blocks[-1].samples) <= n
    assert starts[-1] + len(blocks[-1].samples) == room.audio.frames
    for i in (0, 1, RecordingSource.CHUNK_SAMPLES // n, RecordingSource.CHUNK_SAMPLES // n + 1, len(blocks) - 1):
        b = blocks[i]
        assert np.array_equal(b.samples, room.audio.read(b.start, len(b.samples)))


def test_live_source_without_sounddevice_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "sounddevice", None)  # import fails
    with pytest.raises(AudioError, match=r"^install sounddevice to use --input"):
        next(iter(SoundDeviceSource(0)))


def test_live_source_feeds_blocks_and_rebases_after_overflow(monkeypatch):
    """A fake sounddevice whose stream calls back from its own thread, like PortAudio."""
    fs, n = 48000.0, 1024
    calls = []

    class Status:
        def __init__(self, overflow):
            self.input_overflow = overflow

    class InputStream:
        def __init__(self, device, channels, samplerate, blocksize, dtype, callback):
            self.cb, self.channels = callback, channels
            calls.append((device, channels, samplerate, blocksize))

        def __enter__(self):
            def play():
                t = 100.0
                for i in range(5):
                    if i == 3:
                        t += 2 * n / fs  # two blocks lost inside PortAudio
                    data = np.full((n, self.channels), i, dtype=np.float32)
                    self.cb(data, n, types.SimpleNamespace(inputBufferAdcTime=t), Status(i == 3))
                    t += n / fs
            self.thread = threading.Thread(target=play)
            self.thread.start()
            return self

        def __exit__(self, *exc):
            self.thread.join()

    fake = types.SimpleNamespace(
        InputStream=InputStream, PortAudioError=RuntimeError,
        query_devices=lambda device, kind: {"name": "fake card", "max_input_channels": 2})
    monkeypatch.setitem(sys.modules, "sounddevice", fake)
    src = SoundDeviceSource("fake", fs, n, channel=1)
    blocks = []
    for b in src:
        blocks.append(b)
        if len(blocks) == 5:
            break
    assert calls == [("fake", 2, fs, n)]
    assert [b.start for b in blocks] == [0, n, 2 * n, 5 * n, 6 * n]
    assert [float(b.samples[0]) for b in blocks] == [0, 1, 2, 3, 4] and blocks[0].samples.dtype == np.float64
    assert src.overflows == 1
    with pytest.raises(AudioError, match="channel 2 asked"):
        next(iter(SoundDeviceSource("fake", fs, n, channel=2)))


def test_description_only_folder_loads_for_live_input(tmp_path):
    text = (DATA / "room2d" / "dataset.toml").read_text()
    (tmp_path / "dataset.toml").write_text(text)
    ds = load_description(tmp_path)
    assert ds.audio is None and ds.emission.period_s == 0.1 and len(ds.speakers) == 4
    assert ds.root == tmp_path


def test_pacing_follows_real_time(room):
    fs = 48000.0
    src = ArraySource(np.zeros(int(0.3 * fs)), fs, 4800, speed=1.0)
    t0 = time.perf_counter()
    n = sum(len(b.samples) for b in src)
    assert n == int(0.3 * fs)
    assert 0.28 <= time.perf_counter() - t0 < 0.6
