"""Audio frontend: timing accuracy, first path against echoes, round association, streaming, bad audio.

Synthetic recordings (``frontend.synth``): chirps of the default bank at exact
fractional delays (applied in the frequency domain), optional echoes and noise.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest
import scipy.ndimage
import soundfile as sf

from fgslam.cli.main import main as cli_main
from fgslam.errors import AudioError
from fgslam.tools.dataset import Audio, Chirp, Dataset, Emission, Speaker, load_dataset, save_dataset
from frontend import kernels, matched
from frontend.chirps import cross_talk_db, design_bank, waveform
from frontend.config import FrontendConfig
from frontend.matched import MatchedFilterBank
from frontend.pipeline import detect
from frontend.stream import StreamingDetector
from frontend.synth import noise_sigma, place, recording

FS_HZ = 48000
PERIOD_S = 0.1
#: noise-free timing tolerance (integer and fractional delays)
CLEAN_TOL_S = 1e-6
#: noise-free timing tolerance with reflections 2 and 4.5 ms after the direct path, stronger than it
#: (measured 1.2 us with 10 ms chirps, 2.0 us with 30 ms (decimation 8; 1.4 us at 4); 7.3 us with 30 ms
#: when a later path within the first path's main lobe was fitted beside it)
ECHO_TOL_S = 3e-6
#: the same with 6 speakers (30 ms chirps) and the 2 ms reflection alone (measured 1.9 us; 207 us when the
#: later paths' separation from the first path was rounded down to one decimated sample). With the second
#: reflection as well 24.5 us: the look-ahead's 4 ms tail leaves it out of the fit (docs/frontend.md,
#: "Known limits")
ECHO6_TOL_S = 3e-6
#: streaming vs batch
STREAM_TOL_S = 1e-6
#: a round reported this much after lookahead_s of audio past its last chirp, at most (track error, rounding)
PROMPT_TOL_S = 0.0005
#: several speakers' multi-path fits in one batch vs one at a time (rounding only), s
BATCH_TOL_S = 1e-12
#: range accuracy at 20 dB in-band SNR (per-chirp band), median, m
NOISY_MEDIAN_M = 0.005
#: audio the streaming detector keeps (a period, the acquisition and FFT margins), at most, s
KEPT_AUDIO_S = 1.0
#: noise-free two-path fit, 2 ms apart: each delay (s) and the amplitude ratio (relative)
TWO_PATH_TOL_S = 1e-6
TWO_PATH_AMP_TOL = 0.01

#: 10 ms chirps (the default was 10 ms until 13 Dec 2026): the schedule below keeps them apart in time
BANK = design_bank(4, duration_s=0.010)
CHIRPS = [waveform(c, FS_HZ) for c in BANK]


def schedule(n_rounds: int, first_s: float = 0.1, drift_ppm: float = 0.0, seed: int = 0) -> np.ndarray:
    """(n_rounds, 4) arrival times: speakers 3..42 ms away (fractional samples), moving slowly.

    The speakers' chirps do not overlap in time (13 ms apart, chirps 10 ms), so the
    neighbours' cross-talk (-28.6 dB) does not touch the noise-free tolerance.
    """
    rng = np.random.default_rng(seed)
    k = np.arange(n_rounds)[:, None]
    base = np.array([0.0031, 0.0161, 0.0292, 0.0419]) + rng.uniform(0, 1 / FS_HZ, 4)
    motion = 0.0004 * np.sin(2 * np.pi * k / 50 + np.arange(4))
    return first_s + k * PERIOD_S * (1 + drift_ppm * 1e-6) + base + motion


def run(x: np.ndarray, first_s: float | None = 0.1, block: int | None = None, cfg: FrontendConfig | None = None,
        chirps: list[np.ndarray] | None = None):
    det = StreamingDetector(chirps or CHIRPS, FS_HZ, cfg, period_s=PERIOD_S, first_s=first_s)
    block = block or len(x)
    out = []
    for s in range(0, len(x), block):
        out += det.push(x[s:s + block])
    return out + det.flush()


def as_table(found) -> dict[tuple[int, int], float]:
    return {(a.round, a.speaker): a.t_s for a in found}


def errors(found, truth: np.ndarray) -> np.ndarray:
    return np.array([a.t_s - truth[a.round, a.speaker] for a in found])


def test_matched_filter_recovers_integer_and_fractional_delays():
    mf = MatchedFilterBank(CHIRPS, FS_HZ)
    n = 3 * mf.nfft
    for delay in (4000.0, 4000.25, 4000.5, 12345.73):
        x = np.zeros(n)
        place(x, CHIRPS[2], delay)
        env = np.concatenate([mf.correlate(np.pad(x, (0, mf.nfft))[s:s + mf.nfft])
                              for s in range(0, n, mf.hop)], axis=1)[2]
        i = int(np.argmax(env))
        t_s = (i + mf.refine(2, env, i)) * mf.dt_s
        assert abs(t_s - delay / FS_HZ) < CLEAN_TOL_S


def test_batched_fits_equal_one_speaker_at_a_time():
    """fit_paths_many / cancel_cross_talk_many (rows padded to the most paths) = per-speaker calls."""
    mf = MatchedFilterBank(CHIRPS, FS_HZ)
    truth = schedule(1, first_s=0.01)[0]
    echoes = [[(0.002, 2.0), (0.0045, 1.2)]] * 4
    x = recording(CHIRPS, FS_HZ, truth[None, :], 0.2, echoes=echoes)
    z = mf.baseband(x[:mf.nfft])
    direct = np.rint(truth * FS_HZ / mf.decim).astype(int)
    echo = [int(round((t + 0.002) * FS_HZ / mf.decim)) for t in truth]
    late = [int(round((t + 0.0045) * FS_HZ / mf.decim)) for t in truth]
    # 1, 2, 3 and 2 paths: the batch pads rows to 3
    peaks = [[direct[0]], [direct[1], echo[1]], [direct[2], echo[2], late[2]], [direct[3], echo[3]]]
    batch = mf.fit_paths_many([0, 1, 2, 3], z, peaks)
    for j in range(4):
        tau, amp = mf.fit_paths(j, z[j], peaks[j])
        assert np.allclose(batch[j][0], tau, rtol=0, atol=BATCH_TOL_S / mf.dt_s)
        assert np.allclose(batch[j][1], amp, rtol=1e-9, atol=0)
    assert abs(batch[2][0][0] * mf.dt_s - truth[2]) < ECHO_TOL_S  # the fit found the direct path
    paths = dict(enumerate(batch))
    cleaned = mf.cancel_cross_talk_many([1, 3], z[[1, 3]], paths)
    for row, j in enumerate((1, 3)):
        one = mf.cancel_cross_talk(j, z[j], paths)
        assert np.allclose(cleaned[row], one, rtol=0, atol=1e-12 * np.abs(z[j]).max())
        assert not np.allclose(one, z[j])  # the neighbours' leakage was removed


def test_round_fit_equals_its_steps():
    """fit_first_paths (one compiled call) = multi-path fits, cross-talk cancellation and fits again, step by step."""
    mf = MatchedFilterBank(CHIRPS, FS_HZ)
    # the four chirps overlap in time (2.5 ms apart, 10 ms long): each filter sees its neighbours' leakage
    truth = np.array([0.0101, 0.0127, 0.0150, 0.0176]) + np.array([0.13, 0.71, 0.42, 0.05]) / FS_HZ
    x = recording(CHIRPS, FS_HZ, truth[None, :], 0.2, echoes=[[(0.002, 1.5), (0.0045, 0.9)]] * 4)
    z = mf.baseband(x[:mf.nfft])
    env = z.real ** 2 + z.imag ** 2
    first = [int(round(t * FS_HZ / mf.decim)) for t in truth]
    later = [[int(round((t + d) * FS_HZ / mf.decim)) for d in (0.002, 0.0045)] for t in truth]
    negligible = 1e-6
    tau, amp, n_paths = mf.fit_first_paths([0, 1, 2, 3], env, z, first, np.array(later), np.full(4, 2), 4, negligible, 1, 0)
    fused = [(tau[j, :n_paths[j]], amp[j, :n_paths[j]]) for j in range(4)]
    # step by step: the later paths whose side lobes reach the first path, one fit per speaker ...
    peaks = [[c] + [q for q in ql if env[j, q] * mf.sidelobe[j, min(q - c, mf.sidelobe.shape[1] - 1)]
                    > negligible * env[j, c]] for j, (c, ql) in enumerate(zip(first, later))]
    paths = {j: mf.fit_paths(j, z[j], peaks[j]) for j in range(4)}
    # ... then every speaker with a loud neighbour within a chirp: the neighbours' paths removed, fitted again
    reach, loud = mf.n_chirp_dec, []
    for j in range(4):
        c = int(np.rint(paths[j][0][0]))
        if any(env[i, max(0, c - reach):c + reach + 1].max() * mf.cross_talk[i, j] > negligible * env[j, c]
               for i in range(4) if i != j):
            loud.append(j)
    assert loud == [0, 1, 2, 3]
    again = {j: mf.fit_paths(j, mf.cancel_cross_talk(j, z[j], paths), [int(round(t)) for t in paths[j][0]],
                             start=paths[j][0]) for j in loud}
    for j in range(4):
        assert np.allclose(fused[j][0], again[j][0], rtol=0, atol=BATCH_TOL_S / mf.dt_s)
        assert np.allclose(fused[j][1], again[j][1], rtol=1e-9, atol=0)
        assert abs(fused[j][0][0] * mf.dt_s - truth[j]) < ECHO_TOL_S


def test_two_path_fit_recovers_both_delays_and_amplitudes():
    """The compiled multi-path fit: a direct path and a 1.5x stronger reflection 2 ms later, noise-free."""
    mf = MatchedFilterBank(CHIRPS, FS_HZ)
    truth = schedule(1, first_s=0.01)[0]
    x = recording(CHIRPS, FS_HZ, truth[None, :], 0.2, echoes=[[(0.002, 1.5)]] * 4)
    z = mf.baseband(x[:mf.nfft])
    for j in range(4):
        lags = np.array([truth[j], truth[j] + 0.002]) / mf.dt_s
        tau, amp = mf.fit_paths(j, z[j], [int(round(t)) for t in lags])
        assert np.all(np.abs(tau - lags) * mf.dt_s < TWO_PATH_TOL_S)
        assert abs(abs(amp[1] / amp[0]) - 1.5) < 1.5 * TWO_PATH_AMP_TOL


def test_kernels_equal_their_numpy_definitions():
    """Sliding-maximum cross-talk bound, median, interpolation: the same values as the numpy/scipy definitions."""
    rng = np.random.default_rng(7)
    env = rng.exponential(size=(4, 700)) ** 3
    leak = rng.uniform(0, 0.01, (4, 4)) * (1 - np.eye(4))
    near = scipy.ndimage.maximum_filter1d(env, 2 * 60 + 1, axis=1, mode="nearest")
    full = (leak[:, :, None] * near[:, None, :]).max(axis=0)
    assert np.array_equal(kernels.crosstalk_bound(env, leak, 60, np.zeros(4, np.int64), np.full(4, 700)), full)
    # on part of the lags (per speaker): the same values there, 0 elsewhere
    lo, hi = np.array([-5, 100, 250, 640]), np.array([90, 400, 260, 800])
    part = kernels.crosstalk_bound(env, leak, 60, lo, hi)
    inside = (np.arange(700) >= lo[:, None]) & (np.arange(700) < hi[:, None])
    assert np.array_equal(part[inside], full[inside]) and not part[~inside].any()
    # windows wider than the lags, ties, several chunks of lags, windows past both ends
    for n, half, lo in ((50, 60, [-5, 0, 10, 30]), (700, 3, [0, 5, 100, 600]), (700, 250, [-100, 0, 20, 650])):
        env = np.round(rng.exponential(size=(4, n)), 1)
        near = scipy.ndimage.maximum_filter1d(env, 2 * half + 1, axis=1, mode="nearest")
        full = (leak[:, :, None] * near[:, None, :]).max(axis=0)
        lo = np.array(lo)
        part = kernels.crosstalk_bound(env, leak, half, lo, lo + n)
        inside = (np.arange(n) >= lo[:, None]) & (np.arange(n) < lo[:, None] + n)
        assert np.array_equal(part[inside], full[inside]) and not part[~inside].any()
    for n in (1, 2, 17, 240):
        x = np.round(rng.uniform(0, 5, n), 1)  # ties too
        assert kernels.median(x) == np.median(x)
    xp, fp = np.sort(rng.normal(size=101)), rng.normal(size=101)
    for x in np.concatenate([rng.normal(0, 2, 200), xp]):
        assert kernels.interp(x, xp, fp) == np.interp(x, xp, fp)


def test_clean_recording_all_rounds_exact():
    truth = schedule(30)
    found = run(recording(CHIRPS, FS_HZ, truth, 3.3))
    assert sorted(as_table(found)) == [(k, j) for k in range(30) for j in range(4)]
    assert np.max(np.abs(errors(found, truth))) < CLEAN_TOL_S


@pytest.mark.parametrize("chirp_s", [0.010, 0.030])
def test_echo_stronger_than_direct_path_yields_direct_path(chirp_s):
    # (30 ms: the default bank; its chirps overlap in time here, so the cross-talk is in it too)
    chirps = [waveform(c, FS_HZ) for c in design_bank(4, duration_s=chirp_s)]
    truth = schedule(20)
    echoes = [[(0.002, 2.0), (0.0045, 1.2)]] * 4  # reflections 69 cm and 154 cm longer, louder than direct
    found = run(recording(chirps, FS_HZ, truth, 2.3, echoes=echoes), chirps=chirps)
    assert len(found) == 80
    assert np.max(np.abs(errors(found, truth))) < ECHO_TOL_S
    assert min(a.rel_db for a in found) < -5.0  # the pick was not the strongest peak


def test_echo_stronger_than_direct_path_six_speakers():
    # the default 30 ms bank for 6 speakers: decimation 8, a main lobe of 6 samples, so the later paths'
    # separation from the first path (a quarter of it) must round up, to 2 samples
    chirps = [waveform(c, FS_HZ) for c in design_bank(6)]
    rng = np.random.default_rng(0)
    k = np.arange(20)[:, None]
    truth = (0.1 + k * PERIOD_S + 0.0031 + 0.009 * np.arange(6) + rng.uniform(0, 1 / FS_HZ, 6)
             + 0.0004 * np.sin(2 * np.pi * k / 50 + np.arange(6)))
    echoes = [[(0.002, 2.0)]] * 6  # a reflection 69 cm longer, twice as loud as the direct path
    det = StreamingDetector(chirps, FS_HZ, None, period_s=PERIOD_S, first_s=0.1)
    found = det.push(recording(chirps, FS_HZ, truth, 2.3, echoes=echoes)) + det.flush()
    assert len(found) == 120
    assert np.max(np.abs(errors(found, truth))) < ECHO6_TOL_S


def test_noisy_accuracy_and_snr():
    truth = schedule(40)
    sigma = noise_sigma(CHIRPS[0], FS_HZ, abs(BANK[0].f1_hz - BANK[0].f0_hz), 20.0)
    found = run(recording(CHIRPS, FS_HZ, truth, 4.3, noise_std=sigma, seed=3))
    assert len(found) == 160
    assert np.median(np.abs(errors(found, truth))) * 343.0 < NOISY_MEDIAN_M
    snr = np.array([a.snr_db for a in found])
    assert 25.0 < np.median(snr) < 45.0  # 20 dB in-band plus the chirp's time-bandwidth gain (~12 dB)


def test_missed_chirps_and_dropped_round():
    truth = schedule(40)
    played = truth.copy()
    played[5, 1] = played[17, 3] = played[30, 0] = np.nan  # missed chirps
    played[22, :] = np.nan  # a dropped round
    found = run(recording(CHIRPS, FS_HZ, played, 4.3))
    expect = {(k, j) for k in range(40) for j in range(4) if np.isfinite(played[k, j])}
    assert set(as_table(found)) == expect
    assert np.max(np.abs(errors(found, truth))) < CLEAN_TOL_S


@pytest.mark.parametrize("first_s", [0.1 + 0.45 * PERIOD_S, 0.1 - 0.45 * PERIOD_S, None])
def test_round_numbering_with_rough_or_unknown_first_s(first_s):
    truth = schedule(20, first_s=0.1)
    found = run(recording(CHIRPS, FS_HZ, truth, 2.3), first_s=first_s)
    # with first_s None, round 0 is the first period of the recording: emission 0.1 s is in period 1
    shift = 1 if first_s is None else 0
    assert {(k + shift, j) for k in range(20) for j in range(4)} == set(as_table(found))


def test_clock_drift_over_long_recording_keeps_numbering():
    n = 600  # 60 s at 300 ppm: the schedule slips 18 ms, far more than a search window's growth
    truth = schedule(n, drift_ppm=300.0)
    found = run(recording(CHIRPS, FS_HZ, truth, n * PERIOD_S + 0.3))
    assert len(found) == 4 * n
    assert np.max(np.abs(errors(found, truth))) < CLEAN_TOL_S


@pytest.mark.parametrize("block", [4096, 511])
def test_streaming_equals_batch(block):
    # each round comes from its own overlap-save segment, whatever the blocking
    truth = schedule(30)
    sigma = noise_sigma(CHIRPS[0], FS_HZ, abs(BANK[0].f1_hz - BANK[0].f0_hz), 5.0)
    x = recording(CHIRPS, FS_HZ, truth, 3.3, echoes=[[(0.0015, 0.8)]] * 4, noise_std=sigma, seed=5)
    batch, stream = run(x), run(x, block=block)
    assert [(a.round, a.speaker) for a in batch] == [(a.round, a.speaker) for a in stream]
    assert np.max(np.abs(np.array([a.t_s for a in batch]) - [a.t_s for a in stream])) < STREAM_TOL_S


def test_shared_bank_and_direct_transforms_change_nothing(monkeypatch):
    # detectors of the same chirps share one bank (its set-up paid once per process), which a run leaves as
    # built; scipy.fft's transforms called without its dispatch give its results bit for bit
    cfg = FrontendConfig()
    det = StreamingDetector(CHIRPS, FS_HZ, cfg, period_s=PERIOD_S, first_s=0.1)
    assert StreamingDetector(CHIRPS, FS_HZ, cfg, period_s=PERIOD_S).mf is det.mf
    assert StreamingDetector(CHIRPS, FS_HZ, FrontendConfig(nfft=16384), period_s=PERIOD_S).mf is not det.mf
    assert StreamingDetector(CHIRPS[:3], FS_HZ, cfg, period_s=PERIOD_S).mf is not det.mf
    truth = schedule(20)
    x = recording(CHIRPS, FS_HZ, truth, 2.3, echoes=[[(0.0015, 0.8)]] * 4, noise_std=1e-3, seed=5)
    found = det.push(x) + det.flush()
    assert len(found) == 4 * 20 and np.max(np.abs(errors(found, truth))) < ECHO_TOL_S
    fresh = MatchedFilterBank(CHIRPS, FS_HZ, cfg.nfft, cfg.oversample, cfg.crosstalk_weight)
    assert vars(fresh).keys() == vars(det.mf).keys()
    for name, value in vars(fresh).items():
        assert np.array_equal(value, getattr(det.mf, name)), name
    if matched._POCKETFFT is None:
        pytest.skip("scipy.fft's pocketfft not reachable here: the public functions are used")
    segment = x[12344:12344 + fresh.nfft]
    direct = fresh.baseband(segment, 12344)
    monkeypatch.setattr(matched, "_POCKETFFT", None)
    assert np.array_equal(direct, fresh.baseband(segment, 12344))


@pytest.mark.parametrize("lost_after_rounds", [1, 2])
def test_reacquisition_after_silence_moves_on(lost_after_rounds):
    # silent rounds 40-59 and from 100 on, but 110-114: every track is lost, and a re-acquisition whose first
    # rounds fall in silence is lost again at once; it must move on (it used to find the same span forever)
    truth = schedule(120)
    truth[40:60] = np.nan
    truth[100:110] = np.nan
    truth[115:] = np.nan
    x = recording(CHIRPS, FS_HZ, truth, 12.3, echoes=[[(0.002, 0.7)]] * 4, noise_std=1e-3, seed=5)

    def hung(signum, frame):
        raise AssertionError("the detector did not finish within 60 s (re-acquisition loop)")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        found = run(x, cfg=FrontendConfig(lost_after_rounds=lost_after_rounds))
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    err = as_table(found)
    k = np.array([r for r, _ in err])
    assert set(range(60, 100)) <= set(k.tolist())  # tracking resumed after the first gap
    assert np.max(np.abs(errors([a for a in found if a.round < 100], truth))) < ECHO_TOL_S


def test_streaming_memory_is_bounded():
    # the fixed grid's segments are correlated only where used (acquisition), the audio kept is short
    truth = schedule(300)
    x = recording(CHIRPS, FS_HZ, truth, 30.3)
    det = StreamingDetector(CHIRPS, FS_HZ, period_s=PERIOD_S, first_s=0.1)
    found, kept_s, segments = [], 0.0, 0
    for s in range(0, len(x), 4096):
        found += det.push(x[s:s + 4096])
        kept_s, segments = max(kept_s, len(det._audio) / FS_HZ), max(segments, len(det._grid_z))
    found += det.flush()
    assert len(found) == 4 * 300 and np.max(np.abs(errors(found, truth))) < CLEAN_TOL_S
    assert kept_s < KEPT_AUDIO_S
    assert segments * det.mf.hop / FS_HZ < (det.cfg.acquisition_periods + 2) * PERIOD_S


def test_streaming_reports_rounds_promptly():
    # a round is out once lookahead_s of audio after its last chirp is in (plus the block being filled):
    # the round's own overlap-save segment is correlated, no waiting for a full FFT hop
    truth = schedule(30)
    x = recording(CHIRPS, FS_HZ, truth, 3.3)
    block = 256
    det = StreamingDetector(CHIRPS, FS_HZ, period_s=PERIOD_S, first_s=0.1)
    chirp_s, cfg = len(CHIRPS[0]) / FS_HZ, det.cfg
    delay_s = []
    for s in range(0, len(x), block):
        for a in det.push(x[s:s + block]):
            if a.speaker == 3:  # the round's last chirp
                delay_s.append((s + block) / FS_HZ - (truth[a.round, 3] + chirp_s))
    delay_s = np.array(delay_s[5:])  # after acquisition
    assert len(delay_s) > 20
    assert np.all(delay_s >= cfg.lookahead_s - 2 * det.mf.decim / FS_HZ)
    assert np.all(delay_s < cfg.lookahead_s + block / FS_HZ + PROMPT_TOL_S)


def test_bank_cross_talk_is_low():
    for n in (4, 6):
        xt = cross_talk_db(design_bank(n), FS_HZ)
        assert np.all(xt[~np.eye(n, dtype=bool)] < -25.0)


# ---------------------------------------------------------------------------- datasets and bad audio
def make_dataset(root, x: np.ndarray, fs_hz: int = FS_HZ, channels: int = 1, channel: int = 0,
                 chirps: list[Chirp] | None = None) -> Dataset:
    root.mkdir(parents=True, exist_ok=True)
    data = x[:, None] if channels == 1 else np.stack([x if c == channel else 0.01 * np.random.default_rng(c)
                                                      .normal(size=len(x)) for c in range(channels)], axis=1)
    sf.write(str(root / "audio.flac"), data, fs_hz, subtype="PCM_24")
    ds = Dataset(name="t", dimension=2, speakers=[Speaker(id=f"S{j}", chirp=c) for j, c in enumerate(chirps or BANK)],
                 audio=Audio(path=root / "audio.flac", channel=channel),
                 emission=Emission(period_s=PERIOD_S, first_s=0.1))
    save_dataset(ds, root)
    return load_dataset(root)


def test_detect_dataset_and_cli(tmp_path):
    truth = schedule(20)
    x = 0.2 * recording(CHIRPS, FS_HZ, truth, 2.3)
    ds = make_dataset(tmp_path / "d", x)
    arr = detect(ds, progress=False)
    assert len(arr) == 80 and np.max(np.abs(arr.t_s - truth[arr.round, arr.speaker])) < 2 * CLEAN_TOL_S
    assert cli_main(["detect", str(tmp_path / "d"), "--no-progress"]) == 0
    back = load_dataset(tmp_path / "d").arrivals
    assert back is not None and np.allclose(back.t_s, arr.t_s, atol=1e-9) and back.snr_db is not None
    assert cli_main(["detect", str(tmp_path / "d"), "--no-progress"]) == 2  # refuses to overwrite
    assert cli_main(["detect", str(tmp_path / "d"), "--no-progress", "--force"]) == 0


def test_bad_audio_clear_errors(tmp_path):
    truth = schedule(10)
    x = 0.2 * recording(CHIRPS, FS_HZ, truth, 1.3)
    with pytest.raises(AudioError, match="silent"):
        detect(make_dataset(tmp_path / "silent", np.zeros_like(x)), progress=False)
    with pytest.raises(AudioError, match="clipped"):
        detect(make_dataset(tmp_path / "clip", np.clip(20 * x, -1, 1)), progress=False)
    # wrong channel: the chirps are on channel 1, the dataset says 0 (which holds faint noise)
    ds = make_dataset(tmp_path / "chan", x, channels=2, channel=1)
    ds.audio.channel = 0
    with pytest.raises(AudioError, match="no chirp .* channel 0"):
        detect(ds, progress=False)
    # a chirp file at another rate than the recording
    sf.write(str(tmp_path / "chirp.wav"), CHIRPS[0], 44100)
    bad = Chirp(kind="file", file="chirp.wav")
    with pytest.raises(AudioError, match="sample rate 44100"):
        waveform(bad, FS_HZ, tmp_path)
    root = tmp_path / "rate"
    root.mkdir()
    sf.write(str(root / "chirp.wav"), CHIRPS[0], 44100)
    with pytest.raises(AudioError, match="sample rate 44100"):
        make_dataset(root, x, chirps=[bad] + BANK[1:])
    assert cli_main(["detect", str(tmp_path / "silent"), "--no-progress"]) == 2
    # a NaN sample (a float WAV can hold one): refused where it is, not turned into silence or noise
    det = StreamingDetector(CHIRPS, FS_HZ, period_s=PERIOD_S)
    block = x[:4096].copy()
    block[1000] = np.nan
    with pytest.raises(AudioError, match=r"sample 1000 \(0.021 s\) is nan, expected finite audio samples"):
        det.push(block)
    # a chirp too short to have a band (20 us: one sample) passed the loader and crashed deep in the filter bank
    short = [Chirp(kind="lfm", f0_hz=c.f0_hz, f1_hz=c.f1_hz, duration_s=2e-5) for c in BANK[:1]] + BANK[1:]
    with pytest.raises(AudioError, match="speaker 'S0': chirp of 1 samples .* expected at least 16"):
        detect(make_dataset(tmp_path / "short", x, chirps=short), progress=False)
