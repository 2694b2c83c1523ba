"""Chirp-bank designs (bands, measured cross-talk) and tracks against a neighbour's cross-talk in a room.

The room test simulates the 4-speaker benchmark room (6 x 4.5 x 3 m, RT60 0.15 s,
10 dB in-band SNR, seed 1, 10 ms chirps): in rounds 12-20 and 32-33 the speakers in the
neighbouring bands of speaker 1 arrive 0-4 ms from it, and their cross-talk once
pulled speaker 1's track up to 3.5 ms early, after which its true arrivals were
dropped as late (8 rounds in a row).
"""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.sim import Scenario, simulate
from fgslam.tools.dataset import load_dataset
from frontend.chirps import DEFAULT_BAND_HZ, cross_talk_db, design_bank
from frontend.pipeline import FrontendConfig, detect

FS_HZ = 48000
#: cross-talk bounds, dB: disjoint sub-bands, the default 30 ms (measured -36.1 dB with 6 speakers; the 10 ms
#: bank -25.8 dB); same-band
#: partners of the pairs design at 10 ms / 40 ms (measured -13.3 / -20.8 dB with 6)
SUBBANDS_MAX_DB = -34.0
PAIRS_10MS_MAX_DB = -12.0
PAIRS_40MS_MAX_DB = -20.0
#: a pair's cross-talk into the other bands at least this low, dB (measured -30.2 dB at 10 ms)
PAIRS_OTHER_MAX_DB = -28.0
#: an arrival counts as found when within this of the true one, m
FOUND_TOL_M = 0.10
#: share of each speaker's rounds found in the room test (measured: 1, 0.966, 1, 1; 0.932 for speaker 1
#: without the check)
ROOM_FOUND_SHARE = 0.95


def bands(bank):
    return [(min(c.f0_hz, c.f1_hz), max(c.f0_hz, c.f1_hz)) for c in bank]


@pytest.mark.parametrize("n", [4, 6])
def test_subbands_are_disjoint_and_low_in_cross_talk(n):
    bank = design_bank(n)
    lo, hi = DEFAULT_BAND_HZ
    width = (hi - lo) / n
    for j, (f_lo, f_hi) in enumerate(bands(bank)):
        assert f_lo == pytest.approx(lo + j * width + 25.0) and f_hi == pytest.approx(lo + (j + 1) * width - 25.0)
    assert [c.f1_hz > c.f0_hz for c in bank] == [j % 2 == 0 for j in range(n)]  # up, down, up, ...
    xt = cross_talk_db(bank, FS_HZ)
    assert np.all(xt[~np.eye(n, dtype=bool)] < SUBBANDS_MAX_DB)
    # the former 200 Hz guard: narrower bands, less cross-talk
    old = design_bank(n, guard_hz=200.0)
    assert bands(old)[0][1] - bands(old)[0][0] == pytest.approx(width - 200.0)
    assert cross_talk_db(old, FS_HZ)[~np.eye(n, dtype=bool)].max() < xt[~np.eye(n, dtype=bool)].max()


def test_pairs_share_bands_in_opposite_directions():
    n = 6
    for duration_s, bound_db in ((0.010, PAIRS_10MS_MAX_DB), (0.040, PAIRS_40MS_MAX_DB)):
        bank = design_bank(n, duration_s=duration_s, design="pairs")
        b = bands(bank)
        xt = cross_talk_db(bank, FS_HZ)
        for j in range(0, n, 2):
            assert b[j] == b[j + 1]
            assert bank[j].f1_hz > bank[j].f0_hz and bank[j + 1].f1_hz < bank[j + 1].f0_hz
            assert xt[j, j + 1] < bound_db and xt[j + 1, j] < bound_db
            assert b[j][1] - b[j][0] == pytest.approx((DEFAULT_BAND_HZ[1] - DEFAULT_BAND_HZ[0]) / 3 - 50.0)
        partner = np.arange(n) ^ 1
        other = ~np.eye(n, dtype=bool) & (np.arange(n)[None, :] != partner[:, None])
        assert np.all(xt[other] < PAIRS_OTHER_MAX_DB)
    # an odd count leaves the last speaker alone in its band
    assert len({*bands(design_bank(5, design="pairs"))}) == 3
    with pytest.raises(ValueError, match="design"):
        design_bank(4, design="noise")


def found_share(ds, arr) -> tuple[np.ndarray, int]:
    """Per speaker: share of the true arrivals found within FOUND_TOL_M; and the count of arrivals off by more."""
    n = len(ds.speakers)
    gt = ds.truth.arrivals
    found = dict(zip(zip(arr.round.tolist(), arr.speaker.tolist()), arr.t_s))
    ok = np.zeros(n)
    wrong = 0
    for r, s, t in zip(gt.round.tolist(), gt.speaker.tolist(), gt.t_s):
        if (r, s) in found:
            good = abs(found[(r, s)] - t) * ds.speed_of_sound_mps < FOUND_TOL_M
            ok[s] += good
            wrong += not good
    return ok / np.bincount(gt.speaker, minlength=n), wrong


def test_neighbour_cross_talk_does_not_pull_a_track(tmp_path):
    # the 10 ms chirps of the benchmark where it was found (the default was 10 ms until 13 Dec 2026)
    sc = Scenario(seed=1, rt60_s=0.15, snr_db=10.0, speakers=4, room_m=[6.0, 4.5, 3.0], duration_s=6.0,
                  latency_ms=1.0, chirp_s=0.010)
    ds = load_dataset(simulate(sc, tmp_path / "room", progress=False))
    share, wrong = found_share(ds, detect(ds, FrontendConfig(), progress=False))
    assert np.all(share >= ROOM_FOUND_SHARE) and wrong == 0, (share, wrong)
    # without the check a neighbour's cross-talk moves speaker 1's track (the test can fail)
    before, wrong = found_share(ds, detect(ds, FrontendConfig(jump_crosstalk_db=-np.inf), progress=False))
    assert before[1] < ROOM_FOUND_SHARE and wrong > 0
