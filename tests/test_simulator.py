"""Simulator physics: written truth equals geometry, chirps are where the truth says, runs repeat.

Tolerances (physical units):
* true arrival = emission + latency + distance / c to ARRIVAL_TOL_S;
* a plain matched filter (envelope peak, parabolic interpolation) finds each chirp
  in a dry room within MF_MEDIAN_TOL_S (median) and MF_MAX_TOL_S (max).
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
import scipy.signal

from fgslam.core.metrics import interpolate_track
from fgslam.errors import ConfigError, FgslamError
from fgslam.sim import Scenario, simulate
from fgslam.tools.dataset import load_dataset
from frontend.chirps import waveform

ARRIVAL_TOL_S = 1e-4
MF_MEDIAN_TOL_S = 10e-6   # 3.4 mm
MF_MAX_TOL_S = 50e-6      # 1.7 cm: a plain envelope peak is biased; the frontend does better


@pytest.fixture(scope="module")
def dry(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "dry"
    simulate(Scenario(seed=3, duration_s=3.0, rt60_s=0.0, snr_db=30, latency_ms=0.5, clock_drift_ppm=50),
             out, progress=False)
    return load_dataset(out)


def test_true_arrivals_follow_geometry_clock_and_latency(dry):
    truth = tomllib.loads((dry.root / "groundtruth" / "simulation.toml").read_text())["truth"]
    period = dry.emission.period_s
    arr = dry.truth.arrivals
    emit = (dry.emission.first_s + truth["clock_offset_s"]
            + arr.round * period * (1 + truth["clock_drift_ppm"] * 1e-6))
    latency = np.array([truth["latency_s"][dry.speakers[j].id] for j in arr.speaker])
    mic = interpolate_track(arr.t_s, dry.truth.trajectory.t_s, dry.truth.trajectory.position_m)
    spk = np.array([dry.truth.speakers[dry.speakers[j].id] for j in arr.speaker])
    predicted = emit + latency + np.linalg.norm(mic - spk, axis=1) / dry.speed_of_sound_mps
    assert np.max(np.abs(predicted - arr.t_s)) < ARRIVAL_TOL_S
    assert len(arr) == 4 * len(np.unique(arr.round))
    assert np.ptp(latency) > 0  # latencies were applied


def test_matched_filter_finds_each_chirp_at_the_true_arrival(dry):
    x = dry.audio.read()
    fs = dry.audio.fs_hz
    errors = []
    for j, spk in enumerate(dry.speakers):
        w = waveform(spk.chirp, fs)
        env = np.abs(scipy.signal.hilbert(scipy.signal.correlate(x, w, mode="full", method="fft")[len(w) - 1:]))
        for t in dry.truth.arrivals.t_s[dry.truth.arrivals.speaker == j]:
            n = int(t * fs)
            peak = n - 100 + int(np.argmax(env[n - 100:n + 100]))
            a, b, c = env[peak - 1:peak + 2]
            errors.append((peak + 0.5 * (a - c) / (a - 2 * b + c)) / fs - t)
    errors = np.abs(errors)
    assert np.median(errors) < MF_MEDIAN_TOL_S and errors.max() < MF_MAX_TOL_S


def test_same_seed_same_dataset_other_seed_differs(tmp_path):
    sc = Scenario(seed=7, duration_s=1.5, rt60_s=0.2, name="same")
    a, b = simulate(sc, tmp_path / "a", progress=False), simulate(sc, tmp_path / "b", progress=False)
    c = simulate(Scenario(seed=8, duration_s=1.5, rt60_s=0.2), tmp_path / "c", progress=False)
    for name in ("audio.flac", "dataset.toml", "odometry.csv", "groundtruth/arrivals.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "audio.flac").read_bytes() != (c / "audio.flac").read_bytes()


def test_3d_reverberant_dataset_loads(tmp_path):
    out = simulate(Scenario(seed=1, dimension=3, speakers=6, room_m=[8, 6, 3], rt60_s=0.5, duration_s=1.5,
                            snr_db=5, known_speakers=2, drop_rate=0.1), tmp_path / "hall", progress=False)
    ds = load_dataset(out)
    assert ds.dimension == 3 and len(ds.speakers) == 6 and ds.odometry.position_m.shape[1] == 3
    assert sum(s.position is not None for s in ds.speakers) == 2
    z = np.array([p[2] for p in ds.truth.speakers.values()])
    assert np.ptp(z) > 1.0  # speakers at several heights: the vertical is observable
    n_rounds = len(np.unique(ds.truth.arrivals.round))
    assert len(ds.truth.arrivals) < 6 * n_rounds  # dropped chirps have no true arrival


def test_odometry_drifts_in_its_own_frame(dry):
    odo = dry.odometry
    assert np.allclose(odo.position_m[0], 0) and odo.yaw_rad[0] == 0
    truth = interpolate_track(odo.t_s, dry.truth.trajectory.t_s, dry.truth.trajectory.position_m)
    step_truth = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
    step_odo = np.linalg.norm(np.diff(odo.position_m, axis=0), axis=1).sum()
    assert step_odo == pytest.approx(step_truth * 1.02, rel=0.01)  # 2 % default scale error


def test_bad_scenarios_refused(tmp_path):
    with pytest.raises(ConfigError, match="band_hz"):
        Scenario(band_hz=[16000.0, 30000.0])
    with pytest.raises(ConfigError, match="known_speakers"):
        Scenario(speakers=2, known_speakers=3)
    with pytest.raises(ConfigError, match=r"speaker_heights_m\[1\] = 3.0, expected a height"):
        Scenario(dimension=3, speaker_heights_m=[1.0, 3.0])
    with pytest.raises(ConfigError, match="expected it only in 3D"):
        Scenario(dimension=2, speaker_heights_m=[1.0, 2.0])
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="speaker_directivity = .*, expected a pattern coefficient in 0..1"):
            Scenario(speaker_directivity=bad)
    with pytest.raises(ConfigError, match="too short for a"):
        simulate(Scenario(rt60_s=0.05, duration_s=1.0), tmp_path / "short", progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FgslamError, match="exists and is not an empty folder"):
        simulate(Scenario(duration_s=1.0), tmp_path / "full", progress=False)


def test_3d_speaker_heights():
    """3D speakers alternate between the given heights (+-0.1 m), by default 0.4 m from floor and ceiling."""
    from fgslam.sim.simulate import place_speakers

    room = [8.0, 6.0, 3.0]
    default = place_speakers(Scenario(dimension=3, speakers=6, room_m=room), np.random.default_rng(1))
    assert np.all(np.abs(default[:, 2] - np.tile([0.4, 2.6], 3)) <= 0.1)
    mid = place_speakers(Scenario(dimension=3, speakers=6, room_m=room, speaker_heights_m=[1.0, 2.0]),
                         np.random.default_rng(1))
    assert np.all(np.abs(mid[:, 2] - np.tile([1.0, 2.0], 3)) <= 0.1)
    assert np.array_equal(mid[:, :2], default[:, :2])  # the same places on the walls


def test_directional_speaker_weights_each_path_by_its_departure():
    """A cardioid (a = 0.5) 0.3 m from the wall behind it, facing +y: the wall's image leaves backwards (gain 0),
    the facing wall's forwards (1); in a dry room the direct path is half as loud at 90 degrees as on axis."""
    from fgslam.sim.acoustics import Renderer, image_sources
    from frontend.chirps import design_bank

    room, s = [6.0, 4.5, 3.0], np.array([3.0, 0.3, 1.2])
    chirp = design_bank(1)[0]
    im = image_sources(room, s[None, :], 0.3, 48000, 2)[0]
    r = Renderer(chirp, im, 48000, 343.0, axis=np.array([0.0, 1.0, 0.0]), directivity=0.5)
    mic = np.array([3.0, 3.0, 1.2])
    gain = r.pattern(im, mic, np.linalg.norm(mic - im.position_m, axis=1))
    first = im.order == 1
    behind = first & np.isclose(im.position_m[:, 1], -0.3, atol=1e-4)
    facing = first & np.isclose(im.position_m[:, 1], 8.7, atol=1e-4)
    assert behind.sum() == facing.sum() == 1
    assert abs(gain[behind][0]) < 1e-6 and abs(gain[facing][0] - 1.0) < 1e-6
    assert abs(gain[im.order == 0][0] - 1.0) < 1e-9
    # rendered in a dry room: on-axis at 2 m against 90 degrees at 2 m, 1 / (4 pi r) alike
    dry = Renderer(chirp, image_sources(room, s[None, :], 0.0, 48000, 0)[0], 48000, 343.0,
                   axis=np.array([0.0, 1.0, 0.0]), directivity=0.5)
    peaks = []
    for mic in (s + [0.0, 2.0, 0.0], s + [2.0, 0.0, 0.0]):
        out = np.zeros(4800)
        dry.add(out, 0.0, mic)
        peaks.append(np.abs(out).max())
    assert abs(peaks[1] / peaks[0] - 0.5) < 0.01
    assert abs(dry.direct_gain(s + [2.0, 0.0, 0.0], s) - 0.5 / (4 * np.pi * 2.0)) < 1e-12
