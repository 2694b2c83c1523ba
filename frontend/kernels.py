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

import logging
import os
import tempfile

import numba
import numpy as np

log = logging.getLogger(__name__)


def _settle_cache_dir() -> None:
    """Point numba's on-disk cache at a writable place when its own places are not writable.

    numba caches next to the module (``frontend/__pycache__``), else in the user
    cache dir (``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``; ``$NUMBA_CACHE_DIR``
    overrides both). Where neither is writable (a read-only install without a
    writable home) a private folder in the temporary directory is used: this
    user's own, not writable by others (cached code is executed). Where that
    cannot be had either, :func:`jit` compiles without a cache.
    """
    if numba.config.CACHE_DIR:
        return
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    user = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "numba")
    if any(_writable(d) for d in (here, user)):
        return
    if not hasattr(os, "getuid"):  # (Windows: the temporary directory is the user's own)
        numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), "fgslam-numba")
        return
    path = os.path.join(tempfile.gettempdir(), f"fgslam-numba-{os.getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
        if st.st_uid == os.getuid() and os.path.isdir(path) and not os.path.islink(path) and not st.st_mode & 0o022:
            numba.config.CACHE_DIR = path
    except OSError:
        pass


def _writable(path: str) -> bool:
    """``path`` is, or could be created as, a writable folder (its nearest existing ancestor is writable)."""
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            return False
        path = parent
    return os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)


def jit(f):
    """``numba.njit`` with numpy semantics (inf/nan, no raise), cached on disk where a cache can be written."""
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(f)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available": compile every run instead
        if not _uncached:
            log.warning("numba cache unavailable (%s); the compiled kernels compile on every run", exc)
        _uncached.append(f.__name__)
        return numba.njit(nogil=True, error_model="numpy")(f)


_uncached: list[str] = []  # kernels compiled without a disk cache (warned once)


_settle_cache_dir()  # (read by numba when each kernel below is decorated)


# ---------------------------------------------------------------------------------------------- helpers
@jit
def _clip(i, hi):
    """``i`` limited to ``[0, hi]``."""
    return 0 if i < 0 else (hi if i > hi else i)


@jit
def _power(x):
    return x.real ** 2 + x.imag ** 2


@jit
def power(z):
    """``|z|^2`` of a complex array, (S, L) float (as ``z.real ** 2 + z.imag ** 2``, without its temporaries)."""
    out = np.empty(z.shape)
    for s in range(z.shape[0]):
        for m in range(z.shape[1]):
            out[s, m] = z[s, m].real ** 2 + z[s, m].imag ** 2
    return out


@jit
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


@jit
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


@jit
def _tab_fit(tab, j, k, f):
    """Linear interpolation in ``tab[j]`` at table position ``k + f`` (``0 <= f < 1``); 0 at or past its ends."""
    if k <= -1 or k >= tab.shape[1] - 1:
        return 0j
    return tab[j, k] + f * (tab[j, k + 1] - tab[j, k])


@jit
def _tab_lag(tab, lag, half, step):
    """Template ``tab`` (n_tab,) at one fractional decimated lag (0 outside the table)."""
    x = (lag + half) * step
    if x < 0 or x >= tab.shape[0] - 1:
        return 0j
    i = np.int64(x)
    f = x - i
    return tab[i] * (1 - f) + tab[i + 1] * f


@jit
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


@jit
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


@jit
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


@jit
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


@jit
def median(x):
    """Median of a non-empty 1-D float array (as ``np.median``: the mean of the middle two of an even count)."""
    a = x.copy()
    k = a.shape[0] // 2
    upper = _select(a, k)
    if a.shape[0] % 2:
        return upper
    return (a[:k].max() + upper) / 2


@jit
def clip_count(x, level, out):
    """(number of samples with ``|x| >= level``, ``max |x|``) of a non-empty block of samples, copied into ``out``.

    The copy is the same pass over the block (fresh from the decoder, the block is read from memory once).
    ``max |x|`` is NaN if some sample is NaN.
    """
    n, peak, nan = 0, 0.0, False
    for i in range(x.shape[0]):
        v = x[i]
        out[i] = v
        a = abs(v)
        n += a >= level
        peak = a if a > peak else peak  # (a select, no branch)
        nan |= a != a
    return n, np.nan if nan else peak


# ---------------------------------------------------------------------------------------------- filter bank
@jit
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


@jit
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


@jit
def crosstalk_bound(env, leak, half_width, lo, hi):
    """Cross-talk power bound per speaker and lag: the other speakers' local envelope maximum times their leakage.

    Parameters
    ----------
    env : ndarray, (S, L) float
        Envelope power of every speaker's filter.
    leak : ndarray, (S, S) float
        ``leak[i, j]``: power ratio of chirp i's peak in filter j (with margin; 0 on the diagonal).
    half_width : int
        The local maximum is over lags ``m - half_width .. m + half_width`` (inside ``[0, L)``).
    lo, hi : ndarray, (S,) int64
        Speaker ``j``'s bound is computed on the lags ``[lo[j], hi[j])`` only (0 elsewhere).

    Returns
    -------
    ndarray, (S, L) float
        ``max_i leak[i, j] * max_{|d| <= half_width} env[i, m + d]``.
    """
    n_spk, n = env.shape
    m0, m1 = max(lo.min(), 0), min(hi.max(), n)
    bound = np.zeros((n_spk, n))
    near = np.empty(n)
    w = 2 * half_width + 1
    for i in range(n_spk):
        e = env[i]
        # the sliding maximum, over chunks [c0, c1) of at most w lags: their windows share a core, so each
        # window's maximum is the core's, a running maximum before it and one after it (van Herk / Gil-Werman,
        # blocks aligned to the lags needed; branch-free: 1.6x faster than the monotone queue it replaced)
        for c0 in range(m0, m1, w):
            c1 = min(c0 + w, m1)
            core_lo, core_hi = max(c1 - 1 - half_width, 0), min(c0 + half_width + 1, n)
            core = e[core_lo]
            for q in range(core_lo + 1, core_hi):
                core = e[q] if e[q] > core else core
            acc = core  # before the core: lags m - half_width .. core_lo, m from c1 - 1 down
            for m in range(c1 - 1, c0 - 1, -1):
                q = m - half_width
                if q >= 0:
                    acc = e[q] if e[q] > acc else acc
                near[m] = acc
            acc = core  # after the core: lags core_hi .. m + half_width, m from c0 up
            for m in range(c0, c1):
                q = m + half_width
                if core_hi <= q < n:
                    acc = e[q] if e[q] > acc else acc
                near[m] = acc if acc > near[m] else near[m]
        for j in range(n_spk):
            if leak[i, j] == 0:
                continue  # (0 adds nothing)
            lij, b = leak[i, j], bound[j]
            for m in range(max(lo[j], 0), min(hi[j], n)):
                v = lij * near[m]
                b[m] = v if v > b[m] else b[m]
    return bound


# ---------------------------------------------------------------------------------------------- path fits
@jit
def _fit_row(z, j, tau, iterations, tab, half, step, lobe, table_v, table_t):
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
                basis[p, i] = _tab_fit(tab, j, k0 + i * step, frac[p])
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
                        others += _tab_fit(tab, j, k0 + whole[q], frac[q]) * amp[q]
                rp[d] = _power(z[m] - others)
            best = 1
            for d in range(2, 6):
                if rp[d] > rp[best]:
                    best = d
            m = _clip(centre[p] + best - 3, n_lags - 1)
            tau[p] = m + parabola_offset(rp[best - 1], rp[best], rp[best + 1], table_v[j], table_t[j])
    return amp


@jit
def fit_paths(js, z, peaks, n_paths, start, n_start, iterations, leading_edge, tab, half, step, lobe, table_v,
              table_t):
    """Delays and complex amplitudes of a few paths per row, first path first (multi-path fit).

    Row ``s`` models ``z[s]`` near its peaks as ``sum_p a_p T_j(m - tau_p)``
    (``j = js[s]``): the single-path start is each peak's bias-corrected
    parabola; then ``iterations`` alternations of the least-squares amplitudes
    (over the lags within ``lobe`` of the paths) and each delay's parabola on the
    residual with the other paths removed. A row with one path keeps its parabola.
    With ``leading_edge`` the first delay is then refitted to the rising half of its main lobe
    (:func:`leading_edge_delay`). The first path falls back to its single-path (parabola)
    delay if the fit moved it by more than half a main lobe.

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
    leading_edge : bool
    tab : ndarray, (n_spk, n_tab) complex
        Template tables.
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
    """
    n_rows = z.shape[0]
    width = peaks.shape[1]
    tau = np.zeros((n_rows, width))
    amp = np.zeros((n_rows, width), dtype=np.complex128)
    for s in range(n_rows):
        _fit_path_set(z[s], js[s], peaks[s, :n_paths[s]], start[s, :n_start[s]], iterations, leading_edge, tab,
                      half, step, lobe, table_v, table_t, tau[s], amp[s])
    return tau, amp


@jit
def _fit_path_set(z, j, peaks, start, iterations, leading_edge, tab, half, step, lobe, table_v, table_t, tau,
                  amp):
    """One row of :func:`fit_paths`, with its leading edge and fallback: ``tau``, ``amp`` (>= P,) set in place."""
    n_p = peaks.shape[0]
    single = _fit_one(z, j, peaks, start, iterations, tab, half, step, lobe, table_v, table_t, tau, amp)
    if leading_edge:
        tau[0] = leading_edge_delay(z, tab[j], tau[:n_p], amp[:n_p], lobe, half, step, 16)
    if abs(tau[0] - single) > lobe / 2:
        tau[0] = single


@jit
def _fit_one(z, j, peaks, start, iterations, tab, half, step, lobe, table_v, table_t, tau, amp):
    """One row of :func:`fit_paths` (``z`` (L,), ``peaks`` (P,)): ``tau``, ``amp`` (>= P,) set in place.

    Returns the first path's single-path (parabola) delay.
    """
    top = z.shape[0] - 1
    n_p = peaks.shape[0]
    for p in range(n_p):
        q = peaks[p]
        tau[p] = q + parabola_offset(_power(z[_clip(q - 1, top)]), _power(z[_clip(q, top)]),
                                     _power(z[_clip(q + 1, top)]), table_v[j], table_t[j])
    single = tau[0]
    for p in range(start.shape[0]):
        tau[p] = start[p]
    amp[0] = z[peaks[0]] / tab[j, half * step]
    if n_p > 1:
        amp[:n_p] = _fit_row(z, j, tau[:n_p], iterations, tab, half, step, lobe, table_v, table_t)
    return single


@jit
def cancel_cross_talk(js, z, src, tau, amp, n_paths, has_x, xtab, kc, origin, decim, nfft, half, step, lo, hi):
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
    xtab : ndarray, (n_spk, n_spk, n_tab) complex
        Cross-templates ``X_ij`` at ``[j, i]`` (linear interpolation, as :func:`_tab_fit`).
    kc : ndarray, (n_spk,) int64
        Centre bin of each filter.
    origin : int
        Decimated stream lag of ``z[:, 0]``.
    decim, nfft, half, step : int
    lo, hi : ndarray, (S,) int64
        Row ``s`` is cleaned on the lags ``[lo[s], hi[s])`` only (elsewhere returned as it is).

    Returns
    -------
    ndarray, (S, L) complex
    """
    out = z.copy()
    _cancel_into(out, js, src, tau, amp, n_paths, has_x, xtab, kc, origin, decim, nfft, half, step, lo, hi)
    return out


@jit
def _cancel_into(z, js, src, tau, amp, n_paths, has_x, xtab, kc, origin, decim, nfft, half, step, lo, hi):
    """:func:`cancel_cross_talk` in place (``z`` (S, L) changed on each row's lags ``[lo, hi)`` only)."""
    n_rows, width = z.shape
    n_tab = xtab.shape[2]
    leak = np.empty(width, dtype=np.complex128)  # one row's leakage, summed first, then subtracted
    for r in range(n_rows):
        j = js[r]
        m0, m1 = max(lo[r], 0), min(hi[r], width)  # (the lags a row's leakage is added on)
        if m1 <= m0:
            continue
        leak[m0:m1] = 0j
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
                xr = xtab[j, i]
                # lags first - half + d inside [lo, hi) and [0, width)
                for d in range(max(0, lo[r] - first + half, half - first),
                               min(2 * half + 1, hi[r] - first + half, width - first + half)):
                    k = k0 + d * step
                    if k <= -1 or k >= n_tab - 1:
                        continue
                    leak[first + d - half] += a * (xr[k] + f * (xr[k + 1] - xr[k]))
        for m in range(m0, m1):
            z[r, m] = z[r, m] - leak[m]


@jit
def leading_edge_delay(z, tab, tau, amp, lobe, half, step, grid):
    """First-path delay from a single-path fit to the rising half of its main lobe.

    A reflection too close to be resolved as its own peak still biases the peak
    towards it; the rising side of the main lobe, before the peak, is dominated by
    the direct path. The other fitted paths (``tau[1:]``, ``amp[1:]``) are removed
    first; candidate delays ``tau[0] + i / grid``, ``|i| <= grid``, each scored by the
    power its template explains on lags ``[c - lobe, c + max(1, lobe // 4)]``; a parabola
    through the best three.

    Parameters
    ----------
    z : ndarray, (L,) complex
    tab : ndarray, (n_tab,) complex
        The speaker's template table (``half``, ``step`` its layout).
    tau, amp : ndarray, (P,)
        Fitted paths, first path first.
    lobe, grid : int

    Returns
    -------
    float
        Delay, decimated samples.
    """
    c = np.int64(np.rint(tau[0]))
    lo, hi = max(0, c - lobe), min(z.shape[0], c + max(1, lobe // 4) + 1)
    r = z[lo:hi].copy()
    for i in range(hi - lo):
        for p in range(1, tau.shape[0]):
            r[i] -= _tab_lag(tab, lo + i - tau[p], half, step) * amp[p]
    n_c = 2 * grid + 1
    proj = np.empty(n_c)
    for q in range(n_c):
        cand = tau[0] + (q - grid) / grid
        y, g = 0j, 0.0
        for i in range(hi - lo):
            b = _tab_lag(tab, lo + i - cand, half, step)
            y += b.conjugate() * r[i]
            g += _power(b)
        proj[q] = _power(y) / max(g, 1e-300)
    best = 0
    for q in range(1, n_c):
        if proj[q] > proj[best]:
            best = q
    cand = tau[0] + (best - grid) / grid
    if 0 < best < n_c - 1:
        a, b, cc = proj[best - 1], proj[best], proj[best + 1]
        den = a - 2 * b + cc
        return cand + (0.5 * (a - cc) / den / grid if den < 0 else 0.0)
    return cand


@jit
def fit_first_paths(js, env, z, first, later, n_later, max_paths, negligible, sidelobe, xt_iterations, cross_talk,
                    reach, has_x, xtab, kc, origin, decim, nfft, leading_edge, tab, half, step, lobe,
                    table_v, table_t):
    """Sub-sample timing of a round's first paths: multi-path fit, cross-talk cancellation, fit again.

    Per row ``r`` (speaker ``js[r]``, first path at lag ``first[r]``): the paths fitted are the
    first path and those of its later peaks (``later[r, :n_later[r]]``, strongest first, at most
    ``max_paths - 1``) whose side lobes at the first path are above ``negligible`` times its power;
    :func:`fit_paths` on ``z[js[r]]``. Then ``xt_iterations`` times (with more than one row): the
    rows whose first path a neighbour could bias (:func:`crosstalk_refit`) have the other rows'
    fitted paths removed (:func:`cancel_cross_talk`) and are fitted again from their delays.

    Parameters
    ----------
    js : ndarray, (R,) int64
    env, z : ndarray, (S, L)
        Envelope power and complex correlation of every speaker (lag ``origin`` at index 0).
    first : ndarray, (R,) int64
    later : ndarray, (R, K) int64
    n_later : ndarray, (R,) int64
    max_paths : int
        Paths per fit (1: the first path alone).
    negligible : float
        Power ratio.
    sidelobe : ndarray, (S, K2) float
    xt_iterations : int
    cross_talk, reach : as in :func:`crosstalk_refit`
    has_x, xtab, kc, origin, decim, nfft : as in :func:`cancel_cross_talk`
    leading_edge : bool
    tab, half, step, lobe, table_v, table_t : as in :func:`fit_paths`

    Returns
    -------
    tau : ndarray, (R, max_paths) float
        Delays (decimated samples, indices into ``z``), first path first.
    amp : ndarray, (R, max_paths) complex
    n_paths : ndarray, (R,) int64
    """
    n_rows = js.shape[0]
    top = sidelobe.shape[1] - 1
    peaks = np.zeros((n_rows, max_paths), dtype=np.int64)
    n_paths = np.ones(n_rows, dtype=np.int64)
    for r in range(n_rows):
        j, c = js[r], first[r]
        peaks[r, 0] = c
        # only the later paths whose main lobe or side lobes reach the first path matter
        for q in later[r, :min(n_later[r], max_paths - 1)]:
            if env[j, q] * sidelobe[j, min(q - c, top)] > negligible * env[j, c]:
                peaks[r, n_paths[r]] = q
                n_paths[r] += 1
    tau = np.zeros((n_rows, max_paths))
    amp = np.zeros((n_rows, max_paths), dtype=np.complex128)
    for r in range(n_rows):
        _fit_path_set(z[js[r]], js[r], peaks[r, :n_paths[r]], tau[r, :0], 2, leading_edge, tab, half, step,
                      lobe, table_v, table_t, tau[r], amp[r])
    for _ in range(xt_iterations if n_rows > 1 else 0):
        # only where a neighbour is loud and near enough (within a chirp) to bias the first path
        loud = crosstalk_refit(env, js, np.rint(tau[:, 0]).astype(np.int64), cross_talk, reach, negligible)
        rows = np.nonzero(loud)[0]
        if rows.shape[0] == 0:
            continue
        zr = np.empty((rows.shape[0], z.shape[1]), dtype=np.complex128)
        lo, hi = np.empty(rows.shape[0], dtype=np.int64), np.empty(rows.shape[0], dtype=np.int64)
        for a in range(rows.shape[0]):
            zr[a] = z[js[rows[a]]]
            # the lags the fit below reads: its paths' main lobes, the delays moving by up to 3 lags an iteration
            pk = np.rint(tau[rows[a], :n_paths[rows[a]]])
            lo[a], hi[a] = np.int64(pk.min()) - lobe - 16, np.int64(pk.max()) + lobe + 17
        _cancel_into(zr, js[rows], js, tau, amp, n_paths, has_x, xtab, kc, origin, decim, nfft, half, step, lo, hi)
        cleaned = zr
        for a in range(rows.shape[0]):
            r = rows[a]
            n = n_paths[r]
            start = tau[r, :n].copy()
            tau[r] = 0.0
            amp[r] = 0j
            peaks = np.minimum(np.maximum(np.rint(start).astype(np.int64), 0), zr.shape[1] - 1)  # (L - 0.5 -> L)
            _fit_path_set(cleaned[a], js[r], peaks, start, 2, leading_edge, tab,
                          half, step, lobe, table_v, table_t, tau[r], amp[r])
    return tau, amp, n_paths


@jit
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
        j = src[a]
        c = min(max(first[a], 0), width - 1)  # (a first path at L - 0.5 rounds to L)
        lo, hi = max(0, c - reach), min(c + reach + 1, width)
        for b in range(n):
            i = src[b]
            if i == j or hi <= lo or cross_talk[i, j] == 0:  # (0 leakage: nothing to exceed)
                continue
            if env[i, lo:hi].max() * cross_talk[i, j] > negligible * env[j, c]:
                out[a] = True
                break
    return out


# ---------------------------------------------------------------------------------------------- picking
@jit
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


@jit
def _cfar(c, cfar, expect_lo, expect_hi, expect_cfar):
    return expect_cfar if expect_lo <= c and c < expect_hi else cfar


@jit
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


@jit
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


@jit
def _side_lobe_of_stronger(rc, rp, i, sidelobe, margin):
    """Is residual peak ``i`` within a side lobe (+ margin) of a stronger, later residual peak?"""
    top = sidelobe.shape[0] - 1
    for q in range(rc.shape[0]):
        if rc[q] > rc[i] and rp[q] > rp[i]:
            if rp[i] <= rp[q] * sidelobe[min(rc[q] - rc[i], top)] * margin:
                return True
    return False


@jit
def first_after_clean(env, res, bound, peaks, sidelobe, lookback, cfar, expect_lo, expect_hi, expect_cfar,
                      rel_floor, clean_margin, sidelobe_margin):
    """The earliest residual peak before the strongest that passes as a direct path (CLEAN), or -1.

    Parameters
    ----------
    env, res, bound : ndarray, (L,) float
        Envelope power, residual envelope power (``peaks`` removed; read only on the ``lookback`` lags
        before ``peaks[0]``), cross-talk bound.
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


@jit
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


@jit
def pick_first_paths(js, env, z, bound, lo_w, hi_w, median_in, level0, dyn, cfar_tracked, cfar_untracked, pred_s,
                     gate_s, origin, dt, track_hw, expect_f, n_pre, lookback, sidelobe, rel, sidelobe_margin, clean_paths,
                     clean_margin, max_later, tab, half, step, lobe, table_v, table_t):
    """First-path pick of several speakers in one round (:mod:`frontend.picking` documents the method).

    Per row ``a`` (speaker ``j = js[a]``): the noise floor (median envelope power over
    the ``n_pre`` lags before the window, or ``median_in[a]`` where that is not NaN;
    bounded by the dynamic range ``dyn`` below ``level0``, or below the window's maximum over
    all speakers if ``level0`` is 0); the kept peaks and the strongest in the window
    (:func:`strongest_peak`); with an earlier candidate, CLEAN (the strongest ``clean_paths``
    paths fitted, :func:`fit_paths`, and removed, :func:`first_after_clean`) or, without CLEAN
    or when it finds nothing, :func:`first_not_side_lobe`; then a tracked speaker's late gate.

    Parameters
    ----------
    js : ndarray, (R,) int64
        Speakers to pick.
    env, z, bound : ndarray, (S, L)
        Envelope power, complex correlation and cross-talk bound of every speaker.
    lo_w, hi_w : ndarray, (R,) int64
        Search windows, indices into ``env``.
    median_in : ndarray, (R,) float
        Noise-floor median to use instead of the lags before the window (NaN: those lags).
    level0, dyn : float
        Loudest recent pick's power (0: none) and the dynamic range (power ratio).
    cfar_tracked, cfar_untracked : float
        CFAR bound over the floor (power ratio) of a tracked / an untracked speaker; ``expect_f`` near a
        track's prediction.
    pred_s, gate_s : ndarray, (R,) float
        A tracked speaker's predicted arrival and late gate, s (``pred_s`` NaN: not tracked).
    origin : int
        Decimated stream lag of ``env[:, 0]``; ``dt`` its step, s; ``track_hw`` the expected region's
        half width, decimated samples.
    n_pre, lookback : int
    sidelobe : ndarray, (S, K) float
        Side-lobe power envelopes.
    rel, sidelobe_margin, clean_margin : float
        Power ratios (first path over the strongest; side-lobe and CLEAN margins).
    clean_paths, max_later : int
    tab, half, step, lobe, table_v, table_t :
        As in :func:`fit_paths`.

    Returns
    -------
    status : ndarray, (R,) int64
        1: a pick; 0: none (floor computed); -1: none, empty window (no floor).
    index : ndarray, (R,) int64
        Picked lag (index into ``env``).
    snr_db, rel_db, floor, median, level : ndarray, (R,) float
        Pick's SNR over the floor and power over the strongest peak, dB; the floor used, its median part
        and the level used.
    jump : ndarray, (R,) bool
        Pick earlier than the prediction by more than the gate.
    later : ndarray, (R, max_later) int64
        Kept later peaks (strongest first), the first ``n_later[a]`` of row ``a``.
    n_later : ndarray, (R,) int64
    """
    n, width = js.shape[0], env.shape[1]
    status = np.full(n, -1, dtype=np.int64)
    index = np.zeros(n, dtype=np.int64)
    snr_db, rel_db, floor_o = np.zeros(n), np.zeros(n), np.zeros(n)
    median_o, level_o = np.zeros(n), np.zeros(n)
    jump = np.zeros(n, dtype=np.bool_)
    later = np.zeros((n, max_later), dtype=np.int64)
    n_later = np.zeros(n, dtype=np.int64)
    reach = sidelobe.shape[1]
    for a in range(n):
        j = js[a]
        lo, hi = max(lo_w[a], 1), min(hi_w[a], width - 1)
        if hi <= lo:
            continue
        med = median(env[j, max(0, lo - n_pre):lo]) if np.isnan(median_in[a]) else median_in[a]
        level = level0 if level0 != 0 else env[:, lo:hi].max()
        floor = med if not level * dyn > med else level * dyn
        status[a], median_o[a], level_o[a] = 0, med, level
        if floor <= 0:
            continue
        tracked = not np.isnan(pred_s[a])
        cfar = floor * (cfar_tracked if tracked else cfar_untracked)
        e_lo, e_hi, e_cfar = 0, 0, cfar
        if tracked:
            p = pred_s[a] / dt - origin
            e_lo, e_hi, e_cfar = np.int64(np.floor(p - track_hw)), np.int64(np.ceil(p + track_hw)) + 1, floor * expect_f
        cand, power, s, earlier = strongest_peak(env[j], bound[j], lo, hi, lookback, cfar, e_lo, e_hi, e_cfar, rel)
        if s < 0:
            continue
        strongest = power[s]
        c, pw = -1, 0.0
        if earlier and clean_paths > 0:
            # CLEAN: remove the strongest paths, then look for an earlier one in what is left
            peaks = np.concatenate((cand[s:s + 1], later_peaks(cand, power, cand[s], reach, clean_paths - 1)))
            tau = np.zeros(peaks.shape[0])
            amp = np.zeros(peaks.shape[0], dtype=np.complex128)
            _fit_path_set(z[j], j, peaks, tau[:0], 2, False, tab, half, step, lobe, table_v, table_t, tau, amp)
            # (only where first_after_clean reads it: the lookback before the strongest, peaks[0]; the later
            # peaks all follow it)
            res = residual_power(env[j], z[j], tab[j], tau, amp, max(0, peaks[0] - lookback - 2),
                                 min(width, peaks[0] + 2), half, step)
            c = first_after_clean(env[j], res, bound[j], peaks, sidelobe[j], lookback, cfar, e_lo, e_hi, e_cfar,
                                  strongest * rel, clean_margin, sidelobe_margin)
            if c >= 0:
                pw = res[c]
            else:
                earlier = False
        if c < 0:
            first = s
            if earlier:
                first = first_not_side_lobe(cand, power, s, lookback, strongest * rel, sidelobe[j], sidelobe_margin)
            c, pw = cand[first], power[first]
        if tracked:
            late = (c + origin) * dt - pred_s[a]
            if late > gate_s[a]:
                continue  # a reflection: the direct path was missed
            jump[a] = late < -gate_s[a]
        status[a], index[a], floor_o[a] = 1, c, floor
        snr_db[a], rel_db[a] = 10 * np.log10(pw / floor), 10 * np.log10(pw / strongest)
        # the later paths to fit with it: none within a quarter of the main lobe's half width after it,
        # rounded up (1-4 decimated samples: 1 for the 4-speaker 30 ms bank, 2 for the 6-speaker one), where an
        # envelope maximum is the first path itself, displaced by a stronger path's side lobes (CLEAN picks c
        # on the residual); fitted as a second path it made the pair ill-conditioned (noise-free, 30 ms chirps:
        # up to 10 us off with 4 speakers; with 6, 207 us when the quarter was rounded down to 1 sample)
        sep = (lobe + 3) // 4
        lp = later_peaks(cand, power, c + sep, reach - sep, max_later)
        n_later[a] = lp.shape[0]
        later[a, :lp.shape[0]] = lp
    return status, index, snr_db, rel_db, floor_o, median_o, level_o, jump, later, n_later
