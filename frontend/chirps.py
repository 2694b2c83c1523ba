"""Chirp bank: waveforms from the dataset's chirp specs, and a low-cross-talk designer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile as sf

from fgslam.errors import AudioError
from fgslam.tools.dataset import Chirp, check_finite

#: default band of the chirp bank: near-inaudible for most adults, below 24 kHz Nyquist at 48 kHz
DEFAULT_BAND_HZ = (16500.0, 23500.0)


def waveform(chirp: Chirp, fs_hz: float, root: Path | None = None) -> np.ndarray:
    """Samples of ``chirp`` at ``fs_hz``, starting at t = 0 (the chirp's start).

    Parameters
    ----------
    chirp : Chirp
        ``lfm``: linear sweep f0 -> f1 over duration_s, Tukey window ``taper``.
        ``file``: mono waveform at ``fs_hz``, read relative to ``root``.
    fs_hz : float
        Sample rate, Hz.

    Returns
    -------
    ndarray, (round(duration_s * fs_hz),) float64, scaled by ``amplitude``.
    """
    if chirp.kind == "file":
        path = (root or Path(".")) / str(chirp.file)
        try:
            data, rate = sf.read(str(path), dtype="float64", always_2d=True)
        except (sf.LibsndfileError, RuntimeError, OSError) as exc:
            raise AudioError(f"{chirp.file}: unreadable chirp file ({' '.join(str(exc).split())})") from None
        if rate != int(round(fs_hz)):
            raise AudioError(f"{chirp.file}: sample rate {rate} Hz, expected the recording's {fs_hz:g} Hz")
        if data.shape[1] != 1:
            raise AudioError(f"{chirp.file}: {data.shape[1]} channels, expected a mono chirp waveform")
        check_finite(data[:, 0], name=str(chirp.file))
        if len(data) and not np.any(data):
            raise AudioError(f"{chirp.file}: every sample is 0, expected the chirp's waveform")
        return chirp.amplitude * data[:, 0]
    n = int(round(chirp.duration_s * fs_hz))
    return lfm_at(chirp, np.arange(n) / fs_hz)


def lfm_at(chirp: Chirp, t_s: np.ndarray) -> np.ndarray:
    """An ``lfm`` chirp evaluated at arbitrary times ``t_s`` (any shape) since its start; 0 outside.

    The analytic form (sweep times a continuous Tukey window) lets the simulator
    place a chirp at an exact fractional delay with no interpolation error, and
    keeps the simulator and the matched filter on one waveform definition.
    """
    t = np.asarray(t_s, dtype=np.float64)
    dur = chirp.duration_s
    u = t / dur
    rate_hz_per_s = (chirp.f1_hz - chirp.f0_hz) / dur
    phase = 2 * np.pi * (chirp.f0_hz * t + 0.5 * rate_hz_per_s * t * t)
    alpha = chirp.taper
    win = np.ones_like(u)
    if alpha > 0:
        edge = alpha / 2
        rise = u < edge
        fall = u > 1 - edge
        win[rise] = 0.5 * (1 - np.cos(np.pi * u[rise] / edge))
        win[fall] = 0.5 * (1 - np.cos(np.pi * (1 - u[fall]) / edge))
    win[(u < 0) | (u >= 1)] = 0.0
    return chirp.amplitude * win * np.sin(phase)


def emission_track(chirp: Chirp, fs_hz: int, period_s: float, n_periods: int, root: Path | None = None) -> np.ndarray:
    """What one speaker plays: ``chirp`` at the start of each of ``n_periods`` periods.

    Parameters
    ----------
    chirp : Chirp
    fs_hz : int
        Sample rate of the playback, Hz.
    period_s : float
        Emission period, s; ``period_s * fs_hz`` must be a whole number of samples
        (else the emission times would jitter by up to half a sample, 3.6 mm at 48 kHz).
    n_periods : int
        The track's length in periods (a whole number, so that it loops without a seam).

    Returns
    -------
    ndarray, (n_periods * period_s * fs_hz,) float64
    """
    n_period = period_s * fs_hz
    if abs(n_period - round(n_period)) > 1e-6 or round(n_period) < 1:
        raise ValueError(f"period_s = {period_s:g} s is {n_period:g} samples at {fs_hz} Hz, expected a whole number")
    n_period = int(round(n_period))
    one = waveform(chirp, fs_hz, root)
    if len(one) > n_period:
        raise ValueError(f"the chirp ({len(one)} samples) is longer than the period ({n_period} samples)")
    track = np.zeros(n_periods * n_period)
    track.reshape(n_periods, n_period)[:, :len(one)] = one
    return track


#: bank designs of :func:`design_bank`
DESIGNS = ("subbands", "pairs")


def design_bank(n_speakers: int, band_hz: tuple[float, float] = DEFAULT_BAND_HZ, duration_s: float = 0.030,
                taper: float = 0.2, guard_hz: float = 50.0, design: str = "subbands") -> list[Chirp]:
    """A chirp per speaker in ``band_hz``: linear sweeps, alternating up and down.

    Parameters
    ----------
    n_speakers : int
    band_hz : (float, float)
        Band of the bank, Hz.
    duration_s, taper : float
        Every chirp's duration (s) and Tukey window fraction. 30 ms since 13 Dec 2026
        (10 ms before): at one loudness three times the energy, and sharper band
        edges (cross-talk -41 dB instead of -29 dB with 4 speakers); the frontend
        benchmark's median and p95 fell by a fifth to a third (docs/frontend.md,
        "Chirp length").
    guard_hz : float
        Left free between neighbouring sub-bands, Hz.
    design : str
        ``"subbands"`` (default): each speaker its own disjoint sub-band of width
        ``band / n_speakers - guard_hz``. Disjoint bands keep the cross-talk near the
        level of the window's spectral leakage; alternating directions lowers it
        where neighbouring bands overlap through the taper. The guard was 200 Hz
        until 13 Dec 2026 (``guard_hz=200`` gives that bank): 50 Hz widens each band
        by 15 % with 6 speakers, which the frontend benchmark rewards (docs/frontend.md).
        ``"pairs"``: ceil(n / 2) sub-bands, an up- and a down-sweep sharing each
        (twice the bandwidth per speaker, but the partners' cross-talk is only
        about 1 / (bandwidth x duration): -13 dB at 10 ms with 6 speakers, -20 dB at
        40 ms); with 10 ms chirps it loses far more arrivals than it gains accuracy.

    Returns
    -------
    list of Chirp, (n_speakers,)
    """
    if n_speakers < 1:
        raise ValueError("n_speakers must be >= 1")
    if design not in DESIGNS:
        raise ValueError(f"design must be one of {', '.join(DESIGNS)}, got {design!r}")
    per_band = 2 if design == "pairs" else 1
    n_bands = -(-n_speakers // per_band)
    lo, hi = band_hz
    width = (hi - lo) / n_bands
    bank = []
    for j in range(n_speakers):
        b = j // per_band
        f_lo, f_hi = lo + b * width + guard_hz / 2, lo + (b + 1) * width - guard_hz / 2
        f0, f1 = (f_lo, f_hi) if j % 2 == 0 else (f_hi, f_lo)
        bank.append(Chirp(kind="lfm", f0_hz=round(f0, 3), f1_hz=round(f1, 3), duration_s=duration_s, taper=taper))
    return bank


def cross_talk_db(chirps: list[Chirp], fs_hz: float, root: Path | None = None) -> np.ndarray:
    """Measured cross-talk of a bank through the frontend's matched filters.

    Returns
    -------
    ndarray, (n, n)
        Entry (i, j): peak envelope power of chirp i in speaker j's filter over chirp i's
        own peak power, dB (0 on the diagonal). The default disjoint bank
        (``design_bank``, 30 ms, 50 Hz guard) measures -41.3 dB for neighbouring bands
        with 4 speakers and -36.1 dB with 6 at 48 kHz (10 ms: -28.6 / -25.8 dB; with the
        former 200 Hz guard -30.9 / -28.4 dB), and below -60 dB for bands further apart.
    """
    from frontend.matched import MatchedFilterBank

    bank = MatchedFilterBank([waveform(c, fs_hz, root) for c in chirps], fs_hz)
    return 10 * np.log10(np.maximum(bank.cross_talk, 1e-30))
