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
do the same for all speakers of a round in one numpy pass: these problems are small
(a few paths, ~100 lags), so numpy's per-call cost, not the arithmetic, dominates.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

#: level below the chirp spectrum's maximum that bounds its band (in-band pre-filter), dB
BAND_LEVEL_DB = -20.0

#: points per decimated sample of the fine template grid (the bias table's step is 1 / 100 sample)
_FINE = 100
_NEAR = 3 * _FINE // 2  # the bias table needs the template within 1.5 samples of its peak
_STEP1 = np.arange(-1, 2)  # a peak and its two neighbours
_STEP3 = np.arange(-3, 4)  # the points around a path where its delay is re-estimated
_ARANGE = np.arange(1 << 16)  # (a slice of it is cheaper than np.arange)
_FAR = -(1 << 40)  # a lag whose template table position is below the table (reads the zero pad)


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

    def __init__(self, chirps: list[np.ndarray], fs_hz: float, nfft: int = 8192, oversample: float = 4.0,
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
        # pad entries point at a bin that is multiplied by 0, into a scratch column
        pad = self._h == 0
        self._src[pad] = 0
        self._dst[pad] = n_spk * self.n_dec
        # noise-free envelope of each speaker's own chirp at the lags n / _FINE, |n| <= 1.5 _FINE (the bias table)
        fine = [self.template(j, np.arange(-_NEAR, _NEAR + 1) / _FINE) for j in range(n_spk)]
        self._tables = [self._bias_table(f) for f in fine]
        self.peak = np.array([f[_NEAR] for f in fine])
        # all speakers' bias tables end to end, speaker s's vertices shifted by s * _table_shift (> their span)
        self._table_ends = np.array([[v[0], v[-1]] for v, _ in self._tables])
        self._table_shift = float(2 * np.abs(self._table_ends).max() + 1)
        self._table_all = (np.concatenate([v + s * self._table_shift for s, (v, _) in enumerate(self._tables)]),
                           np.concatenate([t for _, t in self._tables]))
        self.n_chirp_dec = -(-self.n_chirp // d)
        self.sidelobe = self._sidelobe_envelope()
        self.cross_talk = self._cross_talk(chirps)
        self._complex_tables(spectra)
        # half width of the main lobe (to the first minimum of the widest template), decimated samples
        whole = [self.template(j, np.arange(0, self.n_chirp_dec + 1)) for j in range(n_spk)]
        self.main_lobe_dec = int(max(np.argmax(np.diff(f) > 0) for f in whole))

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
        spec = scipy.fft.rfft(segment, self.nfft, workers=1)
        zd = np.zeros(self.n_speakers * self.n_dec + 1, dtype=np.complex128)
        zd[self._dst] = spec[self._src] * self._h
        z = scipy.fft.ifft(zd[:-1].reshape(self.n_speakers, self.n_dec), axis=-1, workers=1)[:, :self.hop_dec]
        if start:
            z *= np.exp(-2j * np.pi * (self._kc * (start % self.nfft)) / self.nfft)[:, None]
        return z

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

    def _complex_tables(self, spectra: list[np.ndarray], up: int = 16) -> None:
        """Tables of :meth:`template_complex`: one zero-padded inverse FFT per speaker."""
        n = self.nfft * up // self.decim  # lag step: 1 / up decimated sample
        half = self.n_chirp_dec + 2
        self._tab_step, self._tab_half = up, half
        self._ctab = np.zeros((self.n_speakers, 2 * half * up + 1), dtype=np.complex128)
        self._xtab: dict[tuple[int, int], np.ndarray] = {}
        for j in range(self.n_speakers):
            used = self._h[j] != 0
            k = self._src[j][used] - self._kc[j]
            for i in range(self.n_speakers):
                if i != j and self.cross_talk[i, j] < 1e-5:
                    continue  # below -50 dB: nothing to cancel
                spec = np.zeros(n, dtype=np.complex128)
                spec[k % n] = spectra[i][self._src[j][used]] * self._h[j][used] * self.decim
                t = np.fft.ifft(spec) * n / self.nfft
                t = np.concatenate([t[-half * up:], t[:half * up + 1]])
                if i == j:
                    self._ctab[j] = t
                else:
                    self._xtab[(i, j)] = t
        self._dtab = np.diff(self._ctab, axis=1, append=0.0)  # slopes for the linear interpolation
        # the cross-templates into each filter j stacked by source speaker (zero rows: nothing to cancel)
        self._xstack = np.zeros((self.n_speakers, self.n_speakers, self._ctab.shape[1]), dtype=np.complex128)
        for (i, j), t in self._xtab.items():
            self._xstack[j, i] = t
        self._xdiff = np.diff(self._xstack, axis=2, append=0.0)
        # flat copies for :meth:`_fit_rows`, each row as [0, table[:-1], 0]: positions -1 and n - 1 read 0
        pad = lambda t: np.pad(t[:, :-1], ((0, 0), (1, 1))).ravel()  # noqa: E731
        self._ctab_pad, self._dtab_pad = pad(self._ctab), pad(self._dtab)
        n_tab = self._xstack.shape[2]
        self._xstack_pad = pad(self._xstack.reshape(-1, n_tab))
        self._xdiff_pad = pad(self._xdiff.reshape(-1, n_tab))

    def template(self, j: int, lag_dec: np.ndarray) -> np.ndarray:
        """Noise-free envelope magnitude of speaker ``j``'s own chirp at (fractional) decimated lags."""
        used = self._h[j] != 0
        k = self._src[j][used]
        w = self._own[j][used] * self._h[j][used] * self.decim  # the filter's response to its own chirp
        angle = 2 * np.pi * np.outer(np.asarray(lag_dec, float) * self.decim, k - k[0]) / self.nfft
        phase = np.empty(angle.shape, dtype=np.complex128)  # exp(i angle) (cos and sin: numpy's cexp is slow)
        np.cos(angle, out=phase.real)
        np.sin(angle, out=phase.imag)
        return np.abs((phase * w).sum(axis=1)) / self.nfft  # (no BLAS: its threads cost more than this)

    def _bias_table(self, fine: np.ndarray, n: int = 101) -> tuple[np.ndarray, np.ndarray]:
        """Parabola vertex -> true offset, from the template at the lags ``n / _FINE``, ``|n| <= _NEAR``."""
        true = np.linspace(-0.5, 0.5, n)
        a, b, c = (fine[np.rint((i - true) * _FINE).astype(np.int64) + _NEAR] for i in (-1, 0, 1))
        vertex = 0.5 * (a - c) / (a - 2 * b + c)
        return vertex, true

    def _sidelobe_envelope(self) -> np.ndarray:
        """(n_speakers, n_chirp_dec + 2): max-hold of the template power at |lag| (+-1 sample), / peak power."""
        n = self.n_chirp_dec + 2
        out = np.ones((self.n_speakers, n))
        for j in range(self.n_speakers):
            # template at every full-rate lag (D per decimated sample), by one inverse FFT
            used = self._h[j] != 0
            spec = np.zeros(self.nfft, dtype=np.complex128)
            spec[self._src[j][used] - self._src[j][0]] = self._own[j][used] * self._h[j][used] * self.decim
            t = (np.abs(np.fft.ifft(spec)) / self.peak[j]) ** 2
            t = t[:(n + 1) * self.decim + 1]
            for i in range(2, n):
                out[j, i] = t[(i - 1) * self.decim:(i + 1) * self.decim + 1].max()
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
        """:meth:`fit_paths` of several speakers at once (one numpy pass for all: the per-call cost dominates).

        ``z`` is (S, L): row ``s`` is speaker ``js[s]``'s complex correlation; ``peaks[s]`` and
        ``start[s]`` as in :meth:`fit_paths`. Returns ``[(tau, amp), ...]``, one per row.
        """
        js = np.asarray(js, dtype=np.int64)
        n_rows, n_lags = z.shape
        n_paths = np.array([len(p) for p in peaks])
        width = int(n_paths.max())
        valid = np.arange(width)[None, :] < n_paths[:, None]  # (S, Pmax): padded paths are not fitted
        pk = np.array([list(p) + [p[0]] * (width - len(p)) for p in peaks], dtype=np.int64)
        # single-path start: envelope power only at each peak and its two neighbours (all the parabola needs)
        zp = z[np.arange(n_rows)[:, None, None], _clip_index(pk[:, :, None] + _STEP1, n_lags - 1)]
        rows = (zp.real ** 2 + zp.imag ** 2).reshape(n_rows * width, 3)
        tau = self._refine_rows(np.repeat(js, width), rows, np.ones(n_rows * width, dtype=np.int64))
        tau = tau.reshape(n_rows, width) + pk
        single = tau[:, 0].copy()
        if start is not None:
            for s, st in enumerate(start):
                tau[s, :len(st)] = st
        centre_gain = self._ctab[js, self._tab_half * self._tab_step]
        amp = np.zeros((n_rows, width), dtype=np.complex128)
        amp[:, 0] = z[np.arange(n_rows), pk[:, 0]] / centre_gain
        fit = np.nonzero(n_paths > 1)[0]  # a single path keeps its parabola estimate
        if len(fit):
            t, a = self._fit_rows(js[fit], z[fit], tau[fit], valid[fit], iterations)
            tau[fit], amp[fit] = t, a
        out = []
        for s in range(n_rows):
            ts, am = tau[s, :n_paths[s]].copy(), amp[s, :n_paths[s]].copy()
            if leading_edge:
                ts[0] = self._leading_edge(int(js[s]), z[s], ts, am)
            if abs(ts[0] - single[s]) > self.main_lobe_dec / 2:
                ts[0] = single[s]
            out.append((ts, am))
        return out

    def _fit_rows(self, js: np.ndarray, z: np.ndarray, tau: np.ndarray, valid: np.ndarray,
                  iterations: int) -> tuple[np.ndarray, np.ndarray]:
        """The alternation of :meth:`fit_paths_many` for rows with two paths or more (padded paths: ``~valid``).

        Written for few numpy calls (their overhead, not the arithmetic, is the cost): a padded path
        stands on the row's first path with its template columns zeroed; the tables are read
        through zero-padded copies, so no masks for points beyond a template.
        """
        n_rows, n_lags = z.shape
        width = tau.shape[1]
        lobe, step = self.main_lobe_dec, self._tab_step
        padded = not valid.all()
        keep = valid[:, None, :] if padded else None  # zeroes a padded path's template columns
        tau = np.where(valid, tau, tau[:, :1]) if padded else tau
        n_tab = self._ctab.shape[1]
        tab_row = (js * (n_tab + 1) + 1)[:, None, None]  # into the zero-padded flat tables
        row_js = np.repeat(js, width)
        r_col = np.arange(n_rows)[:, None]
        flat_best = np.arange(n_rows * width) * len(_STEP3)
        diag = np.arange(width)
        for _ in range(iterations):
            centre = np.rint(tau).astype(np.int64)
            lo_i = np.maximum(centre.min(axis=1) - lobe, 0)
            hi_i = np.minimum(centre.max(axis=1) + lobe + 2, n_lags)
            n_fit = int((hi_i - lo_i).max())
            idx = lo_i[:, None] + _ARANGE[:n_fit]  # (S, N)
            local = _clip_index(centre[:, :, None] + _STEP3, n_lags - 1)  # (S, P, 7)
            # a row's points past its own span (rows' spans differ) read the zero pad: out of its fit
            points = np.concatenate([np.where(idx < hi_i[:, None], idx, _FAR), local.reshape(n_rows, -1)], axis=1)
            np.minimum(idx, n_lags - 1, out=idx)
            # template of each row's speaker at every point, for every path: (S, N + 7P, P)
            # table position (points + half) * step - tau * step: the points are integers and the step an
            # integer, so the fractional part (the interpolation weight) is the same for every point of a path
            shift = tau * -step
            whole = np.floor(shift)
            f = (shift - whole)[:, None, :]
            k = (points * step + self._tab_half * step)[:, :, None] + whole.astype(np.int64)[:, None, :]
            np.maximum(k, -1, out=k)  # -1 and n_tab - 1: the zero pads (0 beyond the template)
            np.minimum(k, n_tab - 1, out=k)
            k += tab_row
            basis = self._ctab_pad[k] + f * self._dtab_pad[k]  # linear interpolation (:meth:`_interp`)
            if padded:
                basis *= keep
            fit_basis = basis[:, :n_fit]
            fit_h = fit_basis.conj().transpose(0, 2, 1)
            gram = fit_h @ fit_basis
            trace = np.diagonal(gram, axis1=1, axis2=2).real.sum(axis=1)
            gram[:, diag, diag] += (1e-12 * trace)[:, None]
            amp = np.linalg.solve(gram, fit_h @ z[r_col, idx][:, :, None])[:, :, 0]
            # residual at each path's 7 local points with the other paths removed
            loc = basis[:, n_fit:].reshape(n_rows, width, len(_STEP3), width)
            own = np.diagonal(loc, axis1=1, axis2=3).transpose(0, 2, 1)  # (S, P, 7): path p at its own points
            others = (loc @ amp[:, None, :, None])[..., 0] - own * amp[:, :, None]
            r = z[r_col[:, :, None], local] - others
            rp = (r.real ** 2 + r.imag ** 2).reshape(n_rows * width, len(_STEP3))
            best = np.argmax(rp[:, 1:-1], axis=1) + 1
            tau = local.ravel()[flat_best + best] + self._refine_rows(row_js, rp, best)
            tau = tau.reshape(n_rows, width)
            if padded:
                tau = np.where(valid, tau, tau[:, :1])
        return tau, amp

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

    def _leading_edge(self, j: int, z: np.ndarray, tau: np.ndarray, amp: np.ndarray, grid: int = 16) -> float:
        """First-path delay from a single-path fit to the rising half of its main lobe.

        A reflection too close to be resolved as its own peak still biases the
        peak towards it; the rising side of the main lobe, before the peak, is
        dominated by the direct path. The other fitted paths are removed first.
        """
        lobe = self.main_lobe_dec
        c = int(round(tau[0]))
        m = np.arange(max(0, c - lobe), min(len(z), c + max(1, lobe // 4) + 1))
        r = z[m]
        if len(tau) > 1 and len(amp) == len(tau):
            r = r - self._interp(self._ctab[j], m[:, None] - tau[None, 1:]) @ amp[1:]
        cand = tau[0] + np.arange(-grid, grid + 1) / grid
        basis = self._interp(self._ctab[j], m[:, None] - cand[None, :])  # (len(m), 2 grid + 1)
        proj = np.abs(basis.conj().T @ r) ** 2 / np.maximum(np.sum(np.abs(basis) ** 2, axis=0), 1e-300)
        i = int(np.argmax(proj))
        if 0 < i < len(cand) - 1:
            a, b, cc = proj[i - 1:i + 2]
            den = a - 2 * b + cc
            return float(cand[i] + (0.5 * (a - cc) / den / grid if den < 0 else 0.0))
        return float(cand[i])

    def refine_many(self, j: int, env: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """:meth:`refine` at several peaks ``idx`` of ``env``."""
        rows = env[np.clip(idx[:, None] + np.arange(-1, 2)[None, :], 0, len(env) - 1)]
        return self._refine_rows(j, rows, np.ones(len(idx), dtype=np.int64))

    def _refine_rows(self, j: int | np.ndarray, rows: np.ndarray, at: np.ndarray) -> np.ndarray:
        """Bias-corrected parabola through ``rows[r, at[r] - 1 : at[r] + 2]`` (envelope power), per row.

        ``j``: the speaker, or one per row.
        """
        flat = (np.arange(len(at)) * rows.shape[1] + at)[:, None] + _STEP1[None, :]
        a, b, c = np.sqrt(rows.ravel()[flat]).T
        den = a - 2 * b + c
        ok = den < 0
        vertex = np.where(ok, 0.5 * (a - c) / np.where(ok, den, -1.0), 0.0)
        if np.ndim(j) == 0:
            table_v, table_t = self._tables[j]
            return np.where(ok, np.interp(vertex, table_v, table_t), 0.0)
        # all speakers' tables in one np.interp (speaker s's shifted by s * _table_shift), each vertex
        # clamped to its own table's ends first (np.interp's behaviour outside a table)
        lo, hi = self._table_ends[:, 0][j], self._table_ends[:, 1][j]
        shifted = np.minimum(np.maximum(vertex, lo), hi) + j * self._table_shift
        return np.where(ok, np.interp(shifted, self._table_all[0], self._table_all[1]), 0.0)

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
        """:meth:`cancel_cross_talk` for several speakers at once: ``z`` (S, L), row ``s`` speaker ``js[s]``'s."""
        out = np.array(z, dtype=np.complex128, order="C")  # a copy
        width = out.shape[1]
        pairs = [(r, i) for r, j in enumerate(js) for i in paths if i != j and (i, j) in self._xtab]
        if not pairs:
            return out
        # every leaking path into every row at once: its row, source, delay, amplitude, carrier rotation
        row = np.concatenate([np.full(len(paths[i][0]), r) for r, i in pairs])
        who = np.concatenate([np.full(len(paths[i][0]), i) for _, i in pairs])
        tau = np.concatenate([np.asarray(paths[i][0], dtype=float) for _, i in pairs])
        amp = np.concatenate([np.asarray(paths[i][1]) for _, i in pairs])
        tgt = np.asarray(js, dtype=np.int64)[row]
        rot = np.exp(2j * np.pi * ((self._kc[who] - self._kc[tgt]) * ((origin + tau) * self.decim % self.nfft))
                     / self.nfft)
        # template position of lag int(tau) + d (d = -half .. half): (d + half - frac(tau)) * step, so the
        # interpolation weight is one per path and the table index a per-path offset plus d * step
        start = tau.astype(np.int64)
        shift = (start - tau) * self._tab_step
        whole = np.floor(shift)
        f = (shift - whole)[:, None]
        n_tab = self._xstack.shape[2]
        span = np.arange(0, 2 * self._tab_half + 1) * self._tab_step
        k = span[None, :] + whole.astype(np.int64)[:, None]
        np.maximum(k, -1, out=k)  # -1 and n_tab - 1: the zero pads
        np.minimum(k, n_tab - 1, out=k)
        k += ((tgt * self.n_speakers + who) * (n_tab + 1) + 1)[:, None]
        d = self._xdiff_pad[k]
        d = (d.view(np.float64).reshape(*k.shape, 2) * f[:, :, None]).view(np.complex128)[..., 0]  # f * d, real f
        leak = (amp * rot)[:, None] * (self._xstack_pad[k] + d)
        # summed into the lags inside each row (real and imaginary parts: bincount is fast), then subtracted
        m = start[:, None] + np.arange(-self._tab_half, self._tab_half + 1)[None, :]
        inside = (m >= 0) & (m < width)
        at = (row[:, None] * width + m)[inside]
        leak = leak[inside]
        flat = out.ravel()
        flat.real -= np.bincount(at, leak.real, minlength=len(flat))
        flat.imag -= np.bincount(at, leak.imag, minlength=len(flat))
        return out

    def _interp(self, tab: np.ndarray, lag_dec: np.ndarray) -> np.ndarray:
        """Linear interpolation in a template table at decimated lags (0 outside the table)."""
        x = (np.asarray(lag_dec, float) + self._tab_half) * self._tab_step
        outside = (x < 0) | (x >= len(tab) - 1)
        i = _clip_index(x.astype(np.int64), len(tab) - 2)
        f = x - i
        out = tab[i] * (1 - f) + tab[i + 1] * f
        out[outside] = 0.0
        return out

    def refine(self, j: int, env: np.ndarray, i: int) -> float:
        """Sub-sample offset (decimated samples, in [-0.5, 0.5]) of the peak at ``env[i]``.

        ``env`` is envelope power; the bias-corrected parabola works on its square root.
        """
        a, b, c = np.sqrt(env[i - 1:i + 2])
        den = a - 2 * b + c
        if den >= 0:
            return 0.0
        vertex, true = self._tables[j]
        return float(np.interp(0.5 * (a - c) / den, vertex, true))


def _clip_index(i: np.ndarray, hi: int) -> np.ndarray:
    """``i`` limited to ``[0, hi]`` in place (np.clip's per-call overhead is ~10 us)."""
    np.maximum(i, 0, out=i)
    return np.minimum(i, hi, out=i)


def _band_bins(spec: np.ndarray) -> tuple[int, int]:
    """[lo, hi) bins where the chirp spectrum is within BAND_LEVEL_DB of its maximum."""
    power = np.abs(spec) ** 2
    inside = np.nonzero(power >= power.max() * 10 ** (BAND_LEVEL_DB / 10))[0]
    return int(inside[0]), int(inside[-1]) + 1
