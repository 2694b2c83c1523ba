"""Round association: acquire the emission schedule, then track each speaker round by round.

Acquisition (no knowledge of ``first_s`` needed): each speaker's envelope over
``acquisition_periods`` periods is folded modulo ``period_s`` and smoothed
over ~1 ms (the receiver moves a little between periods); the fold's maximum
gives the speaker's arrival phase if it clears ``acquisition_threshold_db``
over the fold's median and the other speakers' cross-talk. The acquired
phases of one emission round lie within a short span (room size / c plus
latencies): the largest circular gap between them marks where a round
starts, which fixes the order of the speakers inside a round even when the
round straddles a period boundary.

Tracking: one alpha-beta filter per speaker on its arrival time, with a rate
(seconds per round) started at ``period_s`` that absorbs clock drift (ppm)
and the receiver's motion, bounded by ``max_speed_mps * period_s / c``. A
pick later than the prediction by more than ``late_gate_s`` is a reflection
(the direct path was missed) and is dropped; a pick earlier by more than the
gate is a direct path the track had missed: the track jumps to it (optionally
only once a consistent early pick confirms it, ``jump_extra_db``). Round ``k``'s search window is the prediction
+- ``search_half_width_s``, widened by ``search_growth_s`` per missed round
(missed chirps, dropped rounds) up to ``max_spread_s``. A speaker missed for
``lost_after_rounds`` rounds falls back to a wide search around the other
speakers; if every speaker is lost, acquisition restarts and the round count
continues from the last tracked round's time, so numbering survives gaps.

Round numbering (``round`` column): round k is the k-th period of the
schedule. With ``first_s`` given, the first acquired round, whose earliest
arrival is at time ``T``, is number ``round((T - first_s) / period_s)`` --
the round whose emission is nearest ``first_s + k * period_s``, since the
flight time and latency (tens of ms) are small against half a period.
Without ``first_s`` the same rule is used with ``first_s`` replaced by the
phase ``T mod period_s``, so round 0 is the first period of the recording.
After that, rounds are counted by tracking (one per period step), so the
numbering stays consistent under drift over long recordings. Rounds with a
negative number (before ``first_s``) are not reported.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage


def fold_phases(env: np.ndarray, t0_s: float, dt_s: float, period_s: float, smooth_s: float = 0.001
                ) -> tuple[np.ndarray, np.ndarray]:
    """Fold envelope power modulo the period.

    Parameters
    ----------
    env : ndarray, (n_speakers, L)
        Envelope power, sample i at time ``t0_s + i * dt_s``.

    Returns
    -------
    phase_s : ndarray, (n_bins,)
        Phase of each bin in [0, period_s).
    folded : ndarray, (n_speakers, n_bins)
        Sum of envelope power per phase bin, circularly smoothed over ``smooth_s``.
    """
    n_bins = max(1, int(round(period_s / dt_s)))
    t = t0_s + np.arange(env.shape[1]) * dt_s
    bins = np.floor(np.mod(t, period_s) / period_s * n_bins).astype(np.int64) % n_bins
    folded = np.stack([np.bincount(bins, weights=e, minlength=n_bins) for e in env])
    width = max(1, int(round(smooth_s / dt_s)))
    folded = scipy.ndimage.uniform_filter1d(folded, width, axis=1, mode="wrap")
    return (np.arange(n_bins) + 0.5) * period_s / n_bins, folded


def round_start_phase(phases_s: np.ndarray, period_s: float) -> tuple[float, np.ndarray]:
    """Where a round starts, from the acquired speakers' arrival phases.

    Returns
    -------
    start_s : float
        Phase (in [0, period_s)) of the round's earliest arrival: the one after the largest circular gap.
    offset_s : ndarray, like ``phases_s``
        Each speaker's arrival after ``start_s`` within a round, in [0, period_s).
    """
    order = np.sort(np.mod(phases_s, period_s))
    gaps = np.diff(np.concatenate([order, order[:1] + period_s]))
    start = float(order[(int(np.argmax(gaps)) + 1) % len(order)])
    return start, np.mod(phases_s - start, period_s)


class Track:
    """Alpha-beta filter on one speaker's arrival time per round.

    Parameters
    ----------
    t_s : float
        Arrival time in round ``k``.
    rate_s : float
        Initial seconds per round (the period).
    """

    def __init__(self, k: int, t_s: float, rate_s: float, alpha: float, beta: float, max_rate_dev_s: float):
        self.k, self.t_s, self.rate_s = k, t_s, rate_s
        self.period_s = rate_s
        self.alpha, self.beta, self.max_dev = alpha, beta, max_rate_dev_s

    def predict(self, k: int) -> float:
        return self.t_s + (k - self.k) * self.rate_s

    def update(self, k: int, t_s: float) -> float:
        """Fold in the measurement ``t_s`` of round ``k``; returns the innovation, s.

        The innovation counts at most ``max_rate_dev_s`` per round step (the most the
        arrival can move), and the rate stays within that of the period: one wrong
        pick (a reflection inside the gate) cannot run the track away.
        """
        steps = k - self.k
        innovation = t_s - self.predict(k)
        # (min/max of floats: np.clip on scalars costs ~10 us a call)
        bounded = float(min(max(innovation, -self.max_dev * steps), self.max_dev * steps))
        self.t_s = self.predict(k) + self.alpha * bounded
        self.rate_s = float(min(max(self.rate_s + self.beta * bounded / steps, self.period_s - self.max_dev),
                                self.period_s + self.max_dev))
        self.k = k
        return innovation

    def reset(self, k: int, t_s: float) -> None:
        """Jump to ``t_s`` in round ``k`` (an earlier direct path found), keeping the rate."""
        self.k, self.t_s = k, t_s
