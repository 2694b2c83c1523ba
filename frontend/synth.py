"""Synthetic recordings with known arrivals: chirps at fractional delays, echoes, noise.

For tests and quick benchmarks without the room simulator. Delays are applied
in the frequency domain, so sub-sample arrival times are exact.
"""

from __future__ import annotations

import numpy as np


def place(x: np.ndarray, chirp: np.ndarray, t_samples: float, gain: float = 1.0, pad: int = 64) -> None:
    """Add ``gain * chirp`` delayed by ``t_samples`` (fractional) into ``x`` in place."""
    n0 = int(np.floor(t_samples))
    frac = t_samples - n0
    n = len(chirp) + 2 * pad
    f = np.fft.rfftfreq(n)
    shifted = np.fft.irfft(np.fft.rfft(np.concatenate([np.zeros(pad), chirp, np.zeros(pad)]))
                           * np.exp(-2j * np.pi * f * frac), n)
    a, b = n0 - pad, n0 - pad + n
    lo, hi = max(a, 0), min(b, len(x))
    if hi > lo:
        x[lo:hi] += gain * shifted[lo - a:hi - a]


def noise_sigma(chirp: np.ndarray, fs_hz: float, band_hz: float, snr_db: float) -> float:
    """White-noise standard deviation giving in-band SNR ``snr_db`` for ``chirp``.

    In-band SNR: mean chirp power over its duration / noise power in ``band_hz`` of bandwidth.
    """
    p_signal = float(np.mean(chirp ** 2))
    p_noise_band = p_signal / 10 ** (snr_db / 10)
    return float(np.sqrt(p_noise_band * (fs_hz / 2) / band_hz))


def recording(chirps: list[np.ndarray], fs_hz: float, arrivals_s: np.ndarray, duration_s: float,
              echoes: list[list[tuple[float, float]]] | None = None, gains: np.ndarray | None = None,
              noise_std: float = 0.0, seed: int = 0) -> np.ndarray:
    """A recording holding every chirp at its arrival times.

    Parameters
    ----------
    chirps : list of ndarray
        Waveforms, one per speaker.
    arrivals_s : ndarray, (n_rounds, n_speakers)
        Direct-path arrival (chirp start) times, s; NaN = not emitted.
    echoes : list (per speaker) of (extra delay s, relative gain), optional
        Reflections added after every direct path.
    gains : ndarray, (n_rounds, n_speakers), optional
        Direct-path gains (default 1).
    noise_std : float
        White Gaussian noise standard deviation.

    Returns
    -------
    ndarray, (round(duration_s * fs_hz),)
    """
    rng = np.random.default_rng(seed)
    x = np.zeros(int(round(duration_s * fs_hz)))
    n_rounds, n_spk = arrivals_s.shape
    for k in range(n_rounds):
        for j in range(n_spk):
            t = arrivals_s[k, j]
            if not np.isfinite(t):
                continue
            g = 1.0 if gains is None else gains[k, j]
            place(x, chirps[j], t * fs_hz, g)
            for extra_s, rel in (echoes[j] if echoes else []):
                place(x, chirps[j], (t + extra_s) * fs_hz, g * rel)
    if noise_std > 0:
        x += rng.normal(0.0, noise_std, len(x))
    return x
