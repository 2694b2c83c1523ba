"""``fgslam chirps``: the playback kit of a deployment, played and recorded, is a dataset the frontend reads.

The "room" is a pure delay per speaker (known whole and fractional sample counts) plus white noise;
the kit's own dataset.toml and the recording of its tracks must give back those delays.
"""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from fgslam.cli.main import main
from fgslam.tools.chirpkit import PLAY_ALL, write_kit
from fgslam.tools.dataset import load_dataset
from frontend.chirps import design_bank, emission_track, lfm_at, waveform
from frontend.pipeline import detect

FS_HZ = 48000
PERIOD_S = 0.1
TIME_TOL_S = 0.5e-6  #: arrival time error allowed (0.17 mm), white noise 54 dB below the chirps' peak (0.11 us measured)


def test_kit_recorded_through_delays_gives_the_delays_back(tmp_path):
    rng = np.random.default_rng(3)
    kit = write_kit(tmp_path / "kit", 4, loop_s=3.0, period_s=PERIOD_S, fs_hz=FS_HZ)
    tracks, fs = sf.read(str(tmp_path / "kit" / PLAY_ALL), dtype="float64")
    assert fs == FS_HZ and tracks.shape == (30 * 4800, 4) and kit.n_periods == 30
    assert np.allclose(np.abs(tracks).max(axis=0), 0.5, atol=1e-6)  # the --level default, every channel
    # the mono tracks are the channels of the multichannel file
    for j, sid in enumerate(kit.ids):
        assert np.array_equal(sf.read(str(tmp_path / "kit" / f"play_{sid}.wav"), dtype="float64")[0], tracks[:, j])
    # a recording: each speaker heard through its own delay (2.9-10.3 m), quiet white noise
    delay_s = np.array([0.0084, 0.0153, 0.0211, 0.0300]) + rng.uniform(0, 1 / FS_HZ, 4)
    t_s = np.arange(len(tracks) + 2000) / FS_HZ
    audio = np.zeros_like(t_s)
    for j, c in enumerate(kit.chirps):  # the analytic chirp at its fractional delay, at the tracks' level
        scale = 0.5 / np.abs(waveform(c, FS_HZ)).max()
        for k in range(kit.n_periods):
            audio += scale * lfm_at(c, t_s - k * PERIOD_S - delay_s[j])
    audio += rng.normal(0, 1e-3, len(audio))
    sf.write(str(tmp_path / "kit" / "audio.flac"), 0.9 * audio / np.abs(audio).max(), FS_HZ, subtype="PCM_24")
    ds = load_dataset(tmp_path / "kit")
    arr = detect(ds, progress=False)
    assert len(arr) >= 4 * (kit.n_periods - 1)
    err_s = arr.t_s - (arr.round * PERIOD_S + delay_s[arr.speaker])
    assert np.max(np.abs(err_s)) < TIME_TOL_S, np.max(np.abs(err_s))


def test_emission_track_is_the_chirp_every_period():
    chirp = design_bank(2)[0]
    track = emission_track(chirp, FS_HZ, PERIOD_S, 3)
    one = waveform(chirp, FS_HZ)
    assert track.shape == (3 * 4800,)
    for k in range(3):
        assert np.array_equal(track[k * 4800:k * 4800 + len(one)], one)
        assert not track[k * 4800 + len(one):(k + 1) * 4800].any()
    with pytest.raises(ValueError, match="whole number"):
        emission_track(chirp, FS_HZ, 0.10001, 3)


@pytest.mark.parametrize("args,expected", [
    (["0"], "speakers = 0, expected at least 1"),
    (["4", "--band-hz", "16500", "25000"], "band_hz = [16500.0, 25000.0]"),
    (["4", "--period-s", "0.05"], "chirp_s = 0.03, expected a chirp that period_s = 0.05 can hold"),
    (["4", "--period-s", "0"], "period_s = 0.0, expected a positive period"),
    (["4", "--period-s", "0.10001"], "expected a whole number"),
    (["2", "--ids", "A,A"], "ids = 'A,A', expected 2 different"),
    (["4", "--level", "2"], "level = 2.0"),
    (["2", "--ids", "a/b,c"], "ids = 'a/b,c', expected ids of letters"),  # (they name files)
    (["2", "--ids", "all,b"], "none 'all'"),  # (play_all.wav is the multichannel file)
    (["4", "--loop-s", "inf"], "loop_s = inf"),
    (["4", "--loop-s", "1e7"], "loop_s = 10000000.0"),
    (["4", "--chirp-s", "1e-6"], "expected at least 16 samples"),
    (["3000", "--loop-s", "0.1"], "speakers = 3000, expected few enough"),
    (["4", "--rt60-s", "-1"], "rt60_s = -1.0"),
    (["4", "--fs-hz", "0"], "fs_hz = 0, expected a sample rate"),
])
def test_bad_kit_options_one_line(tmp_path, capsys, args, expected):
    out = tmp_path / "kit"
    assert main(["-q", "chirps", args[0], str(out), *args[1:]]) == 2
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_kit_refuses_a_folder_in_use(tmp_path, capsys):
    (tmp_path / "kit").mkdir()
    (tmp_path / "kit" / "mine.txt").write_text("x")
    assert main(["-q", "chirps", "4", str(tmp_path / "kit")]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "kit").iterdir()] == ["mine.txt"]


def test_kit_folder_name_with_a_line_break_keeps_the_toml_valid(tmp_path):
    import tomllib

    write_kit(tmp_path / "odd\nname", 2, loop_s=0.2)
    tomllib.loads((tmp_path / "odd\nname" / "dataset.toml").read_text())
