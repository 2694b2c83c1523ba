"""Compiled kernels of the frontend's per-round work (numba, one thread).

The per-round problems -- a few paths fitted to ~100 lags of one speaker's
complex correlation, a few dozen peaks picked in a window -- are tiny: as
numpy code their cost was the per-call overhead of a few hundred numpy calls
per round, not the arithmetic. These kernels do the same arithmetic in plain
loops, compiled by numba on first use (cached on disk, see
:func:`_settle_cache_dir`). Pure maths: no state, no IO; the callers
(:mod:`frontend.matched`, :mod:`frontend.picking`) document the methods.

Conventions
-----------
* Lags are decimated samples (``D`` stream samples each); ``z`` is a complex
  baseband correlation, ``env`` its power ``|z|^2``.
* A template table ``tab`` (n_tab,) holds a filter's complex response at lags
  ``(i / step) - half``, ``i = 0 .. n_tab - 1``; it is 0 outside the table.
* A bias table ``(table_v, table_t)`` (101,) maps the parabola vertex
  (decimated samples) to the true sub-sample offset.
"""

from __future__ import annotations

import os
import tempfile

import numba
import numpy as np


def _settle_cache_dir() -> None:
    """Point numba's on-disk cache at a writable place when the package directory is not writable.

    numba caches next to the module (``frontend/__pycache__``) and falls back to a
    user cache dir (``~/.cache/numba``; ``$NUMBA_CACHE_DIR`` overrides both). Where
    neither is writable (a read-only install without a writable home) numba fails on
    import; a private folder in the temporary directory is used instead (this user's
    own, not writable by others: cached code is executed).
    """
    if numba.config.CACHE_DIR:
        return
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    user = os.path.join(os.path.expanduser("~"), ".cache")
    for d in (here, user):
        if os.access(d if os.path.isdir(d) else os.path.dirname(d), os.W_OK):
            return
    if not hasattr(os, "getuid"):  # (Windows: the temporary directory is the user's own)
        numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), "fgslam-numba")
        return
    path = os.path.join(tempfile.gettempdir(), f"fgslam-numba-{os.getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
        private = st.st_uid == os.getuid() and os.path.isdir(path) and not os.path.islink(path) \
            and not st.st_mode & 0o022
    except OSError:
        private = False
    numba.config.CACHE_DIR = path if private else tempfile.mkdtemp(prefix="fgslam-numba-")


_settle_cache_dir()  # (read by numba when each kernel below is decorated)
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")  # (numpy semantics: inf/nan, no raise)


# ---------------------------------------------------------------------------------------------- helpers
@_jit
def _clip(i, hi):
    """``i`` limited to ``[0, hi]``."""
    return 0 if i < 0 else (hi if i > hi else i)


@_jit
def _power(x):
    return x.real ** 2 + x.imag ** 2


@_jit
def interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one ``x`` (same arithmetic; ``xp`` increasing); ends held outside ``xp``."""
    n = xp.shape[0]
    if x < xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1  # xp[lo] <= x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[lo] == x:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    y = slope * (x - xp[lo]) + fp[lo]
    if np.isnan(y):
        y = slope * (x - xp[lo + 1]) + fp[lo + 1]
    return y


@_jit
def parabola_offset(a2, b2, c2, table_v, table_t):
    """Bias-corrected sub-sample offset of a peak from the envelope powers at it and its neighbours.

    Parameters
    ----------
    a2, b2, c2 : float
        Envelope power at the peak's left neighbour, the peak, the right neighbour.
    table_v, table_t : ndarray, (n,)
        Bias table: parabola vertex -> true offset (vertex increasing).

    Returns
    -------
    float
        Offset in decimated samples, in ``[table_t[0], table_t[-1]]``; 0 where the
        parabola (on the magnitude, the square roots) does not open downwards.
    """
    a, b, c = np.sqrt(a2), np.sqrt(b2), np.sqrt(c2)
    den = a - 2 * b + c
    if den < 0:
        return interp(0.5 * (a - c) / den, table_v, table_t)
    return 0.0


@_jit
def _tab_fit(tab, dtab, j, k, f):
    """Linear interpolation at table position ``k + f`` (``0 <= f < 1``); 0 at or past the table's ends.

    ``dtab[j, k] = tab[j, k + 1] - tab[j, k]``.
    """
    if k <= -1 or k >= tab.shape[1] - 1:
        return 0j
    return tab[j, k] + f * dtab[j, k]


@_jit
def _tab_lag(tab, lag, half, step):
    """Template ``tab`` (n_tab,) at one fractional decimated lag (0 outside the table)."""
    x = (lag + half) * step
    if x < 0 or x >= tab.shape[0] - 1:
        return 0j
    i = np.int64(x)
    f = x - i
    return tab[i] * (1 - f) + tab[i + 1] * f


@_jit
def template_at(tab, lag, half, step):
    """Template table at fractional decimated lags.

    Parameters
    ----------
    tab : ndarray, (n_tab,) complex
        Values at lags ``i / step - half``.
    lag : ndarray, (N,) float
        Lags, decimated samples.
    half, step : int

    Returns
    -------
    ndarray, (N,) complex
        Linear interpolation; 0 outside the table.
    """
    out = np.empty(lag.shape[0], dtype=np.complex128)
    for i in range(lag.shape[0]):
        out[i] = _tab_lag(tab, lag[i], half, step)
    return out


@_jit
def residual_power(env, z, tab, tau, amp, lo, hi, half, step):
    """Envelope power with some paths of one speaker removed, over the lags ``[lo, hi)``.

    Parameters
    ----------
    env : ndarray, (L,) float
        Envelope power ``|z|^2``; returned unchanged outside ``[lo, hi)``.
    z : ndarray, (L,) complex
        Complex baseband correlation.
    tab : ndarray, (n_tab,) complex
        The speaker's template table.
    tau : ndarray, (P,) float
        Path delays, decimated samples (indices into ``z``).
    amp : ndarray, (P,) complex
        Path amplitudes.
    lo, hi : int
    half, step : int
        Template table layout.

    Returns
    -------
    ndarray, (L,) float
        ``|z[m] - sum_p amp_p T(m - tau_p)|^2`` on ``[lo, hi)``, ``env`` elsewhere.
    """
    res = env.copy()
    for m in range(lo, hi):
        model = 0j
        for p in range(tau.shape[0]):
            model += _tab_lag(tab, m - tau[p], half, step) * amp[p]
        res[m] = _power(z[m] - model)
    return res


@_jit
def _solve(a, b):
    """``a x = b`` for a small complex matrix, Gaussian elimination with partial pivoting (``a``, ``b`` destroyed).

    A zero pivot (all-zero system) gives 0 for the unknowns it leaves undetermined.
    """
    n = b.shape[0]
    for c in range(n):
        p, best = c, abs(a[c, c].real) + abs(a[c, c].imag)
        for r in range(c + 1, n):
            v = abs(a[r, c].real) + abs(a[r, c].imag)
            if v > best:
                p, best = r, v
        if p != c:
            for cc in range(n):
                a[c, cc], a[p, cc] = a[p, cc], a[c, cc]
            b[c], b[p] = b[p], b[c]
        if best == 0:
            continue
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for cc in range(c + 1, n):
                a[r, cc] -= f * a[c, cc]
            b[r] -= f * b[c]
    x = np.zeros(n, dtype=np.complex128)
    for c in range(n - 1, -1, -1):
        if a[c, c] == 0:
            continue
        s = b[c]
        for cc in range(c + 1, n):
            s -= a[c, cc] * x[cc]
        x[c] = s / a[c, c]
    return x


@_jit
def _select(a, k):
    """The ``k``-th smallest of ``a`` (quickselect, ``a`` reordered: ``a[:k] <= a[k] <= a[k + 1:]``)."""
    lo, hi = 0, a.shape[0] - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@_jit
def median(x):
    """Median of a non-empty 1-D float array (as ``np.median``: the mean of the middle two of an even count)."""
    a = x.copy()
    k = a.shape[0] // 2
    upper = _select(a, k)
    if a.shape[0] % 2:
        return upper
    return (a[:k].max() + upper) / 2


@_jit
def clip_count(x, level):
    """(number of samples with ``|x| >= level``, ``max |x|``) of a non-empty block of samples."""
    n, peak = 0, 0.0
    for v in x:
        a = abs(v)
        if a >= level:
            n += 1
        if a > peak or np.isnan(a):
            peak = a
    return n, peak


# ---------------------------------------------------------------------------------------------- filter bank
@_jit
def spectrum_envelope(lag, k, w, nfft):
    """Magnitude of a sparse spectrum's inverse transform at fractional lags (a direct sum).

    Parameters
    ----------
    lag : ndarray, (N,) float
        Lags, samples.
    k : ndarray, (K,) int64
        Bins of the spectrum's non-zero values.
    w : ndarray, (K,) complex
        The values.
    nfft : int
        Transform length.

    Returns
    -------
    ndarray, (N,) float
        ``|sum_k w_k exp(2 pi i lag k / nfft)| / nfft``.
    """
    out = np.empty(lag.shape[0])
    for n in range(lag.shape[0]):
        theta = 2 * np.pi * lag[n] / nfft
        step = complex(np.cos(theta), np.sin(theta))
        acc = 0j
        phase = 0j
        for q in range(k.shape[0]):
            # the phase advanced by one bin at a time, recomputed every 32 bins (rounding stays ~1e-15)
            if q % 32 == 0 or k[q] != k[q - 1] + 1:
                a = theta * k[q]
                phase = complex(np.cos(a), np.sin(a))
            else:
                phase *= step
            acc += phase * w[q]
        out[n] = abs(acc) / nfft
    return out


@_jit
def band_to_baseband(spec, src, dst, h, kc, start, nfft, n_dec):
    """Each speaker's in-band bins, filtered, shifted to 0 Hz and referred to the stream origin.

    Parameters
    ----------
    spec : ndarray, (nfft // 2 + 1,) complex
        Real FFT of one segment.
    src : ndarray, (S, W) int64
        Bins of speaker ``s``'s band (entries where ``h`` is 0 unused).
    dst : ndarray, (S, W) int64
        Their place in the short spectrum of ``n_dec`` points, ``(k - kc) mod n_dec`` (+ ``s * n_dec``).
    h : ndarray, (S, W) complex
        Matched-filter weights (0: padding).
    kc : ndarray, (S,) int64
        Centre bin of each band.
    start : int
        The segment's first sample in the stream.
    nfft, n_dec : int

    Returns
    -------
    ndarray, (S, n_dec) complex
        Short spectra; their inverse FFT is the complex baseband correlation, the phase
        ``exp(-2 pi i kc start / nfft)`` (the band shift of a segment starting at ``start``) applied.
    """
    n_spk = src.shape[0]
    zd = np.zeros(n_spk * n_dec, dtype=np.complex128)
    for s in range(n_spk):
        rot = np.exp(-2j * np.pi * (kc[s] * (start % nfft)) / nfft)
        for w in range(src.shape[1]):
            if h[s, w] != 0:
                zd[dst[s, w]] = spec[src[s, w]] * h[s, w] * rot
    return zd.reshape(n_spk, n_dec)


@_jit
def crosstalk_bound(env, leak, half_width):
    """Cross-talk power bound per speaker and lag: the other speakers' local envelope maximum times their leakage.

    Parameters
    ----------
    env : ndarray, (S, L) float
        Envelope power of every speaker's filter.
    leak : ndarray, (S, S) float
        ``leak[i, j]``: power ratio of chirp i's peak in filter j (with margin; 0 on the diagonal).
    half_width : int
        The local maximum is over lags ``m - half_width .. m + half_width`` (inside ``[0, L)``).

    Returns
    -------
    ndarray, (S, L) float
        ``max_i leak[i, j] * max_{|d| <= half_width} env[i, m + d]``.
    """
    n_spk, n = env.shape
    near = np.empty(n)
    bound = np.zeros((n_spk, n))
    queue = np.empty(n, dtype=np.int64)  # sliding-window maximum: indices of decreasing values
    for i in range(n_spk):
        head, tail, nxt = 0, 0, 0
        for m in range(n):
            while nxt < n and nxt <= m + half_width:
                while tail > head and env[i, queue[tail - 1]] <= env[i, nxt]:
                    tail -= 1
                queue[tail] = nxt
                tail += 1
                nxt += 1
            while queue[head] < m - half_width:
                head += 1
            near[m] = env[i, queue[head]]
        for j in range(n_spk):
            for m in range(n):
                v = leak[i, j] * near[m]
                if v > bound[j, m]:
                    bound[j, m] = v
    return bound


# ---------------------------------------------------------------------------------------------- path fits
@_jit
def _fit_row(z, j, tau, iterations, tab, dtab, half, step, lobe, table_v, table_t):
    """Alternating fit of one row's paths (``tau`` (P,), updated in place); returns the amplitudes (P,)."""
    n_lags = z.shape[0]
    n_p = tau.shape[0]
    centre = np.empty(n_p, dtype=np.int64)
    whole = np.empty(n_p, dtype=np.int64)
    frac = np.empty(n_p)
    amp = np.zeros(n_p, dtype=np.complex128)
    rp = np.empty(7)
    for _ in range(iterations):
        for p in range(n_p):
            centre[p] = np.int64(np.rint(tau[p]))
            # table position (m + half) * step - tau * step: one interpolation weight per path
            shift = tau[p] * -step
            w = np.floor(shift)
            whole[p] = np.int64(w)
            frac[p] = shift - w
        lo = max(centre.min() - lobe, 0)
        hi = min(centre.max() + lobe + 2, n_lags)
        n_fit = hi - lo
        # least-squares amplitudes over [lo, hi): Gram matrix (regularised by 1e-12 of its trace), B^H z
        basis = np.empty((n_p, n_fit), dtype=np.complex128)
        for p in range(n_p):
            k0 = lo * step + half * step + whole[p]
            for i in range(n_fit):
                basis[p, i] = _tab_fit(tab, dtab, j, k0 + i * step, frac[p])
        gram = np.empty((n_p, n_p), dtype=np.complex128)
        rhs = np.empty(n_p, dtype=np.complex128)
        for p in range(n_p):
            acc = 0j
            for i in range(n_fit):
                acc += basis[p, i].conjugate() * z[lo + i]
            rhs[p] = acc
            for q in range(p, n_p):  # Hermitian
                acc = 0j
                for i in range(n_fit):
                    acc += basis[p, i].conjugate() * basis[q, i]
                gram[p, q] = acc
                gram[q, p] = acc.conjugate()
        trace = 0.0
        for p in range(n_p):
            trace += gram[p, p].real
        for p in range(n_p):
            gram[p, p] += 1e-12 * trace
        amp = _solve(gram, rhs)
        # each path's delay: bias-corrected parabola on the residual (other paths removed) at its 7 points
        for p in range(n_p):
            for d in range(7):
                m = _clip(centre[p] + d - 3, n_lags - 1)
                k0 = m * step + half * step
                others = 0j
                for q in range(n_p):
                    if q != p:
                        others += _tab_fit(tab, dtab, j, k0 + whole[q], frac[q]) * amp[q]
                rp[d] = _power(z[m] - others)
            best = 1
            for d in range(2, 6):
                if rp[d] > rp[best]:
                    best = d
            m = _clip(centre[p] + best - 3, n_lags - 1)
            tau[p] = m + parabola_offset(rp[best - 1], rp[best], rp[best + 1], table_v[j], table_t[j])
    return amp


@_jit
def fit_paths(js, z, peaks, n_paths, start, n_start, iterations, tab, dtab, half, step, lobe, table_v, table_t):
    """Delays and complex amplitudes of a few paths per row, first path first (multi-path fit).

    Row ``s`` models ``z[s]`` near its peaks as ``sum_p a_p T_j(m - tau_p)``
    (``j = js[s]``): the single-path start is each peak's bias-corrected
    parabola; then ``iterations`` alternations of the least-squares amplitudes
    (over the lags within ``lobe`` of the paths) and each delay's parabola on the
    residual with the other paths removed. A row with one path keeps its parabola.

    Parameters
    ----------
    js : ndarray, (S,) int64
        Speaker of each row.
    z : ndarray, (S, L) complex
        Complex baseband correlation of each row's speaker.
    peaks : ndarray, (S, W) int64
        Peak lags, first path first (entries past ``n_paths[s]`` unused).
    n_paths : ndarray, (S,) int64
    start : ndarray, (S, W) float
        Start delays replacing the parabola, the first ``n_start[s]`` of row ``s``.
    n_start : ndarray, (S,) int64
    iterations : int
    tab, dtab : ndarray, (n_spk, n_tab) complex
        Template tables and their forward differences.
    half, step : int
        Template table layout.
    lobe : int
        Main-lobe half width, decimated samples.
    table_v, table_t : ndarray, (n_spk, n) float
        Bias tables per speaker.

    Returns
    -------
    tau : ndarray, (S, W) float
        Delays, decimated samples (fractional indices into ``z``).
    amp : ndarray, (S, W) complex
    single : ndarray, (S,) float
        The first path's single-path (parabola) delay.
    """
    n_rows, n_lags = z.shape
    width = peaks.shape[1]
    tau = np.zeros((n_rows, width))
    amp = np.zeros((n_rows, width), dtype=np.complex128)
    single = np.empty(n_rows)
    top = n_lags - 1
    for s in range(n_rows):
        j = js[s]
        n_p = n_paths[s]
        for p in range(n_p):
            q = peaks[s, p]
            tau[s, p] = q + parabola_offset(_power(z[s, _clip(q - 1, top)]), _power(z[s, _clip(q, top)]),
                                            _power(z[s, _clip(q + 1, top)]), table_v[j], table_t[j])
        single[s] = tau[s, 0]
        for p in range(n_start[s]):
            tau[s, p] = start[s, p]
        amp[s, 0] = z[s, peaks[s, 0]] / tab[j, half * step]
        if n_p > 1:
            amp[s, :n_p] = _fit_row(z[s], j, tau[s, :n_p], iterations, tab, dtab, half, step, lobe,
                                    table_v, table_t)
    return tau, amp, single


@_jit
def cancel_cross_talk(js, z, src, tau, amp, n_paths, has_x, xtab, xdiff, kc, origin, decim, nfft, half, step):
    """Complex correlations with the other speakers' paths leaking into them removed.

    A path of chirp ``i`` at lag ``tau`` (amplitude ``a`` in its own filter) appears in
    filter ``j`` as ``a exp(2 pi i (kc_i - kc_j) (origin + tau) D / nfft) X_ij(m - tau)``.

    Parameters
    ----------
    js : ndarray, (S,) int64
        Speaker of each row of ``z``.
    z : ndarray, (S, L) complex
    src : ndarray, (R,) int64
        Speaker of each fitted path set.
    tau, amp : ndarray, (R, W)
        Its path delays (decimated lags, indices into ``z``) and amplitudes; ``n_paths`` (R,) used.
    has_x : ndarray, (n_spk, n_spk) bool
        ``has_x[i, j]``: chirp i leaks into filter j (a cross-template exists).
    xtab, xdiff : ndarray, (n_spk, n_spk, n_tab) complex
        Cross-templates ``X_ij`` at ``[j, i]`` and their forward differences.
    kc : ndarray, (n_spk,) int64
        Centre bin of each filter.
    origin : int
        Decimated stream lag of ``z[:, 0]``.
    decim, nfft, half, step : int

    Returns
    -------
    ndarray, (S, L) complex
    """
    n_rows, width = z.shape
    n_tab = xtab.shape[2]
    leak = np.zeros((n_rows, width), dtype=np.complex128)  # summed first, then subtracted
    for r in range(n_rows):
        j = js[r]
        for g in range(src.shape[0]):
            i = src[g]
            if i == j or not has_x[i, j]:
                continue
            for p in range(n_paths[g]):
                t = tau[g, p]
                rot = np.exp(2j * np.pi * ((kc[i] - kc[j]) * ((origin + t) * decim % nfft)) / nfft)
                a = amp[g, p] * rot
                first = np.int64(t)
                shift = (first - t) * step
                w = np.floor(shift)
                f = shift - w
                k0 = np.int64(w)
                for d in range(2 * half + 1):
                    m = first + d - half
                    if m < 0 or m >= width:
                        continue
                    k = k0 + d * step
                    if k <= -1 or k >= n_tab - 1:
                        continue
                    leak[r, m] += a * (xtab[j, i, k] + f * xdiff[j, i, k])
    return z - leak


@_jit
def crosstalk_refit(env, src, first, cross_talk, reach, negligible):
    """Which first paths a neighbour's cross-talk could bias: worth cancelling it and fitting again.

    Parameters
    ----------
    env : ndarray, (S, L) float
        Envelope power of every speaker's filter.
    src : ndarray, (R,) int64
        Speakers with a fitted first path.
    first : ndarray, (R,) int64
        Their first-path lags (indices into ``env``).
    cross_talk : ndarray, (S, S) float
        Peak power of chirp i in filter j over its own, ``[i, j]``.
    reach : int
        Lags either side of a first path where a neighbour's envelope counts (a chirp length).
    negligible : float
        Power ratio below which a neighbour's leakage does not matter.

    Returns
    -------
    ndarray, (R,) bool
        Some other speaker's envelope maximum within ``reach`` times its cross-talk
        exceeds ``negligible`` times the first path's power.
    """
    n = src.shape[0]
    width = env.shape[1]
    out = np.zeros(n, dtype=np.bool_)
    for a in range(n):
        j, c = src[a], first[a]
        lo, hi = max(0, c - reach), min(c + reach + 1, width)
        for b in range(n):
            i = src[b]
            if i == j or hi <= lo:
                continue
            if env[i, lo:hi].max() * cross_talk[i, j] > negligible * env[j, c]:
                out[a] = True
    return out


# ---------------------------------------------------------------------------------------------- picking
@_jit
def local_maxima(env, lo, hi):
    """Indices ``i`` in ``[max(lo, 1), min(hi, len - 1))`` with ``env[i-1] <= env[i] > env[i+1]``, (K,) int64."""
    lo, hi = max(lo, 1), min(hi, env.shape[0] - 1)
    out = np.empty(max(hi - lo, 0), dtype=np.int64)
    n = 0
    for i in range(lo, hi):
        if env[i] >= env[i - 1] and env[i] > env[i + 1]:
            out[n] = i
            n += 1
    return out[:n]


@_jit
def _cfar(c, cfar, expect_lo, expect_hi, expect_cfar):
    return expect_cfar if expect_lo <= c and c < expect_hi else cfar


@_jit
def strongest_peak(env, bound, lo, hi, lookback, cfar, expect_lo, expect_hi, expect_cfar, rel_floor):
    """The peaks that clear the CFAR and cross-talk bounds, and the strongest of them in the window.

    Parameters
    ----------
    env, bound : ndarray, (L,) float
        Envelope power and cross-talk bound per lag.
    lo, hi : int
        Search window for the strongest peak; peaks are kept from ``lo - lookback``.
    cfar : float
        CFAR power bound; ``expect_cfar`` on ``[expect_lo, expect_hi)`` (track-before-detect).
    rel_floor : float
        Power ratio: an earlier peak counts when at least this times the strongest.

    Returns
    -------
    cand, power : ndarray, (K,)
        Kept peaks (lags) and their power.
    s : int
        Index in ``cand`` of the strongest inside ``[lo, hi)``, -1 if none.
    earlier : bool
        Some kept peak at most ``lookback`` before it is above ``rel_floor`` times it.
    """
    allc = local_maxima(env, lo - lookback, hi)
    cand = np.empty(allc.shape[0], dtype=np.int64)
    n = 0
    for c in allc:
        p = env[c]
        if p >= _cfar(c, cfar, expect_lo, expect_hi, expect_cfar) and p >= bound[c]:
            cand[n] = c
            n += 1
    cand = cand[:n]
    power = np.empty(n)
    s = -1
    for i in range(n):
        power[i] = env[cand[i]]
        if cand[i] >= lo and cand[i] < hi and (s < 0 or power[i] > power[s]):
            s = i
    earlier = False
    if s >= 0:
        floor = power[s] * rel_floor
        for i in range(s):
            if cand[i] >= cand[s] - lookback and power[i] >= floor:
                earlier = True
    return cand, power, s, earlier


@_jit
def later_peaks(cand, power, at, reach, n):
    """The ``n`` strongest peaks in ``(at, at + reach]``, strongest first (ties: earlier first), (<= n,) lags."""
    idx = np.empty(cand.shape[0], dtype=np.int64)
    k = 0
    for i in range(cand.shape[0]):
        if cand[i] > at and cand[i] <= at + reach:
            # insertion (stable) by decreasing power
            q = k
            while q > 0 and power[idx[q - 1]] < power[i]:
                idx[q] = idx[q - 1]
                q -= 1
            idx[q] = i
            k += 1
    k = min(k, n)
    out = np.empty(k, dtype=np.int64)
    for q in range(k):
        out[q] = cand[idx[q]]
    return out


@_jit
def _side_lobe_of_stronger(rc, rp, i, sidelobe, margin):
    """Is residual peak ``i`` within a side lobe (+ margin) of a stronger, later residual peak?"""
    top = sidelobe.shape[0] - 1
    for q in range(rc.shape[0]):
        if rc[q] > rc[i] and rp[q] > rp[i]:
            if rp[i] <= rp[q] * sidelobe[min(rc[q] - rc[i], top)] * margin:
                return True
    return False


@_jit
def first_after_clean(env, res, bound, peaks, sidelobe, lookback, cfar, expect_lo, expect_hi, expect_cfar,
                      rel_floor, clean_margin, sidelobe_margin):
    """The earliest residual peak before the strongest that passes as a direct path (CLEAN), or -1.

    Parameters
    ----------
    env, res, bound : ndarray, (L,) float
        Envelope power, residual envelope power (``peaks`` removed), cross-talk bound.
    peaks : ndarray, (P,) int64
        The removed paths' lags, strongest first.
    sidelobe : ndarray, (K,) float
        Side-lobe power envelope by |lag|, relative to the peak.
    lookback : int
    cfar, expect_lo, expect_hi, expect_cfar : as in :func:`strongest_peak`
    rel_floor : float
        Power bound (absolute): the strongest's power times the relative floor.
    clean_margin, sidelobe_margin : float
        Power ratios over the removed paths' raw side lobes / over a stronger residual peak's side lobes.

    Returns
    -------
    int
        Lag of the residual peak, -1 if none.
    """
    rc = local_maxima(res, peaks[0] - lookback, peaks[0] - 1)
    rp = np.empty(rc.shape[0])
    for i in range(rc.shape[0]):
        rp[i] = res[rc[i]]
    top = sidelobe.shape[0] - 1
    for i in range(rc.shape[0]):
        c = rc[i]
        lobe_bound = 0.0
        for p in range(peaks.shape[0]):
            v = env[peaks[p]] * sidelobe[min(abs(c - peaks[p]), top)]
            if p == 0 or v > lobe_bound:
                lobe_bound = v
        if not (rp[i] >= _cfar(c, cfar, expect_lo, expect_hi, expect_cfar) and rp[i] >= bound[c]
                and rp[i] >= rel_floor and env[c] >= lobe_bound * clean_margin):
            continue
        if not _side_lobe_of_stronger(rc, rp, i, sidelobe, sidelobe_margin):
            return c
    return -1


@_jit
def first_not_side_lobe(cand, power, s, lookback, rel_floor, sidelobe, sidelobe_margin):
    """Index in ``cand`` of the earliest kept peak before the strongest that is not a later peak's side lobe.

    Candidates: at most ``lookback`` before ``cand[s]``, power >= ``rel_floor``
    (absolute). A candidate is a side lobe when its power is at most a later,
    stronger peak's power times the side-lobe envelope at their distance times
    ``sidelobe_margin``. Returns ``s`` when every candidate is one.
    """
    top = sidelobe.shape[0] - 1
    for c in range(s):
        if not (cand[c] >= cand[s] - lookback and power[c] >= rel_floor):
            continue
        masked = False
        for q in range(c + 1, cand.shape[0]):
            if power[q] > power[c] and power[c] <= power[q] * sidelobe[min(cand[q] - cand[c], top)] * sidelobe_margin:
                masked = True
                break
        if not masked:
            return c
    return s
