"""Streaming detector: audio blocks in, arrivals of completed rounds out.

The batch path (:func:`frontend.pipeline.detect`) drives this same core over
large blocks, and nothing the core computes depends on how the caller blocks
the audio, so streaming with any block size gives the batch arrivals bit for bit:

* a fixed overlap-save grid (segments of ``nfft`` samples every ``hop``) feeds
  acquisition and the noise floors; a segment is correlated only when first used
  (acquisition, a noise floor or a window wider than a round's own segment), so in
  steady state the grid costs nothing;
* each round is processed from its own overlap-save segment, the one whose
  valid lags end where the round needs them (``lookahead_s`` after the
  latest predicted arrival, or its whole search window plus a chirp length for a
  speaker missed last round). That segment depends only on the tracks and the
  audio, and it is complete as soon as the audio the round needs is in.

So a round is reported once ``lookahead_s`` (4 ms) of audio after the end of its
last chirp has been pushed (plus up to 2 decimated samples): no waiting for a
full FFT hop. The very first rounds wait for acquisition
(``acquisition_periods`` periods).

Per round: (1) first-path pick per speaker in its search window, gated
against its track; (2) joint multi-path fit of each first path; (3) cross-talk
cancellation between speakers and a second fit; (4) arrivals reported, tracks
updated. Steps 1 and 2-3 are one compiled call each for all speakers
(:class:`frontend.picking.FirstPathPicker`, :meth:`frontend.matched.MatchedFilterBank.fit_first_paths`,
:mod:`frontend.kernels`): per-call overhead, not arithmetic, is the cost of
these small problems.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numpy as np
import scipy.ndimage

from fgslam.errors import AudioError
from fgslam.tools.dataset import Dataset, check_finite
from frontend import kernels
from frontend.chirps import waveform
from frontend.config import FrontendConfig, min_period_s
from frontend.matched import MatchedFilterBank
from frontend.picking import FirstPathPicker, Picks
from frontend.rounds import Track, fold_phases, round_start_phase
from frontend.synth import recording

log = logging.getLogger(__name__)

#: arrivals more than this far below the loudest recent one are not believed (noise-free input), dB
DYNAMIC_RANGE_DB = 80.0
#: shortest chirp the detector takes, samples (shorter ones have no band to filter: an IndexError deep inside)
MIN_CHIRP_SAMPLES = 16


def _median_of(values: list[float]) -> float:
    """Median of a few floats (as ``np.median``: the mean of the middle two of an even count)."""
    v = sorted(values)
    k = len(v) // 2
    return float(v[k]) if len(v) % 2 else float((v[k - 1] + v[k]) / 2)


class Arrival(NamedTuple):
    """One detected direct-path arrival. ``speaker`` indexes the chirp list / ``ds.speakers``."""

    round: int
    speaker: int
    t_s: float
    snr_db: float
    quality: float
    rel_db: float


class _Plan(NamedTuple):
    """What round ``k`` reads, from the tracks before it: search windows, predictions, audio needed."""

    k: int
    #: search window [lo, hi) per speaker, decimated stream lags
    lo: list[int]
    hi: list[int]
    #: predicted arrival per speaker, s (NaN: not tracked)
    pred_s: list[float]
    #: decimated lag up to which the round needs the envelope (exclusive)
    need: int


def check_chirps(ds: Dataset, fs_hz: float, cfg: FrontendConfig | None = None) -> list[np.ndarray]:
    """The speakers' chirp waveforms at ``fs_hz``, checked for detection (``AudioError`` with one line).

    Each needs ``MIN_CHIRP_SAMPLES`` samples or more, and the emission period
    :func:`frontend.config.min_period_s` of the longest chirp or more. A ``first_s`` is to be
    inside the recording (when there is a file).
    """
    if ds.emission is None:
        raise AudioError("dataset.toml: missing table [emission], required to detect arrivals")
    chirps = [waveform(s.chirp, fs_hz, ds.root) for s in ds.speakers]
    for spk, c in zip(ds.speakers, chirps):
        if len(c) < MIN_CHIRP_SAMPLES:
            raise AudioError(f"dataset.toml: speaker '{spk.id}': chirp of {len(c)} samples at {fs_hz:g} Hz, "
                             f"expected at least {MIN_CHIRP_SAMPLES} (a matched filter needs a waveform)")
    longest = max(range(len(chirps)), key=lambda j: len(chirps[j]))
    chirp_s = len(chirps[longest]) / fs_hz
    need_s = min_period_s(chirp_s, cfg)
    if ds.emission.period_s < need_s - 1.5 / fs_hz:  # (a sample's rounding of a nominal chirp_s is not refused)
        raise AudioError(f"dataset.toml: emission.period_s = {ds.emission.period_s:g} s, expected at least "
                         f"{need_s:.4g} s for chirps of {chirp_s:.4g} s (speaker '{ds.speakers[longest].id}' plays the "
                         "longest; the detector needs twice the chirp, and the chirp plus its windows)")
    first_s = ds.emission.first_s
    if ds.audio is not None and first_s is not None and first_s >= ds.audio.duration_s:
        raise AudioError(f"dataset.toml: emission.first_s = {first_s:g} s, expected a time inside the recording "
                         f"({ds.audio.file}: {ds.audio.duration_s:g} s)")
    return chirps


class StreamingDetector:
    """Matched filter, first-path picking and round association over a stream of blocks.

    Parameters
    ----------
    source : Dataset or list of ndarray
        A dataset with audio, chirps and ``[emission]``; or the chirp waveforms
        (each (M_j,), start at sample 0), then ``period_s`` (and ``first_s``) are required.
    fs_hz : float
        Sample rate of the stream, Hz.
    cfg : FrontendConfig, optional
    period_s, first_s : float, optional
        Emission schedule, when ``source`` is a list of waveforms.
    """

    def __init__(self, source: Dataset | list[np.ndarray], fs_hz: float, cfg: FrontendConfig | None = None,
                 period_s: float | None = None, first_s: float | None = None, speed_of_sound_mps: float = 343.0):
        self.cfg = cfg = cfg or FrontendConfig()
        if isinstance(source, Dataset):
            chirps = check_chirps(source, fs_hz, cfg)
            period_s, first_s = source.emission.period_s, source.emission.first_s
            speed_of_sound_mps = source.speed_of_sound_mps
        else:
            chirps = [np.asarray(c, dtype=np.float64) for c in source]
        if period_s is None:
            raise ValueError("period_s is required with a list of chirp waveforms")
        self.fs_hz, self.period_s, self.first_s = float(fs_hz), float(period_s), first_s
        self.mf = MatchedFilterBank.shared(chirps, fs_hz, cfg.nfft, cfg.oversample, cfg.crosstalk_weight)
        self._chirps = chirps
        self.n_speakers = len(chirps)
        dt = self.mf.dt_s
        self._dt = dt
        self._lookback = int(round(cfg.first_path_window_s / dt))
        self._n_pre = int(round(cfg.floor_window_s / dt))
        self._everyone = list(range(self.n_speakers))
        # per-round constants (power ratios; the paths per fit)
        self._dyn = 10 ** (-DYNAMIC_RANGE_DB / 10)
        self._negligible = 10 ** (cfg.negligible_db / 10)
        self._jump_clear = 10 ** (cfg.jump_crosstalk_db / 10)
        self._max_paths = cfg.multipath_max_paths if cfg.multipath_fit else 1
        self._picker = FirstPathPicker(self.mf, cfg, dt, self._n_pre, self._dyn)
        # data needed after a window: later paths (a chirp length) and their main lobes for the fit
        self._ahead = self.mf.n_chirp_dec + self.mf.main_lobe_dec + 8
        # per-round change of an arrival time: motion, plus 100 ppm of clock drift
        self._max_dev = cfg.max_speed_mps * self.period_s / speed_of_sound_mps + 1e-4 * self.period_s
        self._hw0 = cfg.search_half_width_s
        self._spread = min(cfg.max_spread_s, 0.45 * self.period_s)
        self._n_period = int(np.ceil(self.period_s / dt))
        # cross-talk bound: chirp i's leakage into filter j plus the margin (power ratio; 0 for i = j)
        self._leak = self.mf.cross_talk * (1 - np.eye(self.n_speakers)) * 10 ** (cfg.crosstalk_margin_db / 10)
        # input buffer (samples) and envelope ring (decimated lags), both with the global index of element 0
        # stream samples kept (from _audio_start), for the segments still to come: a view of _audio_buf
        # (from _audio_off), which grows by doubling, so a push copies only its block
        self._audio_buf = np.zeros(0)
        self._audio_off = 0
        self._audio = self._audio_buf
        self._audio_start = 0
        # the fixed grid: segment s covers the decimated lags [s hop_dec, (s + 1) hop_dec); it is complete
        # (and counted in _n_grid) once its audio is in, and computed only when first used (_grid_segment)
        self._buf_start = 0  # start of the fixed grid's next segment, samples
        self._n_grid = 0  # complete segments
        self._grid_z: dict[int, np.ndarray] = {}  # computed segments: complex baseband correlation
        self._grid_floor: dict[int, np.ndarray] = {}  # ... and their noise floor (median envelope power)
        self._env_start = 0  # grid lags before this are no longer needed
        self._floor_start = 0  # grid segments before this are no longer used for noise floors
        self._valid_end: int | None = None  # decimated lag end once the stream is finished
        self.samples_seen = 0
        self.clipped = 0
        self.peak_abs = 0.0
        # association state
        self._acq_start = 0
        self._acq_last: int | None = None  # the span start of the last successful acquisition
        self._tracks: list[Track | None] = [None] * self.n_speakers
        self._misses = [0] * self.n_speakers  # rounds missed in a row
        self._pending: list[tuple[int, float] | None] = [None] * self.n_speakers  # unconfirmed jump
        self._next_k: int | None = None
        self._cached: _Plan | None = None  # the next round's plan
        self._last_preds: tuple[int, list[float]] | None = None  # last round with picks: its predictions
        self.rounds_reported = 0
        self._grid_cap = 0  # fixed-grid lags below this are complete whatever the blocking (_noise_floor)
        self._level = 0.0  # envelope power of the loudest recent pick

    # ------------------------------------------------------------------ input
    def warm_up(self) -> None:
        """Run the compiled kernels once, on a short synthetic stream of this detector's chirps.

        numba compiles the kernels on their first use (about 17 s with a cold cache,
        after an install or upgrade; 0.3 s to load them from the cache). Inside a live
        stream that would stall the first rounds and overflow the input queue, so a
        live run calls this before it opens the device. This detector is not touched.
        """
        n = len(self._chirps)
        arrivals_s = (np.arange(8)[:, None] + 0.3) * self.period_s + 0.003 * np.arange(n)[None, :]
        x = recording(self._chirps, self.fs_hz, arrivals_s, 9 * self.period_s,
                      echoes=[[(0.002, 0.7)]] * n, noise_std=1e-3)
        other = StreamingDetector(self._chirps, self.fs_hz, self.cfg, period_s=self.period_s)
        other.push(0.2 / n * x)
        other.flush()

    def push(self, block: np.ndarray) -> list[Arrival]:
        """Feed the next samples (any length); return arrivals of rounds completed by them."""
        block = np.asarray(block, dtype=np.float64)
        if block.ndim != 1:
            raise AudioError(f"expected a mono block of samples, got shape {block.shape}")
        if self._valid_end is not None:
            raise RuntimeError("push() after flush()")
        if len(block):
            # the block copied behind the kept audio in the pass that counts its clipped samples
            clipped, peak = kernels.clip_count(block, self.cfg.clip_level, self._room(len(block)))
            if not math.isfinite(peak):  # (NaN or inf: a float WAV can hold them; the matched filter cannot)
                check_finite(block, self.samples_seen, self.fs_hz)
            self.clipped += clipped
            self.peak_abs = max(self.peak_abs, peak)
        self.samples_seen += len(block)
        self._audio = self._audio_buf[self._audio_off:self._audio_off + len(self._audio) + len(block)]
        out: list[Arrival] = []
        while self.samples_seen - self._buf_start >= self.mf.nfft:
            self._complete_segment()
            out += self._advance()
        return out + self._advance()

    def flush(self) -> list[Arrival]:
        """End of stream: process the tail (zero-padded) and the rounds it completes."""
        if self._valid_end is None:
            n_valid = max(0, self.samples_seen - self.mf.n_chirp + 1)  # lags whose whole chirp was recorded
            self._valid_end = -(-n_valid // self.mf.decim)
            while self._buf_start < n_valid:
                self._complete_segment()
        return self._advance()

    def _room(self, n: int) -> np.ndarray:
        """Buffer space for ``n`` samples after the kept audio (moved to the buffer's front, or a buffer twice as
        large, if full); the caller fills it, then extends the kept audio over it."""
        n_kept = len(self._audio)
        if self._audio_off + n_kept + n > len(self._audio_buf):
            buf = self._audio_buf if 2 * (n_kept + n) <= len(self._audio_buf) else np.empty(2 * (n_kept + n))
            buf[:n_kept] = self._audio
            self._audio_buf, self._audio_off = buf, 0
            self._audio = buf[:n_kept]
        end = self._audio_off + n_kept
        return self._audio_buf[end:end + n]

    def _samples(self, start: int) -> np.ndarray:
        """``nfft`` stream samples from ``start`` (zeros past the end of the stream)."""
        seg = self._audio[start - self._audio_start:start - self._audio_start + self.mf.nfft]
        return seg if len(seg) == self.mf.nfft else np.pad(seg, (0, self.mf.nfft - len(seg)))

    def _complete_segment(self) -> None:
        """The fixed grid's next segment has its audio (or the stream ended): count it, compute it later."""
        self._n_grid += 1
        self._buf_start += self.mf.hop

    def _grid_segment(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Segment ``s`` of the fixed overlap-save grid (computed on first use): (z (S, hop_dec), floor (S,))."""
        if s not in self._grid_z:
            start = s * self.mf.hop
            if start < self._audio_start:  # (an invariant of _trim: the audio of every usable segment is kept)
                raise RuntimeError(f"grid segment {s} requested after its audio was dropped")
            z = self.mf.baseband(self._samples(start), start)
            power = z[:, ::4].real ** 2 + z[:, ::4].imag ** 2
            k = power.shape[1] // 2  # the median per speaker (as np.median: partition, mean of the middle two)
            if power.shape[1] % 2:
                med = np.partition(power, k, axis=1)[:, k]
            else:
                part = np.partition(power, (k - 1, k), axis=1)
                med = (part[:, k - 1] + part[:, k]) / 2
            self._grid_z[s], self._grid_floor[s] = z, med
        return self._grid_z[s], self._grid_floor[s]

    def _grid(self, lo: int, hi: int) -> np.ndarray:
        """Fixed-grid complex envelope at decimated lags [lo, hi) (complete segments only), (S, hi - lo)."""
        h = self.mf.hop_dec
        hi = min(hi, self._n_grid * h)
        parts = [self._grid_segment(s)[0][:, max(lo - s * h, 0):hi - s * h] for s in range(lo // h, -(-hi // h))]
        if not parts:
            return np.zeros((self.n_speakers, 0), dtype=np.complex128)
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    @property
    def _env_end(self) -> int:
        """End of the fixed grid's envelope, decimated lags."""
        end = self._n_grid * self.mf.hop_dec
        return end if self._valid_end is None else min(end, self._valid_end)

    def _round_segment(self, need: int) -> int:
        """First decimated lag of round's own segment: the one whose valid lags end at ``need``."""
        return max(0, need - self.mf.hop_dec)

    def _ready(self, need: int) -> bool:
        """Is the audio for a round needing the envelope up to lag ``need`` in?"""
        seg0 = self._round_segment(need)
        return self.samples_seen >= seg0 * self.mf.decim + self.mf.nfft and self._env_end >= seg0

    def _round_env(self, lo: int, hi: int, need: int) -> np.ndarray:
        """Complex envelope at decimated lags [lo, hi) for a round needing it up to ``need``.

        From the round's own overlap-save segment, the one whose valid lags end at
        ``need`` (lags before it, if any, from the fixed grid): it depends only on ``need``
        and the audio, not on how the stream was blocked, and it is complete as soon as
        the audio up to ``need`` is in -- no waiting for a fixed segment to fill.
        """
        seg0 = self._round_segment(need)
        z = self.mf.baseband(self._samples(seg0 * self.mf.decim), seg0 * self.mf.decim)
        own = z[:, max(0, lo - seg0):hi - seg0]
        if lo >= seg0:
            return own
        # (into a view of a wider array, non-contiguous as the slice above: the kernels then see one array
        # type; a contiguous one made numba load a second specialisation of each, ~50 ms once per process)
        out = np.empty((self.n_speakers, hi - lo + 1), dtype=np.complex128)[:, :hi - lo]
        return np.concatenate([self._grid(lo, seg0), own], axis=1, out=out)

    def _trim(self, keep_from: int) -> None:
        self._env_start = max(self._env_start, keep_from)
        self._floor_start = max(self._floor_start, (keep_from - self._n_period) // self.mf.hop_dec - 1)
        first = min(self._env_start // self.mf.hop_dec, self._floor_start)  # the first grid segment still used
        for s in [s for s in self._grid_z if s < first]:
            del self._grid_z[s], self._grid_floor[s]
        # audio: the grid segments still used and every round segment still to come start after this
        drop = min(first * self.mf.hop, self._env_start * self.mf.decim - self.mf.nfft) - self._audio_start
        if drop > 0:
            self._audio = self._audio[drop:]
            self._audio_off += drop
            self._audio_start += drop

    def _noise_floor(self, j: int, lo: int, hi: int) -> float:
        """Largest segment floor over the period before ``hi`` (decimated lags).

        Only segments of the fixed grid that start no later than the round's own segment
        (:meth:`_round_env`): they are complete once the round's audio is in, in batch and
        streaming alike.
        """
        seg_lo = max(self._floor_start, (hi - self._n_period) // self.mf.hop_dec)
        seg_hi = min(self._n_grid, hi // self.mf.hop_dec + 1, self._grid_cap // self.mf.hop_dec + 1)
        return max((float(self._grid_segment(s)[1][j]) for s in range(seg_lo, seg_hi)), default=0.0)

    # ------------------------------------------------------------------ association
    def _advance(self) -> list[Arrival]:
        """Process the rounds whose audio is in."""
        out: list[Arrival] = []
        finished = self._valid_end is not None
        while True:
            if self._next_k is None:
                if not self._acquire(finished):
                    break
                continue
            if self._cached is None or self._cached.k != self._next_k:
                self._cached = self._plan(self._next_k)
            plan = self._cached  # (the tracks change only when a round is processed)
            if not finished and not self._ready(plan.need):
                break
            if finished and min(plan.lo) >= self._env_end:
                break  # this round is past the end of the recording
            out += self._process_round(plan)  # (plans the next round)
        return out

    def _acquire(self, finished: bool) -> bool:
        """Try to find the speakers' arrival phases in the acquisition span; True on success."""
        cfg = self.cfg
        span = cfg.acquisition_periods * self._n_period
        while True:
            avail = self._env_end - self._acq_start
            if avail < span and not (finished and avail > self._n_period):
                return False
            env = np.abs(self._grid(self._acq_start, self._acq_start + min(span, avail))) ** 2
            t0 = self._acq_start * self._dt
            phase_s, folded = fold_phases(env, t0, self._dt, self.period_s)
            floor = np.median(folded, axis=1)
            peak_bin = np.argmax(folded, axis=1)
            peak = folded[np.arange(self.n_speakers), peak_bin]
            # the other speakers' fold at that phase, times their cross-talk into this filter
            near = scipy.ndimage.maximum_filter1d(folded, 2 * self.mf.n_chirp_dec + 1, axis=1, mode="wrap")
            xt = (self.mf.cross_talk * near[:, peak_bin]).max(axis=0, where=~np.eye(self.n_speakers, dtype=bool),
                                                              initial=0.0)
            ok = (peak >= floor * 10 ** (cfg.acquisition_threshold_db / 10)) \
                & (peak >= xt * 10 ** (cfg.crosstalk_margin_db / 10))
            if ok.any():
                break
            if finished and avail <= span:
                return False
            self._acq_start += self._n_period
            self._trim(self._acq_start - self._n_period)
        self._acq_last = self._acq_start
        start_phase, offset_s = round_start_phase(phase_s[peak_bin[ok]], self.period_s)
        # first round: the earliest whose latest acquired window reaches into the span
        reach = offset_s.max() + self._hw0
        first_t = t0 + np.mod(start_phase - t0, self.period_s)
        while first_t - self.period_s + reach >= max(t0, self._env_start * self._dt):
            first_t -= self.period_s
        if self._last_preds is not None:  # re-acquisition: continue the count from the predictions' median
            k_prev, preds = self._last_preds
            t_prev = _median_of(preds)
            k = k_prev + int(round((first_t - t_prev) / self.period_s))
        else:
            anchor = self.first_s if self.first_s is not None else np.mod(first_t, self.period_s)
            k = int(round((first_t - anchor) / self.period_s))
        back = cfg.acquisition_periods  # as if last seen that many rounds ago: the first window is wide
        for j, off in zip(np.nonzero(ok)[0], offset_s):
            self._tracks[j] = Track(k - back, first_t + off - back * self.period_s, self.period_s,
                                    cfg.alpha, cfg.beta, self._max_dev)
            self._misses[j] = 0
        self._next_k = k
        log.debug("acquired %d of %d speakers at %.3f s, first round %d", ok.sum(), self.n_speakers, first_t, k)
        return True

    def _plan(self, k: int) -> _Plan:
        """Round ``k``'s search windows, predictions and audio need, from the tracks.

        Window: the prediction +- the search half width, widened per missed round; an untracked
        speaker searches around the others' median. Need: a speaker tracked last round needs
        ``lookahead_s`` after its prediction (its arrival may be late by the late gate only); else its
        whole window plus a chirp length (later paths).
        """
        cfg, dt = self.cfg, self._dt
        pred = [math.nan if tr is None else tr.predict(k) for tr in self._tracks]
        center = _median_of([p for tr, p in zip(self._tracks, pred) if tr is not None]) if None in self._tracks \
            else math.nan  # (only an untracked speaker's window needs it)
        lo, hi, need = [], [], []
        for tr, p in zip(self._tracks, pred):
            if tr is None:
                c, hw = center, self._spread
            else:
                c, hw = p, min(self._hw0 + cfg.search_growth_s * max(0, k - tr.k - 1), self._spread)
            lo.append(math.floor((c - hw) / dt))
            hi.append(math.ceil((c + hw) / dt) + 1)
            n = hi[-1] + self._ahead
            if tr is not None and tr.k == k - 1:
                n = min(n, math.ceil((p + cfg.lookahead_s) / dt) + 1)
            need.append(n)
        return _Plan(k, lo, hi, pred, max(need))

    def _pick(self, js: list[int], plan: _Plan, lo: list[int], hi: list[int], region: np.ndarray, zreg: np.ndarray,
              bound: np.ndarray, origin: int, level: float,
              windows: tuple[np.ndarray, np.ndarray] | None = None) -> Picks:
        """First-path picks of speakers ``js`` in their windows ``[lo[j], hi[j])`` of ``region`` (lag ``origin`` at 0).

        ``level``: the loudest recent pick's power (0: none yet). One row per speaker of ``js``
        (:class:`frontend.picking.FirstPathPicker`). ``windows``: ``lo``, ``hi`` of ``js`` as int64
        arrays, when the caller has them.
        """
        cfg, n = self.cfg, region.shape[1]
        median, gate = [], []
        for j in js:
            # noise floor: median envelope power just before the window, where this speaker's own reverberation
            # has not started (the period median would count it as noise); the grid's floors where too few lags
            lo_j, hi_j = max(lo[j], 1), min(hi[j], n - 1)
            few = hi_j > lo_j and min(lo_j, self._n_pre) < 16
            median.append(self._noise_floor(j, origin + lo_j, origin + hi_j) if few else math.nan)
            tr = self._tracks[j]
            gate.append(0.0 if tr is None else cfg.late_gate_s + cfg.late_gate_growth_s * (plan.k - tr.k - 1))
        lo_js, hi_js = windows if windows is not None else ([lo[j] for j in js], [hi[j] for j in js])
        return self._picker.pick(js, region, zreg, bound, lo_js, hi_js, median, level, [plan.pred_s[j] for j in js],
                                 gate, origin)

    def _process_round(self, plan: _Plan) -> list[Arrival]:
        """Process round ``plan.k`` (:meth:`_plan`)."""
        cfg, mf, k = self.cfg, self.mf, plan.k
        base = self._env_start
        self._grid_cap = self._round_segment(plan.need)  # (see _noise_floor)
        end = plan.need if self._valid_end is None else min(plan.need, self._valid_end)
        origin = base + max(0, min(plan.lo) - self._lookback - self._n_pre - mf.n_chirp_dec - 2 - base)
        zreg = self._round_env(origin, end, plan.need)
        region = kernels.power(zreg)
        lo, hi = [x - origin for x in plan.lo], [x - origin for x in plan.hi]
        windows = np.array(lo, dtype=np.int64), np.array(hi, dtype=np.int64)
        # cross-talk bound: other speakers' envelope (max over a chirp length) times their leakage into us,
        # where the picks look (each window and the lookback before it)
        bound = kernels.crosstalk_bound(region, self._leak, mf.n_chirp_dec, windows[0] - self._lookback, windows[1])
        # 1. first-path pick per speaker, gated against the track
        # (all speakers at once with the level before the round; a speaker whose floor the level raised
        # by an earlier speaker's pick changes is picked again -- only on noise-free input)
        level0 = self._level
        picks = self._pick(self._everyone, plan, lo, hi, region, zreg, bound, origin, level0, windows)
        status, index, snr_db = picks.status.tolist(), picks.index.tolist(), picks.snr_db.tolist()
        dyn = self._dyn
        kept = []  # speakers with a pick
        for j in range(self.n_speakers):
            if status[j] >= 0 and self._level != level0:
                median, level = float(picks.median[j]), float(picks.level[j])
                if max(median, (self._level or level) * dyn) != max(median, level * dyn):
                    again = self._pick([j], plan, lo, hi, region, zreg, bound, origin, self._level)
                    for field, row in zip(picks, again):
                        field[j] = row[0]
                    status[j], index[j], snr_db[j] = int(again.status[0]), int(again.index[0]), float(again.snr_db[0])
            if status[j] != 1:
                self._misses[j] += 1
                if self._tracks[j] is not None and self._misses[j] >= cfg.lost_after_rounds:
                    self._tracks[j] = None
                continue
            kept.append(j)
            self._level = max(self._level, float(region[j, index[j]]))
        # a round is only believed when one of its chirps clears the blind threshold: weaker picks
        # (track-before-detect) in a round of silence (dropped round, end of emission) are noise
        if kept and max(snr_db[j] for j in kept) < cfg.threshold_db:
            for j in kept:
                self._misses[j] += 1
            kept = []
        # 2. sub-sample timing: joint fit of each first path with its strongest later paths, and
        # 3. the neighbours' fitted paths leaking through each filter removed (cross-talk), fit again
        first_tau = []  # first-path delay per speaker of kept, decimated lags from origin
        if kept:  # all speakers in one call
            rows = kept if len(kept) < self.n_speakers else slice(None)  # (a view, not a copy, for all)
            tau, amp, n_paths = mf.fit_first_paths(kept, region, zreg, [index[j] for j in kept], picks.later[rows],
                                                   picks.n_later[rows],
                                                   self._max_paths, self._negligible, cfg.crosstalk_iterations,
                                                   origin, cfg.leading_edge)
            first_tau = tau[:, 0].tolist()
        self._level *= 0.99  # the level forgets over ~100 rounds
        # 4. a reflection inside the first path's main lobe: fit two paths there, keep the earlier
        if cfg.split_gain_db is not None and kept:
            paths = {j: (tau[r, :n_paths[r]], amp[r, :n_paths[r]]) for r, j in enumerate(kept)}
            for r, j in enumerate(kept):
                t, a = paths[j]
                zj = mf.cancel_cross_talk(j, zreg[j], paths, origin) if cfg.crosstalk_iterations else zreg[j]
                floor = float(picks.floor[j])
                noise = floor / np.log(2)  # median of exponential power = ln 2 * mean
                t = t.copy()
                t[0] = mf.split_first(j, zj, t, a, noise, 10 ** (cfg.split_gain_db / 10),
                                      floor * 10 ** (cfg.track_threshold_db / 10))
                paths[j] = (t, a)
                first_tau[r] = float(t[0])
        # 5. arrivals, and the tracks updated
        out = []
        preds = {}
        rel_db, jump = picks.rel_db.tolist(), picks.jump.tolist()
        for j, tau_j in zip(kept, first_tau):
            t_s = (origin + tau_j) * self._dt
            tr = self._tracks[j]
            if tr is None:
                self._tracks[j] = tr = Track(k - 1, t_s - self.period_s, self.period_s, cfg.alpha, cfg.beta,
                                             self._max_dev)
            preds[j] = tr.predict(k)
            if jump[j]:
                # earlier than the track by more than the gate: a direct path the track missed, or a
                # false pick; believed (and the track moved) only when the next round confirms it
                pend = self._pending[j]
                gate = cfg.late_gate_s + cfg.late_gate_growth_s * (k - tr.k - 1)
                # never onto a pick that a neighbour's cross-talk could explain (it would pull the track)
                clear = region[j, index[j]] >= bound[j, index[j]] * self._jump_clear
                confirmed = clear and (snr_db[j] >= cfg.threshold_db + cfg.jump_extra_db or (
                    pend is not None and k - pend[0] <= cfg.jump_confirm_rounds
                    and abs(t_s - (pend[1] + (k - pend[0]) * tr.rate_s)) <= gate))
                self._pending[j] = (k, t_s)
                if not confirmed:
                    del preds[j]
                    self._misses[j] += 1
                    continue
                innovation = t_s - preds[j]
                tr.reset(k, t_s)
            else:
                innovation = tr.update(k, t_s)
            self._misses[j] = 0
            quality = (min(max((snr_db[j] - cfg.threshold_db) / 20.0, 0.0), 1.0)
                       * math.exp(-0.5 * (innovation / self._hw0) ** 2))
            if k >= 0:
                out.append(Arrival(k, j, t_s, snr_db[j], quality, rel_db[j]))
        if preds:
            self._last_preds = (k, list(preds.values()))
        if self._tracks.count(None) == self.n_speakers:
            # every speaker lost: acquire again from here, continuing the round count
            self._next_k = None
            # (and at least a period after the last acquisition's span: rounds of a re-acquisition can fall
            # before the chirps it found, and when those are lost again the same span would be found forever)
            self._acq_start = max(self._env_start, min(plan.hi) - self._n_period,
                                  self._acq_last + self._n_period)
            self._cached = None
            return out
        self._next_k = k + 1
        self._cached = nxt = self._plan(k + 1)
        keep = min(nxt.lo) - self._lookback - self._n_pre - mf.n_chirp_dec - self._n_period - 4
        self._trim(min(max(self._env_start, keep), self._n_grid * self.mf.hop_dec))
        if out:
            self.rounds_reported += 1
        return out
