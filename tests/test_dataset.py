"""Dataset format: round trips (by hand and hypothesis-driven) and refusal of malformed input.

Every malformed input must raise :class:`DatasetError` whose message names the
file and the line or key at fault.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgslam.errors import AudioError, DatasetError
from fgslam.tools.dataset import (Arrivals, Chirp, Dataset, Emission, GroundTruth, OdometryNoise, Speaker,
                                  StartPrior, Tdoa, Track, load_dataset, save_dataset)

FS_HZ = 48000

TOML = """\
format = "fgslam-dataset"
version = 1
name = "hand"
dimension = 2
speed_of_sound_mps = 343.0
future_key = "kept"

[audio]
file = "audio.wav"
channel = 1

[emission]
period_s = 0.25
first_s = 0.10
clock = "stable"

[[speakers]]
id = "S0"
position = [0.0, 0.0]
position_sigma_m = 0.0
latency_s = 0.0
[speakers.chirp]
kind = "lfm"
f0_hz = 17000.0
f1_hz = 18500.0
duration_s = 0.010
taper = 0.2
amplitude = 1.0

[[speakers]]
id = "S1"
[speakers.chirp]
kind = "file"
file = "chirp_S1.wav"

[start]
position = [1.0, 0.5]
sigma_m = 0.05

[odometry]
sigma_per_m = 0.02
sigma_yaw_per_m = 0.01
"""

FILES = {
    "arrivals.csv": "# frontend output\nround,speaker,t_s,snr_db,quality\n0,S0,0.1,20.5,0.9\n0,S1,0.105,18,0.8\n1,S0,0.35,21,0.9\n",
    "tdoa.csv": "t_s,speaker_a,speaker_b,range_diff_m,sigma_m\n0.1,S0,S1,0.25,0.05\n0.2,S1,S0,-0.2,0.05\n",
    "odometry.csv": "t_s,x_m,y_m,yaw_rad\n0.0,0,0,0\n0.1,0.05,0.0,0.01\n0.2,0.1,0.001,0.02\n",
    "groundtruth/trajectory.csv": "t_s,x_m,y_m\n0.0,1.0,0.5\n0.1,1.05,0.5\n",
    "groundtruth/speakers.csv": "speaker,x_m,y_m\nS0,0,0\nS1,3.0,2.0\n",
    "groundtruth/arrivals.csv": "round,speaker,t_s\n0,S0,0.1\n0,S1,0.105\n",
}


def write_hand_dataset(root: Path, toml: str = TOML, files: dict[str, str] | None = None) -> Path:
    """A dataset written by hand from the spec, not by fgslam (stereo audio, mic on channel 1)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.toml").write_text(toml)
    for name, text in (FILES if files is None else files).items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    rng = np.random.default_rng(0)
    sf.write(root / "audio.wav", rng.normal(scale=0.1, size=(FS_HZ, 2)), FS_HZ)
    sf.write(root / "chirp_S1.wav", rng.normal(scale=0.1, size=480), FS_HZ)
    return root


def test_hand_written_dataset_loads(tmp_path):
    ds = load_dataset(write_hand_dataset(tmp_path / "d"))
    assert ds.dimension == 2 and ds.speaker_ids == ["S0", "S1"]
    assert ds.audio.fs_hz == FS_HZ and ds.audio.channel == 1 and ds.audio.read(0, 10).shape == (10,)
    assert sum(len(b) for b in ds.audio.blocks(4096)) == FS_HZ
    # one buffer reused: the same samples (channel 1 of 2; the last block shorter)
    assert np.array_equal(np.concatenate([b.copy() for b in ds.audio.blocks(4096, reuse=True)]), ds.audio.read())
    assert ds.emission.period_s == 0.25 and ds.emission.clock == "stable"
    np.testing.assert_array_equal(ds.arrivals.round, [0, 0, 1])
    np.testing.assert_array_equal(ds.arrivals.speaker, [0, 1, 0])
    assert ds.arrivals.snr_db[1] == 18.0 and list(ds.arrivals.extra) == ["quality"]
    assert ds.tdoa.speaker_a.tolist() == [0, 1] and ds.tdoa.sigma_m.tolist() == [0.05, 0.05]
    assert ds.odometry.position_m.shape == (3, 2) and ds.odometry.yaw_rad[2] == 0.02
    np.testing.assert_array_equal(ds.truth.speakers["S1"], [3.0, 2.0])
    assert ds.start.sigma_m == 0.05 and ds.odometry_noise.sigma_per_m == 0.02
    assert ds.speakers[1].chirp.kind == "file" and ds.speakers[0].position is not None
    assert ds.extra == {"future_key": "kept"}


def test_round_trip_every_file(tmp_path):
    ds = load_dataset(write_hand_dataset(tmp_path / "a"))
    save_dataset(ds, tmp_path / "b")
    back = load_dataset(tmp_path / "b")
    assert_same(ds, back)
    assert (tmp_path / "b" / "audio.wav").is_file() and (tmp_path / "b" / "chirp_S1.wav").is_file()


def assert_same(a: Dataset, b: Dataset) -> None:
    assert (a.name, a.dimension, a.speed_of_sound_mps, a.extra) == (b.name, b.dimension, b.speed_of_sound_mps, b.extra)
    assert a.emission == b.emission and a.odometry_noise == b.odometry_noise
    assert [s.id for s in a.speakers] == [s.id for s in b.speakers]
    for sa, sb in zip(a.speakers, b.speakers):
        assert (sa.position is None) == (sb.position is None)
        if sa.position is not None:
            np.testing.assert_array_equal(sa.position, sb.position)
        assert sa.chirp == sb.chirp and sa.latency_s == sb.latency_s and sa.position_sigma_m == sb.position_sigma_m
    for x, y in ((a.arrivals, b.arrivals), (a.tdoa, b.tdoa), (a.odometry, b.odometry),
                 (a.truth.trajectory, b.truth.trajectory), (a.truth.arrivals, b.truth.arrivals)):
        assert (x is None) == (y is None)
        if x is not None:
            for name, value in vars(x).items():
                other = getattr(y, name)
                if isinstance(value, dict):
                    assert value.keys() == other.keys()
                    for key in value:
                        np.testing.assert_array_equal(value[key], other[key])
                elif value is None:
                    assert other is None
                else:
                    np.testing.assert_array_equal(value, other)
    assert (a.truth.speakers is None) == (b.truth.speakers is None)
    if a.truth.speakers:
        for key in a.truth.speakers:
            np.testing.assert_array_equal(a.truth.speakers[key], b.truth.speakers[key])


# ------------------------------------------------------------------ hypothesis round trip
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def datasets(draw) -> Dataset:
    dim = draw(st.sampled_from([2, 3]))
    n_spk = draw(st.integers(1, 5))
    ids = draw(st.lists(st.text("abcXYZ019_-", min_size=1, max_size=6), min_size=n_spk, max_size=n_spk,
                        unique=True))
    vec = st.lists(finite, min_size=dim, max_size=dim).map(np.array)

    def sweep() -> Chirp:
        f0_hz = draw(st.floats(1, 20000))
        return Chirp(f0_hz=f0_hz, f1_hz=draw(st.floats(1, 20000).filter(lambda f: f != f0_hz)),
                     duration_s=draw(st.floats(1e-4, 1)), taper=draw(st.floats(0, 1)))

    positions = [draw(st.none() | vec) for _ in ids]
    speakers = [Speaker(id=i, position=pos,  # (a sigma belongs to a known position: without one it is refused)
                        position_sigma_m=0.0 if pos is None else draw(st.floats(0, 10)),
                        latency_s=draw(st.none() | finite), chirp=sweep())
                for i, pos in zip(ids, positions)]

    def times(n, strict):
        t = np.cumsum(draw(st.lists(st.floats(1e-3 if strict else 0, 10), min_size=n, max_size=n)))
        return t.astype(np.float64)

    n = draw(st.integers(1, 30))
    rounds = np.array(sorted(draw(st.lists(st.integers(0, 10_000), min_size=n, max_size=n, unique=True))))
    period_s = draw(st.floats(1e-3, 10))
    offset_s = np.array(draw(st.lists(st.floats(0, 0.2), min_size=n, max_size=n))) * period_s
    arrivals = Arrivals(round=rounds, speaker=np.zeros(n, dtype=np.int64),
                        t_s=rounds * period_s + offset_s,  # on the emission schedule, as the loader checks
                        snr_db=draw(st.none() | st.just(np.linspace(0, 30, n))))
    m = draw(st.integers(1, 30))
    tdoa = None
    if n_spk > 1:
        tdoa = Tdoa(t_s=times(m, strict=False), speaker_a=np.zeros(m, dtype=np.int64),
                    speaker_b=np.ones(m, dtype=np.int64),
                    range_diff_m=np.array(draw(st.lists(finite, min_size=m, max_size=m))))
    k = draw(st.integers(1, 30))
    odo = Track(t_s=times(k, strict=True), position_m=np.array(draw(st.lists(
        st.lists(finite, min_size=dim, max_size=dim), min_size=k, max_size=k))),
        yaw_rad=draw(st.none() | st.just(np.linspace(-3, 3, k))))
    return Dataset(name=draw(st.text("abc-_0123", min_size=1, max_size=10)), dimension=dim, speakers=speakers,
                   speed_of_sound_mps=draw(st.floats(300, 360)),
                   emission=Emission(period_s=period_s, first_s=draw(st.none() | finite),
                                     clock=draw(st.sampled_from(["stable", "unknown"]))),
                   start=draw(st.none() | vec.map(lambda p: StartPrior(p, 0.1))),
                   odometry_noise=draw(st.none() | st.just(OdometryNoise(0.02, 0.01))),
                   arrivals=arrivals, tdoa=tdoa, odometry=odo,
                   truth=GroundTruth(trajectory=Track(odo.t_s, odo.position_m), speakers={i: np.zeros(dim) for i in ids},
                                     arrivals=Arrivals(arrivals.round, arrivals.speaker, arrivals.t_s)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ds=datasets())
def test_hypothesis_round_trip(tmp_path_factory, ds):
    root = tmp_path_factory.mktemp("h")
    save_dataset(ds, root)
    assert_same(ds, load_dataset(root))


# ------------------------------------------------------------------ malformed input
def _toml(old: str, new: str) -> str:
    assert old in TOML, old
    return TOML.replace(old, new, 1)


MALFORMED_TOML = [
    ("missing key", _toml('dimension = 2\n', ''), "dataset.toml: key 'dimension' is missing"),
    ("wrong type", _toml('period_s = 0.25', 'period_s = "fast"'), "key 'emission.period_s' = 'fast', expected a number"),
    ("negative period", _toml('period_s = 0.25', 'period_s = -1.0'), "key 'emission.period_s' = -1.0, expected a positive"),
    ("newer version", _toml('version = 1', 'version = 2'), "key 'version' = 2 is newer"),
    ("wrong format", _toml('format = "fgslam-dataset"', 'format = "other"'), "key 'format' = 'other'"),
    ("bad dimension", _toml('dimension = 2', 'dimension = 4'), "key 'dimension' = 4, expected 2 or 3"),
    ("malformed TOML", _toml('version = 1', 'version = = 1'), "dataset.toml: malformed TOML"),
    ("duplicate speaker id", _toml('id = "S1"', 'id = "S0"'), "'speakers[1].id' = 'S0' is a duplicate"),
    ("3D position in 2D", _toml('position = [0.0, 0.0]', 'position = [0.0, 0.0, 1.0]'),
     "key 'speakers[0].position' = [0.0, 0.0, 1.0], expected 2 numbers"),
    ("unknown clock", _toml('clock = "stable"', 'clock = "atomic"'), "key 'emission.clock' = 'atomic'"),
    ("unknown chirp kind", _toml('kind = "lfm"', 'kind = "sine"'), "key 'speakers[0].chirp.kind' = 'sine'"),
    ("channel out of range", _toml('channel = 1', 'channel = 5'), "key 'audio.channel' = 5, but audio.wav has 2"),
    ("chirp above Nyquist", _toml('f1_hz = 18500.0', 'f1_hz = 30000.0'), "above the Nyquist frequency"),
    ("tone, not a sweep", _toml('f1_hz = 18500.0', 'f1_hz = 17000.0'),
     "keys 'speakers[0].chirp.f0_hz' and 'speakers[0].chirp.f1_hz' are both 17000 Hz"),
    ("taper out of range", _toml('taper = 0.2', 'taper = 1.5'), "key 'speakers[0].chirp.taper' = 1.5"),
    ("nan in toml", _toml('sigma_m = 0.05', 'sigma_m = nan'), "key 'start.sigma_m' = nan, expected a finite"),
    ("no speakers", TOML[:TOML.index("[[speakers]]")], "no [[speakers]] tables"),
    ("missing emission with audio", _toml('[emission]\nperiod_s = 0.25\nfirst_s = 0.10\nclock = "stable"\n', ''),
     "missing table [emission]"),
    ("missing audio file", _toml('file = "audio.wav"', 'file = "nothere.flac"'), "nothere.flac: not found"),
    ("missing chirp for audio", _toml('[speakers.chirp]\nkind = "file"\nfile = "chirp_S1.wav"\n', ''),
     "missing table [speakers[1].chirp]"),
]

MALFORMED_CSV = [
    ("unknown speaker id", "arrivals.csv", "round,speaker,t_s\n0,S0,0.1\n0,S9,0.2\n", "arrivals.csv: line 3: unknown speaker id 'S9'"),
    ("nan in csv", "arrivals.csv", "round,speaker,t_s\n0,S0,nan\n", "arrivals.csv: line 2: column 't_s' = 'nan', expected a finite"),
    ("not a number", "odometry.csv", "t_s,x_m,y_m\n0,0,abc\n", "odometry.csv: line 2: column 'y_m' = 'abc', expected a number"),
    ("non-monotonic time", "odometry.csv", "t_s,x_m,y_m\n0,0,0\n0.2,0,0\n0.1,0,0\n", "odometry.csv: line 4: t_s = 0.1 after 0.2"),
    ("missing column", "tdoa.csv", "t_s,speaker_a,range_diff_m\n0,S0,1\n", "tdoa.csv: line 1: missing column 'speaker_b'"),
    ("empty file", "groundtruth/trajectory.csv", "", "groundtruth/trajectory.csv: empty file"),
    ("header only", "arrivals.csv", "round,speaker,t_s\n", "arrivals.csv: no data rows"),
    ("3D columns in 2D", "groundtruth/trajectory.csv", "t_s,x_m,y_m,z_m\n0,0,0,0\n", "column 'z_m' not allowed"),
    ("off the schedule", "arrivals.csv", "round,speaker,t_s\n0,S0,0.1\n1,S0,0.35\n2,S0,0.6\n3,S0,0.85\n90,S0,0.9\n",
     "arrivals.csv: line 6: round 90 at t_s = 0.9 does not fit the emission schedule"),
    ("duplicate arrival", "arrivals.csv", "round,speaker,t_s\n0,S0,0.1\n0,S0,0.2\n", "round 0 speaker 'S0' appears twice"),
    ("fractional round", "arrivals.csv", "round,speaker,t_s\n0.5,S0,0.1\n", "column 'round' = '0.5', expected a non-negative integer"),
    ("ragged row", "tdoa.csv", "t_s,speaker_a,speaker_b,range_diff_m\n0,S0,S1\n", "tdoa.csv: line 2: expected 4 comma-separated"),
    ("same speaker pair", "tdoa.csv", "t_s,speaker_a,speaker_b,range_diff_m\n0,S0,S0,1\n", "speaker_a = speaker_b = 'S0'"),
    ("unknown truth speaker", "groundtruth/speakers.csv", "speaker,x_m,y_m\nS7,0,0\n", "unknown speaker id 'S7'"),
    ("negative sigma", "tdoa.csv", "t_s,speaker_a,speaker_b,range_diff_m,sigma_m\n0,S0,S1,1,-1\n", "sigma_m = -1.0, expected a positive number"),
]


@pytest.mark.parametrize("toml,expected", [c[1:] for c in MALFORMED_TOML], ids=[c[0] for c in MALFORMED_TOML])
def test_malformed_toml_refused(tmp_path, toml, expected):
    root = write_hand_dataset(tmp_path / "d", toml=toml)
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name,text,expected", [c[1:] for c in MALFORMED_CSV], ids=[c[0] for c in MALFORMED_CSV])
def test_malformed_csv_refused(tmp_path, name, text, expected):
    root = write_hand_dataset(tmp_path / "d", files={**FILES, name: text})
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    assert expected in str(err.value)
    assert str(err.value).startswith(name)


def test_csv_with_byte_order_mark_loads(tmp_path):
    """Spreadsheets export CSV with a UTF-8 byte order mark; it is not part of the first column's name."""
    files = {**FILES, "odometry.csv": "\ufeff" + FILES["odometry.csv"]}
    ds = load_dataset(write_hand_dataset(tmp_path / "d", files=files))
    assert ds.odometry.t_s.tolist() == [0.0, 0.1, 0.2]


def test_unreadable_audio_refused(tmp_path):
    root = write_hand_dataset(tmp_path / "d")
    (root / "audio.wav").write_bytes(b"RIFF....not audio at all")
    with pytest.raises(AudioError, match=r"audio.wav: unreadable audio"):
        load_dataset(root)


def test_chirp_file_wrong_rate_refused(tmp_path):
    root = write_hand_dataset(tmp_path / "d")
    sf.write(root / "chirp_S1.wav", np.zeros(100), 44100)
    with pytest.raises(AudioError, match=r"chirp_S1.wav: sample rate 44100 Hz, expected the recording's 48000 Hz"):
        load_dataset(root)


def test_no_measurements_refused(tmp_path):
    toml = TOML[:TOML.index("[audio]")] + TOML[TOML.index("[emission]"):]
    files = {k: v for k, v in FILES.items() if k not in ("arrivals.csv", "tdoa.csv")}
    with pytest.raises(DatasetError, match="no measurements"):
        load_dataset(write_hand_dataset(tmp_path / "d", toml=toml, files=files))


def test_missing_toml_and_not_a_folder(tmp_path):
    with pytest.raises(DatasetError, match="dataset.toml: not found"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="not a folder"):
        load_dataset(tmp_path / "nope")


def test_writing_is_atomic(tmp_path, monkeypatch):
    """A failure while writing leaves the previous file intact and no temporary file behind."""
    ds = load_dataset(write_hand_dataset(tmp_path / "a"))
    out = tmp_path / "b"
    save_dataset(ds, out)
    before = (out / "arrivals.csv").read_text()
    ds.arrivals.t_s = ds.arrivals.t_s[:1]  # ragged columns make the writer fail mid-way
    with pytest.raises(IndexError):
        save_dataset(ds, out)
    assert (out / "arrivals.csv").read_text() == before
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]
