"""First-path picking in one speaker's correlation envelope, against echoes, side lobes and cross-talk.

Indoors the direct path is often weaker than a reflection, so the strongest
peak is not the answer. In a search window the picker

1. keeps the local maxima of the envelope power that clear three bounds:
   the CFAR bound (``threshold_db`` over the noise floor, the median envelope
   power of the preceding period -- chirps fill a small part of it, so the
   median is the noise and reverberation level), and the cross-talk bound
   (the other speakers' envelope near that lag times the measured cross-talk
   of their chirp into this filter, plus ``crosstalk_margin_db``);
2. takes the strongest of them inside the window;
3. removes the strongest path and its strongest later neighbours (a joint
   complex fit, CLEAN) and returns the earliest local maximum of the residual at
   most ``first_path_window_s`` before it that clears the CFAR and cross-talk
   bounds, is within ``first_path_rel_db`` of the strongest, and exceeds the
   removed paths' raw side-lobe envelope plus ``clean_margin_db``; else the
   strongest. A weaker but earlier direct path wins over a strong reflection, a
   side lobe of that reflection does not. (Without CLEAN: the earliest kept
   maximum above the side lobes of every later, stronger peak plus
   ``sidelobe_margin_db``.)

SNR is the picked peak's power over the noise floor (dB, after the matched
filter).

Track-before-detect: where a tracked speaker's direct path is expected
(prediction +- ``track_halfwidth_s``) the CFAR bound is lowered to
``track_threshold_db``, so a direct path too weak for the blind threshold is
still found next to its stronger reflections.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import NamedTuple

import numpy as np

from frontend import kernels


class Pick(NamedTuple):
    """A picked first path: ``index`` into the envelope, ``snr_db``, and ``rel_db`` (first / strongest)."""

    index: int
    snr_db: float
    rel_db: float
    #: kept peaks after the first path within a chirp length, strongest first (for the multi-path fit)
    later: list[int]
    #: noise-floor power used
    floor: float


def local_maxima(env: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Indices ``i`` in ``[max(lo, 1), min(hi, len - 1))`` with ``env[i-1] <= env[i] > env[i+1]``."""
    return kernels.local_maxima(env, int(lo), int(hi))


def pick_first_path(env: np.ndarray, lo: int, hi: int, floor: float, bound: np.ndarray, sidelobe: np.ndarray,
                    lookback: int, threshold_db: float, rel_db: float, sidelobe_margin_db: float,
                    expect: tuple[int, int] | None = None, expect_threshold_db: float | None = None,
                    max_later: int = 4, clean: Callable[[list[int]], np.ndarray] | None = None,
                    clean_margin_db: float = -6.0, clean_paths: int = 3) -> Pick | None:
    """Pick the first path of one arrival.

    Parameters
    ----------
    env : ndarray, (L,)
        Envelope power of this speaker's filter (decimated lags).
    lo, hi : int
        Search window for the strongest peak, indices into ``env``.
    floor : float
        Noise-floor power.
    bound : ndarray, (L,)
        Cross-talk power bound per lag (0 where none).
    sidelobe : ndarray, (K,)
        Side-lobe power envelope of this chirp relative to its peak, by |lag|.
    lookback : int
        How far before the strongest peak the first path is searched, samples.
    threshold_db, rel_db, sidelobe_margin_db : float
        See the module docstring.
    expect : (int, int), optional
        Index range where a tracked direct path is expected; there the CFAR
        bound is ``expect_threshold_db`` instead (track-before-detect).
    clean : callable, optional
        ``clean(peaks) -> residual envelope power`` (like ``env``) with the paths
        at ``peaks`` fitted and removed. When given, earlier peaks are looked for
        in the residual of the strongest ``clean_paths`` paths (their side lobes
        gone); the raw envelope there must still exceed the removed paths' side-lobe
        envelope by ``clean_margin_db`` (paths merged in the strongest peak leave
        side lobes the fit does not remove).

    Returns
    -------
    Pick or None when no peak clears the bounds.
    """
    steps = first_path_steps(env, lo, hi, floor, bound, sidelobe, lookback, threshold_db, rel_db,
                             sidelobe_margin_db, expect, expect_threshold_db, max_later, clean is not None,
                             clean_margin_db, clean_paths)
    try:
        peaks = next(steps)
        while True:
            peaks = steps.send(clean(peaks))
    except StopIteration as done:
        return done.value


def first_path_steps(env: np.ndarray, lo: int, hi: int, floor: float, bound: np.ndarray, sidelobe: np.ndarray,
                     lookback: int, threshold_db: float, rel_db: float, sidelobe_margin_db: float,
                     expect: tuple[int, int] | None = None, expect_threshold_db: float | None = None,
                     max_later: int = 4, clean: bool = False, clean_margin_db: float = -6.0,
                     clean_paths: int = 3) -> Generator[list[int], np.ndarray, Pick | None]:
    """:func:`pick_first_path` as a generator, so that the CLEAN fits of several speakers can be batched.

    With ``clean``, it may yield the peaks to remove and expects the residual envelope
    power (like ``env``) sent back; it returns the Pick (or None). The loops are
    compiled (:mod:`frontend.kernels`).
    """
    cfar = floor * 10 ** (threshold_db / 10)
    expect_lo, expect_hi = expect if expect is not None else (0, 0)
    expect_cfar = floor * 10 ** (expect_threshold_db / 10) if expect is not None else cfar
    rel = 10 ** (-rel_db / 10)
    cand, power, s, earlier = kernels.strongest_peak(env, bound, lo, hi, lookback, cfar, expect_lo, expect_hi,
                                                     expect_cfar, rel)
    if s < 0:
        return None
    strongest = power[s]
    sl_margin = 10 ** (sidelobe_margin_db / 10)
    reach = len(sidelobe)
    first = s
    if earlier and clean:
        # CLEAN: remove the strongest paths, then look for an earlier one in what is left
        peaks = np.concatenate([cand[s:s + 1], kernels.later_peaks(cand, power, cand[s], reach, clean_paths - 1)])
        res = yield peaks.tolist()
        c = kernels.first_after_clean(env, res, bound, peaks, sidelobe, lookback, cfar, expect_lo, expect_hi,
                                      expect_cfar, strongest * rel, 10 ** (clean_margin_db / 10), sl_margin)
        if c >= 0:
            return Pick(index=c, snr_db=float(10 * np.log10(res[c] / floor)),
                        rel_db=float(10 * np.log10(res[c] / strongest)),
                        later=kernels.later_peaks(cand, power, c, reach, max_later).tolist(), floor=floor)
        earlier = False
    if earlier:
        first = kernels.first_not_side_lobe(cand, power, s, lookback, strongest * rel, sidelobe, sl_margin)
    c = int(cand[first])
    return Pick(index=c, snr_db=float(10 * np.log10(power[first] / floor)),
                rel_db=float(10 * np.log10(power[first] / strongest)),
                later=kernels.later_peaks(cand, power, c, reach, max_later).tolist(), floor=floor)
