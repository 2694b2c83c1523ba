"""Measurement residuals against a solution (diagnostics, no estimation)."""

from __future__ import annotations

import numpy as np

from fgslam.core.metrics import interpolate_track


def round_residuals_m(round_idx: np.ndarray, speaker_idx: np.ndarray, t_s: np.ndarray, c_mps: float,
                      track_t_s: np.ndarray, track_m: np.ndarray, speakers_m: np.ndarray) -> np.ndarray:
    """Pseudo-range residuals of per-round arrivals against a trajectory and a speaker map, m.

    Each arrival's pseudo-range ``c t`` minus the predicted range ``|x - s_j|``
    holds the round's unknown emission offset; subtracting the round's median
    removes it, leaving what the solution does not explain (noise, echoes,
    unmodelled latency).

    Parameters
    ----------
    round_idx, speaker_idx, t_s : ndarray, (N,)
        Arrivals: round, speaker index (row of ``speakers_m``), time in s.
    track_t_s : ndarray, (M,)
    track_m : ndarray, (M, d)
        Estimated receiver track.
    speakers_m : ndarray, (J, d)
        Estimated speaker positions (NaN rows for speakers without an estimate).

    Returns
    -------
    ndarray, (N,)
        Residual per arrival in m; NaN where the round has fewer than two arrivals.
    """
    x = interpolate_track(t_s, track_t_s, track_m)
    raw = c_mps * t_s - np.linalg.norm(x - speakers_m[speaker_idx], axis=1)
    out = np.full(len(t_s), np.nan)
    order = np.argsort(round_idx, kind="stable")
    bounds = np.flatnonzero(np.diff(round_idx[order])) + 1
    for group in np.split(order, bounds):
        vals = raw[group]
        ok = np.isfinite(vals)
        if ok.sum() >= 2:
            out[group] = vals - np.median(vals[ok])
    return out
