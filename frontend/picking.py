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
still found next to its stronger reflections; a tracked speaker's pick later
than the prediction by more than the late gate is a reflection and dropped.

:class:`FirstPathPicker` picks every speaker of a round in one compiled call
(:func:`frontend.kernels.pick_first_paths`, the CLEAN fits included).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from frontend import kernels
from frontend.config import FrontendConfig
from frontend.matched import MatchedFilterBank


class Picks(NamedTuple):
    """First-path picks of a round's speakers, one row per speaker picked (arrays, as the kernel returns them)."""

    #: 1: a pick; 0: none (the floor was computed); -1: none, empty window (no floor)
    status: np.ndarray
    #: picked lag (index into the envelope)
    index: np.ndarray
    #: pick's power over the noise floor, dB
    snr_db: np.ndarray
    #: pick's power over the strongest peak, dB
    rel_db: np.ndarray
    #: noise-floor power used
    floor: np.ndarray
    #: the floor's median part and the level that bounded it (both valid where ``status >= 0``)
    median: np.ndarray
    level: np.ndarray
    #: the pick is earlier than the prediction by more than the gate
    jump: np.ndarray
    #: (R, K) kept peaks after the first path within a chirp length, strongest first, the first
    #: ``n_later[r]`` of row ``r`` (for the multi-path fit)
    later: np.ndarray
    n_later: np.ndarray


class FirstPathPicker:
    """First-path picking of every speaker of a round in one compiled call (:func:`frontend.kernels.pick_first_paths`).

    Parameters
    ----------
    mf : MatchedFilterBank
        Side-lobe envelopes and templates (the CLEAN fit).
    cfg : FrontendConfig
    dt_s : float
        Decimated lag step, s.
    n_pre : int
        Lags before a window whose median envelope power is the noise floor.
    dynamic_range : float
        Power ratio: the floor is at least the loudest recent pick's power times this.
    max_later : int
        Later peaks returned per pick (for the multi-path fit).
    """

    def __init__(self, mf: MatchedFilterBank, cfg: FrontendConfig, dt_s: float, n_pre: int, dynamic_range: float,
                 max_later: int = 4):
        self.mf, self.cfg, self.dt_s, self.n_pre = mf, cfg, dt_s, n_pre
        self.dyn, self.max_later = dynamic_range, max_later
        self.lookback = int(round(cfg.first_path_window_s / dt_s))
        self.track_hw = cfg.track_halfwidth_s / dt_s
        # CFAR bound over the floor (power ratio): tracked speaker, (re)acquired speaker, near the prediction
        self._cfar = (10 ** (cfg.threshold_db / 10), 10 ** ((cfg.threshold_db + cfg.reacquire_extra_db) / 10))
        self._expect = 10 ** (cfg.track_threshold_db / 10)
        self._rel = 10 ** (-cfg.first_path_rel_db / 10)
        self._sl_margin = 10 ** (cfg.sidelobe_margin_db / 10)
        self._clean_margin = 10 ** (cfg.clean_margin_db / 10)
        # the kernel's arguments that do not change from round to round (bound once: ~30 arguments a call)
        self._fixed_a = (self.dyn, self._cfar[0], self._cfar[1])
        self._fixed_b = (self.dt_s, self.track_hw, self._expect, self.n_pre, self.lookback, mf.sidelobe, self._rel,
                         self._sl_margin, cfg.clean_paths, self._clean_margin, self.max_later, mf._ctab, mf._tab_half,
                         mf._tab_step, mf.main_lobe_dec, mf._table_v, mf._table_t)

    def pick(self, js: list[int], env: np.ndarray, z: np.ndarray, bound: np.ndarray, lo: list[int], hi: list[int],
             median: list[float], level: float, pred_s: list[float], gate_s: list[float], origin: int) -> Picks:
        """Pick speakers ``js``' first paths.

        Parameters
        ----------
        js : list of int (or int64 array)
            Speakers (rows of ``env``, ``z``, ``bound``).
        env, z, bound : ndarray, (S, L)
            Envelope power, complex baseband correlation, cross-talk bound, every speaker.
        lo, hi : list of int (or int64 arrays)
            Search windows (indices into ``env``), per speaker of ``js``.
        median : list of float
            Noise-floor median where the window has too few lags before it (else NaN).
        level : float
            Loudest recent pick's envelope power (0: none yet).
        pred_s : list of float
            Each speaker's predicted arrival (lag ``origin`` at 0 s), NaN when not tracked:
            lowers the CFAR bound near it; a pick later than it by over ``gate_s`` is dropped.
        gate_s : list of float
            Each speaker's late gate, s (the reflection bound after its prediction).
        origin : int
            Decimated stream lag of ``env[:, 0]``.

        Returns
        -------
        Picks
            One row per speaker of ``js``.
        """
        return Picks(*kernels.pick_first_paths(
            np.asarray(js, dtype=np.int64), env, z, bound, np.asarray(lo, dtype=np.int64),
            np.asarray(hi, dtype=np.int64), np.array(median, dtype=np.float64), float(level), *self._fixed_a,
            np.array(pred_s, dtype=np.float64), np.array(gate_s, dtype=np.float64), int(origin), *self._fixed_b))
