"""Matched filter bank: blockwise (overlap-save), in-band, complex baseband, decimated.

Every speaker's chirp is correlated with the recording in one pass per FFT
segment: one real FFT of the segment, then per speaker the in-band bins (the
chirp spectrum within 20 dB of its maximum: the in-band pre-filter) are
multiplied by the conjugate chirp spectrum, weighted by the share of each
bin's chirp power that is this speaker's (less cross-talk where neighbouring
bands overlap), the negative frequencies are dropped (analytic signal), the
band is shifted to 0 Hz and inverse-transformed with a short FFT of
``nfft / D`` points. The result is the complex baseband correlation ``z_j[m]``
at lag ``m * D`` samples, exactly the analytic correlation decimated by ``D``
(the band fits in ``nfft / D`` bins), referred to the stream's time origin.
Its magnitude is the correlation envelope, free of the carrier: the raw 48 kHz
correlation peak would wander by up to a carrier cycle.

Lag convention: a chirp whose first sample is at recording sample ``n``
gives the envelope peak at lag ``n`` (correlation ``y[n] = sum_m x[n+m] c[m]``),
so lag / fs_hz is directly the arrival time of the chirp start.

Sub-sample timing (:meth:`MatchedFilterBank.refine`): a parabola through the
envelope magnitude at the peak sample and its two neighbours, with the bias of
the parabola removed by a per-speaker lookup table computed from the chirp's
own (band-limited, noise-free) autocorrelation envelope: the table maps the
parabola vertex to the true offset. Measured at 48 kHz (D = 4, 12 kHz baseband):
the uncorrected parabola is biased by up to 0.11 us (4-speaker bank) / 0.05 us
(6-speaker bank); corrected, below 0.001 us (``tests/test_frontend.py`` checks
< 1 us on integer and fractional delays).

Multi-path fit (:meth:`MatchedFilterBank.fit_paths`): the first path and its
strongest later neighbours are fitted jointly to the complex correlation with
the exact complex template, removing the bias a nearby reflection's main lobe
or side lobes put on the first path; :meth:`MatchedFilterBank.cancel_cross_talk`
removes the neighbouring speakers' fitted paths through the exact cross-templates.
:meth:`MatchedFilterBank.fit_paths_many` and :meth:`MatchedFilterBank.cancel_cross_talk_many`
do the same for several speakers in one call, :meth:`MatchedFilterBank.fit_first_paths`
the whole sub-sample timing of a round (fits, cancellation, fits again): these
problems are small (a few paths, ~100 lags), so their loops are compiled
(:mod:`frontend.kernels`).
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from frontend import kernels
from frontend.config import FrontendConfig

#: level below the chirp spectrum's maximum that bounds its band (in-band pre-filter), dB
BAND_LEVEL_DB = -20.0

#: points per decimated sample of the fine template grid (the bias table's step is 1 / 100 sample)
_FINE = 100
_NEAR = 3 * _FINE // 2  # the bias table needs the template within 1.5 samples of its peak


def _pocketfft() -> tuple | None:
    """scipy.fft's own real and complex transforms (pocketfft), to be called without scipy.fft's dispatch.

    ``scipy.fft.rfft`` and ``ifft`` reach them through a backend dispatch and argument
    checks: with the two transforms of a round's segment that was ~5 % of batch detection
    (4 speakers). They are private API, so they are used only where they give the public
    functions' results bit for bit on a test signal (else None: the public functions).
    """
    try:
        from scipy.fft._pocketfft.pypocketfft import c2c, r2c
        x = np.cos(np.arange(64) * 0.7) + 0.1 * np.arange(64)
        z = np.stack([np.exp(0.3j * np.arange(32)), np.arange(32) + 2j])
        same = np.array_equal(r2c(x, (0,), True, 0, None, 1), scipy.fft.rfft(x, 64, workers=1)) \
            and np.array_equal(c2c(z.copy(), (1,), False, 2, None, 1), scipy.fft.ifft(z, axis=-1, workers=1))
    except Exception:  # noqa: BLE001 (any failure of a private API: the public one)
        return None
    return (r2c, c2c) if same else None


_POCKETFFT = _pocketfft()

#: banks built lately, by their inputs, most recent last (:meth:`MatchedFilterBank.shared`)
_SHARED: dict[tuple, MatchedFilterBank] = {}
_SHARED_MAX = 4


class MatchedFilterBank:
    """Overlap-save complex-baseband correlation of one signal with several chirps.

    Parameters
    ----------
    chirps : list of ndarray, each (M_j,) float
        Waveforms (chirp start at sample 0), at ``fs_hz``.
    fs_hz : float
        Sample rate, Hz.
    nfft : int
        FFT segment length, samples (a fast length; >= 2 * longest chirp).
    oversample : float
        Decimated rate / widest chirp band; the decimation ``D`` is the largest
        power of two with ``fs_hz / D >= oversample * band``.
    """

    def __init__(self, chirps: list[np.ndarray], fs_hz: float, nfft: int = FrontendConfig.nfft,
                 oversample: float = FrontendConfig.oversample,
                 crosstalk_power: float = 1.0):
        self.fs_hz = float(fs_hz)
        self.n_chirp = max(len(c) for c in chirps)
        if nfft < 2 * self.n_chirp:
            nfft = scipy.fft.next_fast_len(2 * self.n_chirp, real=True)
        spectra = [scipy.fft.rfft(c, nfft) for c in chirps]
        power = np.abs(np.array(spectra)) ** 2
        # share of each bin's chirp power that belongs to speaker j: weighting the matched filter by it
        # suppresses the band edges where neighbouring chirps overlap (cross-talk) at little SNR cost
        share = power / np.maximum(power.sum(axis=0), 1e-300)
        bands = [_band_bins(s) for s in spectra]
        widest = max(hi - lo for lo, hi in bands)
        d = 1
        while nfft % (2 * d) == 0 and nfft / (2 * d) >= oversample * widest and 2 * d <= 64:
            d *= 2
        self.nfft, self.decim = nfft, d
        self.n_dec = nfft // d
        # valid lags per segment (no circular wrap), a multiple of D so segments tile the decimated grid
        self.hop = ((nfft - self.n_chirp + 1) // d) * d
        self.hop_dec = self.hop // d
        self.dt_s = d / self.fs_hz
        n_spk, width = len(chirps), max(hi - lo for lo, hi in bands)
        self._src = np.zeros((n_spk, width), dtype=np.int64)
        self._dst = np.zeros((n_spk, width), dtype=np.int64)
        self._h = np.zeros((n_spk, width), dtype=np.complex128)
        self._own = np.zeros((n_spk, width), dtype=np.complex128)  # the speaker's own chirp spectrum
        self.center_hz = np.zeros(n_spk)
        self._kc = np.zeros(n_spk, dtype=np.int64)
        self.band_hz = np.zeros((n_spk, 2))
        for j, ((lo, hi), spec) in enumerate(zip(bands, spectra)):
            kc = (lo + hi) // 2
            k = np.arange(lo, hi)
            self._src[j, :hi - lo] = k
            self._dst[j, :hi - lo] = j * self.n_dec + (k - kc) % self.n_dec
            # 2: analytic signal; 1/D: the short inverse FFT's 1/n_dec equals the full one's 1/nfft
            self._h[j, :hi - lo] = 2.0 * np.conj(spec[lo:hi]) * share[j, lo:hi] ** crosstalk_power / d
            self._own[j, :hi - lo] = spec[lo:hi]
            self._kc[j] = kc
            self.center_hz[j] = kc * self.fs_hz / nfft
            self.band_hz[j] = (lo * self.fs_hz / nfft, hi * self.fs_hz / nfft)
        # noise-free envelope of each speaker's own chirp at the lags n / _FINE, |n| <= 1.5 _FINE (the bias table)
        fine = [self.template(j, np.arange(-_NEAR, _NEAR + 1) / _FINE) for j in range(n_spk)]
        tables = [self._bias_table(f) for f in fine]
        self._table_v = np.array([v for v, _ in tables])  # (n_speakers, 101): parabola vertex -> true offset
        self._table_t = np.array([t for _, t in tables])
        self.peak = np.array([f[_NEAR] for f in fine])
        self.n_chirp_dec = -(-self.n_chirp // d)
        self.sidelobe = self._sidelobe_envelope()
        self.cross_talk = self._cross_talk(chirps)
        self._complex_tables(spectra)
        # half width of the main lobe (to the first minimum of the widest template), decimated samples
        self.main_lobe_dec = max(self._first_rise(j) for j in range(n_spk))

    @classmethod
    def shared(cls, chirps: list[np.ndarray], fs_hz: float, nfft: int = FrontendConfig.nfft,
               oversample: float = FrontendConfig.oversample, crosstalk_power: float = 1.0) -> MatchedFilterBank:
        """The bank of these inputs, built once per process (the last few kept).

        Its set-up (the template tables: ~6 ms for 4 speakers, ~9 ms for 6) is then paid once by a
        process that detects in several recordings of one chirp bank (benchmarks, comparisons,
        tests). A bank is not changed after it is built, so a shared one gives the same results.
        """
        key = (float(fs_hz), int(nfft), float(oversample), float(crosstalk_power),
               tuple((c.dtype.str, c.tobytes()) for c in map(np.asarray, chirps)))
        bank = _SHARED.pop(key, None) or cls(chirps, fs_hz, nfft, oversample, crosstalk_power)
        _SHARED[key] = bank
        while len(_SHARED) > _SHARED_MAX:
            del _SHARED[next(iter(_SHARED))]
        return bank

    @property
    def n_speakers(self) -> int:
        return self._h.shape[0]

    def baseband(self, segment: np.ndarray, start: int = 0) -> np.ndarray:
        """Complex baseband correlation of the first ``hop`` lags of one ``nfft``-sample segment.

        ``start`` is the segment's first sample in the stream (a multiple of D): the
        result is referred to the stream's time origin, so a chirp at stream lag
        ``tau`` gives ``a * T_j(m - tau / D)`` (:meth:`template_complex`) whatever the segmentation.

        Returns
        -------
        ndarray, (n_speakers, hop_dec) complex128
            ``z_j[m]`` at lags ``start + m * D``.
        """
        direct = _POCKETFFT is not None and segment.shape == (self.nfft,) and segment.dtype == np.float64
        if direct:
            spec = _POCKETFFT[0](segment, (0,), True, 0, None, 1)
        else:
            spec = scipy.fft.rfft(segment, self.nfft, workers=1)
        zd = kernels.band_to_baseband(spec, self._src, self._dst, self._h, self._kc, int(start), self.nfft, self.n_dec)
        if direct:  # (the inverse in place, as scipy.fft.ifft with overwrite_x)
            return _POCKETFFT[1](zd, (1,), False, 2, zd, 1)[:, :self.hop_dec]
        return scipy.fft.ifft(zd, axis=-1, overwrite_x=True, workers=1)[:, :self.hop_dec]

    def correlate(self, segment: np.ndarray) -> np.ndarray:
        """Envelope power ``|z_j[m]|^2`` of the first ``hop`` lags of one segment, (n_speakers, hop_dec)."""
        z = self.baseband(segment)
        return z.real ** 2 + z.imag ** 2

    def template_complex(self, j: int, lag_dec: np.ndarray) -> np.ndarray:
        """Complex baseband response of speaker ``j``'s filter to its own chirp at (fractional) decimated lags.

        Linear interpolation in a table 16 points per decimated sample (relative error < 1e-4);
        0 beyond the chirp length.
        """
        return self._interp(self._ctab[j], lag_dec)

    def _complex_tables(self, spectra: list[np.ndarray], up: int = 16, chunk: int = 8) -> None:
        """Tables of :meth:`template_complex` and the cross-templates: zero-padded inverse FFTs.

        Batched ``chunk`` rows per call (each row's transform is the same as alone, twice as fast).
        """
        n = self.nfft * up // self.decim  # lag step: 1 / up decimated sample
        half = self.n_chirp_dec + 2
        self._tab_step, self._tab_half = up, half
        n_spk = self.n_speakers
        self._ctab = np.zeros((n_spk, 2 * half * up + 1), dtype=np.complex128)
        # the cross-templates into each filter j stacked by source speaker (zero rows: nothing to cancel)
        self._xstack = np.zeros((n_spk, n_spk, self._ctab.shape[1]), dtype=np.complex128)
        self._has_x = np.zeros((n_spk, n_spk), dtype=np.bool_)  # [i, j]: i leaks into j
        # (chirp i, filter j); below -50 dB cross-talk nothing to cancel
        pairs = [(i, j) for j in range(n_spk) for i in range(n_spk) if i == j or not self.cross_talk[i, j] < 1e-5]
        for c0 in range(0, len(pairs), chunk):
            spec = np.zeros((len(pairs[c0:c0 + chunk]), n), dtype=np.complex128)
            for row, (i, j) in enumerate(pairs[c0:c0 + chunk]):
                used = self._h[j] != 0
                k = self._src[j][used] - self._kc[j]
                spec[row, k % n] = spectra[i][self._src[j][used]] * self._h[j][used] * self.decim
            t = np.fft.ifft(spec, axis=-1)
            t = np.concatenate([t[:, -half * up:], t[:, :half * up + 1]], axis=1) * n / self.nfft
            for row, (i, j) in enumerate(pairs[c0:c0 + chunk]):
                if i == j:
                    self._ctab[j] = t[row]
                else:
                    self._xstack[j, i] = t[row]
                    self._has_x[i, j] = True

    def template(self, j: int, lag_dec: np.ndarray) -> np.ndarray:
        """Noise-free envelope magnitude of speaker ``j``'s own chirp at (fractional) decimated lags."""
        used = self._h[j] != 0
        k = self._src[j][used]
        w = self._own[j][used] * self._h[j][used] * self.decim  # the filter's response to its own chirp
        lag = np.asarray(lag_dec, dtype=np.float64)
        return kernels.spectrum_envelope(lag.ravel() * self.decim, k - k[0], w, self.nfft).reshape(lag.shape)

    def _first_rise(self, j: int, chunk: int = 8) -> int:
        """First integer lag after which speaker ``j``'s template envelope rises (its first minimum), 0 if it
        does not within a chirp length: ``argmax(diff(template(j, 0 .. n_chirp_dec)) > 0)``, the template
        computed ``chunk`` lags at a time up to the rise only (the main lobe is a few lags; a direct sum per lag)."""
        f = np.zeros(0)
        for start in range(0, self.n_chirp_dec + 1, chunk):
            f = np.concatenate([f, self.template(j, np.arange(start, min(start + chunk, self.n_chirp_dec + 1)))])
            rise = np.diff(f) > 0
            if rise.any():
                return int(np.argmax(rise))
        return 0

    def _bias_table(self, fine: np.ndarray, n: int = 101) -> tuple[np.ndarray, np.ndarray]:
        """Parabola vertex -> true offset, from the template at the lags ``n / _FINE``, ``|n| <= _NEAR``."""
        true = np.linspace(-0.5, 0.5, n)
        a, b, c = (fine[np.rint((i - true) * _FINE).astype(np.int64) + _NEAR] for i in (-1, 0, 1))
        vertex = 0.5 * (a - c) / (a - 2 * b + c)
        return vertex, true

    def _sidelobe_envelope(self) -> np.ndarray:
        """(n_speakers, n_chirp_dec + 2): max-hold of the template power at |lag| (+-1 sample), / peak power."""
        n, d = self.n_chirp_dec + 2, self.decim
        # template at every full-rate lag (D per decimated sample), by one inverse FFT per speaker (batched)
        spec = np.zeros((self.n_speakers, self.nfft), dtype=np.complex128)
        for j in range(self.n_speakers):
            used = self._h[j] != 0
            spec[j, self._src[j][used] - self._src[j][0]] = self._own[j][used] * self._h[j][used] * self.decim
        t = (np.abs(np.fft.ifft(spec, axis=-1)) / self.peak[:, None]) ** 2
        # decimated lag i: the maximum over full-rate lags (i - 1) D .. (i + 1) D
        block = t[:, :n * d].reshape(self.n_speakers, n, d).max(axis=2)  # lags m D .. m D + D - 1
        out = np.ones((self.n_speakers, n))
        i = np.arange(2, n)
        out[:, 2:] = np.maximum(np.maximum(block[:, i - 1], block[:, i]), t[:, (i + 1) * d])
        return out

    def _cross_talk(self, chirps: list[np.ndarray]) -> np.ndarray:
        """(n, n) peak power of chirp i in speaker j's filter output over chirp i's own peak power."""
        n = self.n_speakers
        xt = np.eye(n)
        at = self.hop // 2
        for i, c in enumerate(chirps):
            seg = np.zeros(self.nfft)
            seg[at:at + len(c)] = c
            env = self.correlate(seg)
            for j in range(n):
                if j != i:
                    xt[i, j] = env[j].max() / env[i].max()
        return xt

    def fit_paths(self, j: int, z: np.ndarray, peaks: list[int], iterations: int = 2,
                  start: np.ndarray | None = None, leading_edge: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Delays and complex amplitudes of several paths, first path first.

        A reflection (or its side lobes) within a chirp length of the direct path
        biases the direct path's envelope peak. The complex baseband correlation
        near ``peaks`` (first path first, then its strongest neighbours) is
        modelled as ``sum_p a_p T_j(m - tau_p)``: the complex amplitudes by least
        squares, each delay by the bias-corrected parabola on the residual with
        the other paths removed; a few alternations. The first path falls back to
        its single-path estimate if the fit moves it by more than half a main lobe.

        Returns
        -------
        tau : ndarray, (P,)
            Delays, decimated samples (fractional indices into ``z``).
        amp : ndarray, (P,) complex
        """
        return self.fit_paths_many([j], z[None, :], [peaks], iterations, None if start is None else [start],
                                   leading_edge)[0]

    def fit_paths_many(self, js: list[int], z: np.ndarray, peaks: list[list[int]], iterations: int = 2,
                       start: list[np.ndarray] | None = None,
                       leading_edge: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`fit_paths` of several speakers at once (one compiled call, :func:`frontend.kernels.fit_paths`).

        ``z`` is (S, L): row ``s`` is speaker ``js[s]``'s complex correlation; ``peaks[s]`` and
        ``start[s]`` as in :meth:`fit_paths`. Returns ``[(tau, amp), ...]``, one per row.
        """
        n_rows = len(peaks)
        n_paths = np.array([len(p) for p in peaks], dtype=np.int64)
        width = int(n_paths.max())
        pk = np.array([list(p) + [p[0]] * (width - len(p)) for p in peaks], dtype=np.int64)
        st = np.zeros((n_rows, width))
        n_start = np.zeros(n_rows, dtype=np.int64)
        for s, t in enumerate(start or ()):
            n_start[s] = n = min(len(t), width)
            st[s, :n] = t[:n]
        tau, amp = kernels.fit_paths(np.asarray(js, dtype=np.int64), np.asarray(z, np.complex128), pk, n_paths, st,
                                     n_start, iterations, leading_edge, self._ctab, self._tab_half, self._tab_step,
                                     self.main_lobe_dec, self._table_v, self._table_t)
        return [(tau[s, :n], amp[s, :n]) for s, n in enumerate(n_paths)]

    def fit_first_paths(self, js: list[int], env: np.ndarray, z: np.ndarray, first: list[int], later: np.ndarray,
                        n_later: np.ndarray, max_paths: int, negligible: float, crosstalk_iterations: int, origin: int,
                        leading_edge: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sub-sample timing of one round's first paths (one compiled call, :func:`frontend.kernels.fit_first_paths`).

        Each first path is fitted jointly with those of its ``later`` peaks (strongest first, at
        most ``max_paths - 1``) whose side lobes reach it (above ``negligible`` times its power,
        a power ratio) (:meth:`fit_paths`); then, ``crosstalk_iterations`` times, where a
        neighbour is loud and near enough to bias a first path, the other speakers' fitted
        paths are removed from that speaker's correlation (:meth:`cancel_cross_talk`) and it is
        fitted again.

        Parameters
        ----------
        js : list of int
            Speakers with a first path (rows of ``env`` and ``z``).
        env, z : ndarray, (S, L)
            Envelope power and complex baseband correlation of every speaker.
        first : list of int
            First-path lags (indices into ``z``), one per speaker of ``js``.
        later : ndarray, (R, K) int64
            Each first path's later peaks (lags), strongest first: the first ``n_later[r]`` of row ``r``
            (as :class:`frontend.picking.Picks` holds them).
        n_later : ndarray, (R,) int64
        max_paths : int
            Paths in a joint fit, the first path included.
        negligible : float
            Power ratio below which a later path's side lobe (or a neighbour's leakage) at the
            first path is left out.
        crosstalk_iterations : int
            Rounds of cross-talk cancellation and refit (0: none).
        origin : int
            Decimated stream lag of ``z[:, 0]``.
        leading_edge : bool
            Final first-path delay from the rising half of its main lobe.

        Returns
        -------
        tau : ndarray, (R, P) float
            Delays (decimated samples, indices into ``z``), first path first: the first ``n_paths[r]``
            of row ``r`` (speaker ``js[r]``).
        amp : ndarray, (R, P) complex
            Their complex amplitudes.
        n_paths : ndarray, (R,) int64
        """
        return kernels.fit_first_paths(
            np.asarray(js, dtype=np.int64), env, z, np.asarray(first, dtype=np.int64), later, n_later,
            max(1, max_paths), negligible, self.sidelobe, crosstalk_iterations, self.cross_talk, self.n_chirp_dec,
            self._has_x, self._xstack, self._kc, int(origin), self.decim, self.nfft, leading_edge, self._ctab,
            self._tab_half, self._tab_step, self.main_lobe_dec, self._table_v, self._table_t)

    def split_first(self, j: int, z: np.ndarray, tau: np.ndarray, amp: np.ndarray, noise_power: float,
                    min_gain: float, min_power: float) -> float:
        """First path resolved from an unresolved pair: a reflection inside the direct path's main lobe.

        Around the first path (the other fitted paths removed), one path and two
        paths are fitted by least squares over a grid of delays (0.25 decimated
        sample, then 1/16 around the best). If two paths explain more than one by
        ``min_gain`` times the noise power and the earlier one is above
        ``min_power``, the earlier one's delay is returned; otherwise ``tau[0]``.
        """
        lobe = self.main_lobe_dec
        c = int(round(tau[0]))
        m = np.arange(max(0, c - 2 * lobe), min(len(z), c + 2 * lobe + 1))
        r = z[m]
        if len(tau) > 1 and len(amp) == len(tau):
            r = r - self._interp(self._ctab[j], m[:, None] - tau[None, 1:]) @ amp[1:]
        total = float(np.vdot(r, r).real)
        min_sep = 0.3 * lobe

        def best(grid1: np.ndarray, grid2: np.ndarray):
            b1 = self._interp(self._ctab[j], m[:, None] - grid1[None, :])
            b2 = self._interp(self._ctab[j], m[:, None] - grid2[None, :])
            g11 = np.sum(np.abs(b1) ** 2, axis=0)[:, None]
            g22 = np.sum(np.abs(b2) ** 2, axis=0)[None, :]
            g12 = b1.conj().T @ b2
            y1, y2 = (b1.conj().T @ r)[:, None], (b2.conj().T @ r)[None, :]
            det = (g11 * g22 - np.abs(g12) ** 2).real
            ok = (grid2[None, :] - grid1[:, None] >= min_sep) & (det > 1e-9 * g11 * g22)
            det = np.where(ok, det, 1.0)
            x1 = (g22 * y1 - g12 * y2) / det
            x2 = (g11 * y2 - g12.conj() * y1) / det
            explained = np.where(ok, (np.conj(y1) * x1 + np.conj(y2) * x2).real, -np.inf)
            a, b = np.unravel_index(int(np.argmax(explained)), explained.shape)
            return explained[a, b], grid1[a], grid2[b], x1[a, b]

        coarse = c + np.arange(-lobe, lobe + 0.01, 0.25)
        e2, t1, t2, _ = best(coarse, coarse + 0.0)
        fine = np.arange(-4, 5) / 16
        e2, t1, t2, x1 = best(t1 + fine, t2 + fine)
        b0 = self._interp(self._ctab[j], m[:, None] - (tau[0] + fine)[None, :])
        e1 = float(np.max(np.abs(b0.conj().T @ r) ** 2 / np.sum(np.abs(b0) ** 2, axis=0)))
        peak = abs(x1) ** 2 * abs(self._ctab[j, self._tab_half * self._tab_step]) ** 2
        if e2 - e1 > min_gain * noise_power and peak >= min_power and t1 < tau[0] - 0.25 and total > 0:
            return float(t1)
        return float(tau[0])

    def cancel_cross_talk(self, j: int, z: np.ndarray, paths: dict[int, tuple[np.ndarray, np.ndarray]],
                          origin: int = 0) -> np.ndarray:
        """``z`` (speaker ``j``'s baseband correlation) minus the other speakers' fitted paths leaking into it.

        ``paths[i] = (tau, amp)`` as from :meth:`fit_paths` on speaker i's output, same index origin;
        ``z[0]`` is at decimated stream lag ``origin``.
        A path of chirp i at stream lag tau with amplitude ``a`` in its own output appears
        in filter j as ``a * exp(2 pi i (kc_i - kc_j) tau D / nfft) * X_ij(m - tau)``.
        """
        return self.cancel_cross_talk_many([j], z[None, :], paths, origin)[0]

    def cancel_cross_talk_many(self, js: list[int], z: np.ndarray, paths: dict[int, tuple[np.ndarray, np.ndarray]],
                               origin: int = 0) -> np.ndarray:
        """:meth:`cancel_cross_talk` for several speakers at once: ``z`` (S, L), row ``s`` speaker ``js[s]``'s.

        One compiled call (:func:`frontend.kernels.cancel_cross_talk`); returns a new array.
        """
        src = np.fromiter(paths, dtype=np.int64, count=len(paths))
        n_paths = np.array([len(t) for t, _ in paths.values()], dtype=np.int64)
        width = int(n_paths.max()) if len(paths) else 0
        tau = np.zeros((len(paths), width))
        amp = np.zeros((len(paths), width), dtype=np.complex128)
        for g, (t, a) in enumerate(paths.values()):
            tau[g, :len(t)], amp[g, :len(t)] = t, a
        return kernels.cancel_cross_talk(np.asarray(js, dtype=np.int64), np.ascontiguousarray(z, np.complex128),
                                         src, tau, amp, n_paths, self._has_x, self._xstack, self._kc,
                                         int(origin), self.decim, self.nfft, self._tab_half, self._tab_step,
                                         np.zeros(len(js), dtype=np.int64),
                                         np.full(len(js), z.shape[1], dtype=np.int64))

    def _interp(self, tab: np.ndarray, lag_dec: np.ndarray) -> np.ndarray:
        """Linear interpolation in a template table at decimated lags (0 outside the table)."""
        lag = np.asarray(lag_dec, dtype=np.float64)
        return kernels.template_at(tab, lag.ravel(), self._tab_half, self._tab_step).reshape(lag.shape)

    def refine(self, j: int, env: np.ndarray, i: int) -> float:
        """Sub-sample offset (decimated samples, in [-0.5, 0.5]) of the peak at ``env[i]``.

        ``env`` is envelope power; the bias-corrected parabola works on its square root.
        """
        return float(kernels.parabola_offset(float(env[i - 1]), float(env[i]), float(env[i + 1]), self._table_v[j],
                                             self._table_t[j]))

def _band_bins(spec: np.ndarray) -> tuple[int, int]:
    """[lo, hi) bins where the chirp spectrum is within BAND_LEVEL_DB of its maximum."""
    power = np.abs(spec) ** 2
    inside = np.nonzero(power >= power.max() * 10 ** (BAND_LEVEL_DB / 10))[0]
    return int(inside[0]), int(inside[-1]) + 1
