"""Emission rounds: arrival times as pseudo-ranges, and absolute ranges from known speakers.

Measurement model (shared with the factor graph): for round k and speaker j

    c * (t_kj - e_k) - d_j = |x(t_kj) - s_j| + b_k

with e_k the nominal emission time, d_j the speaker's known output latency
(as a distance) and b_k an unknown per-round offset (emitter clock). Only
differences within one round are free of b_k. Given receiver positions and the
known speakers, b_k follows, and with it the absolute range to every speaker.
Pure numpy; no IO.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.core.metrics import interpolate_track


@dataclass
class Rounds:
    """Arrivals arranged per round. K rounds with at least one arrival, S speakers.

    Attributes
    ----------
    round : ndarray, (K,) int
        Emission round numbers.
    t_s : ndarray, (K,)
        Pose time of the round (mean arrival time), s, recording clock.
    arrival_t_s : ndarray, (K, S)
        Arrival time per speaker, s; NaN where missed.
    pseudo_range_m : ndarray, (K, S)
        ``c (t_kj - e_k) - d_j``, m; NaN where missed.
    """

    round: np.ndarray
    t_s: np.ndarray
    arrival_t_s: np.ndarray
    pseudo_range_m: np.ndarray

    def __len__(self) -> int:
        return len(self.round)

    @property
    def present(self) -> np.ndarray:
        """(K, S) bool: speaker j was detected in round k."""
        return np.isfinite(self.pseudo_range_m)


def rounds_from_arrivals(round_idx: np.ndarray, speaker: np.ndarray, t_s: np.ndarray, n_speakers: int,
                         period_s: float, speed_mps: float, first_s: float = 0.0,
                         latency_s: np.ndarray | None = None) -> Rounds:
    """Arrange arrivals (N,) per round.

    Parameters
    ----------
    round_idx, speaker, t_s : ndarray, (N,)
        Round number, speaker index, arrival time (s) of each detection.
    n_speakers : int
    period_s, first_s : float
        Emission period and first nominal emission time, s.
    speed_mps : float
        Speed of sound, m/s.
    latency_s : ndarray, (S,), optional
        Known output latency per speaker, s (0 where unknown).
    """
    rounds, inverse = np.unique(np.asarray(round_idx), return_inverse=True)
    arr = np.full((len(rounds), n_speakers), np.nan)
    arr[inverse, np.asarray(speaker)] = t_s
    emission_s = first_s + rounds * period_s
    lat = np.zeros(n_speakers) if latency_s is None else np.asarray(latency_s, dtype=float)
    pseudo = speed_mps * (arr - emission_s[:, None] - lat[None, :])
    return Rounds(round=rounds, t_s=np.nanmean(arr, axis=1), arrival_t_s=arr, pseudo_range_m=pseudo)


def positions_at_arrivals(rounds: Rounds, track_t_s: np.ndarray, track_m: np.ndarray) -> np.ndarray:
    """Receiver positions at every arrival time, interpolated from a timed track.

    Returns
    -------
    ndarray, (K, S, d)
        NaN where the arrival is missing.
    """
    k, s = rounds.arrival_t_s.shape
    t = rounds.arrival_t_s.ravel()
    out = np.full((k * s, track_m.shape[1]), np.nan)
    ok = np.isfinite(t)
    out[ok] = interpolate_track(t[ok], track_t_s, track_m)
    return out.reshape(k, s, -1)


def round_offsets(pseudo_range_m: np.ndarray, pos_m: np.ndarray, known_m: np.ndarray) -> np.ndarray:
    """Per-round offset ``b`` from the known speakers, averaged over those detected.

    Broadcasts over leading axes, so the same code serves one trajectory and
    many particles.

    Parameters
    ----------
    pseudo_range_m : ndarray, (..., S)
    pos_m : ndarray, (..., S, d)
        Receiver position at each arrival.
    known_m : ndarray, (S, d)
        Known speaker positions, NaN rows for unknown speakers.

    Returns
    -------
    ndarray, (...)
        NaN where no known speaker was detected.
    """
    dist = np.linalg.norm(pos_m - known_m, axis=-1)
    resid = pseudo_range_m - dist
    ok = np.isfinite(resid)
    n = ok.sum(axis=-1)
    total = np.where(ok, resid, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def absolute_ranges(rounds: Rounds, pos_m: np.ndarray, known_m: np.ndarray) -> np.ndarray:
    """Absolute range to every speaker in every round, given receiver positions.

    Parameters
    ----------
    pos_m : ndarray, (K, S, d)
        Receiver positions at the arrivals (:func:`positions_at_arrivals`).
    known_m : ndarray, (S, d)
        Known speaker positions (NaN rows where unknown).

    Returns
    -------
    ndarray, (K, S), m
        NaN where the arrival is missing or the round has no known speaker.
    """
    b = round_offsets(rounds.pseudo_range_m, pos_m, known_m)
    return rounds.pseudo_range_m - b[:, None]


def clock_offsets(rounds: Rounds, offset_m: np.ndarray, period_s: float, window_rounds: int = 51,
                  z_reject: float = 3.0) -> np.ndarray:
    """Round offsets of a stable emitter clock: a robust trend through the per-round offsets.

    With a stable clock the offset is a slow function of time, so one late
    (echo) arrival of a known speaker need not spoil its whole round. A linear
    fit (offset and drift), refitted without residuals beyond ``z_reject``
    robust sigmas, plus a running median of the residuals over
    ``window_rounds`` rounds (for slow wander), replaces the per-round values.

    Parameters
    ----------
    offset_m : ndarray, (K,)
        Per-round offsets (:func:`round_offsets`), NaN where unknown.
    period_s : float
        Emission period, s.

    Returns
    -------
    ndarray, (K,)
        Modelled offset for every round, m (also where ``offset_m`` was NaN).
    """
    from scipy.ndimage import median_filter

    t = rounds.round * period_s
    ok = np.isfinite(offset_m)
    if ok.sum() < 3:
        return offset_m.copy()
    use = ok.copy()
    for _ in range(3):
        coef = np.polyfit(t[use], offset_m[use], 1)
        resid = offset_m - np.polyval(coef, t)
        centre = np.median(resid[use])  # the first fit may be pulled off by the outliers
        scale = 1.4826 * np.median(np.abs(resid[use] - centre))
        use = ok & (np.abs(resid - centre) <= z_reject * max(scale, 1e-6))
    trend = np.polyval(coef, t)
    # slow wander about the line: running median of the residuals, outlier rounds filled with 0
    resid = np.where(use, offset_m - trend, 0.0)
    return trend + median_filter(resid, size=max(1, window_rounds), mode="nearest")
