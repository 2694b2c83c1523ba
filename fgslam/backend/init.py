"""Initialisation without ground truth: ring-intersection search, multilateration, frame alignment.

The graph needs a starting point near the solution. It is found from the data:

1. a first window of rounds gets a trajectory: dead-reckoned odometry (in the
   odometry frame), or, without odometry, per-round multilateration from the
   speakers with known positions (a stable clock's offset line found by
   consensus, the rounds before the first located one localised backwards);
2. each unknown speaker is found by a robust grid search over the rings the
   window's arrivals draw around that trajectory (the grid-map idea): at the
   true position the residual ``z - |x - s|`` is the emission offset, which is a
   line in the round number (``"stable"`` clock) or shared with a reference
   speaker (``"unknown"`` clock, a nested search done as one matrix product);
3. the window is solved as a graph in the odometry frame, then turned into
   the map frame by the rotation about z and translation that best map its
   known points (known speakers, start) onto their known positions -- this is
   how the unknown initial heading is handled, in 2D and 3D; the per-speaker
   range noise is fitted from the solved window's residuals;
4. later rounds are localised block by block (damped Gauss-Newton per round,
   predicted from the last estimate by odometry or constant velocity).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fgslam.backend.graph import Problem, State
from fgslam.backend.measurements import rotate, rotation
from fgslam.backend.optimize import levenberg_marquardt
from fgslam.config import check_ranges
from fgslam.errors import ConfigError, SolverError
from frontend.kernels import jit

log = logging.getLogger(__name__)


@dataclass
class InitConfig:
    """Section ``[init]``: how the starting point of the graph is found."""

    window_rounds: int = 150
    min_path_m: float = 2.0
    grid_step_m: float = 0.1
    search_margin_m: float = 3.0
    max_search_rounds: int = 100
    #: rounds after the window are located in blocks predicted from the round before, of this many rounds ...
    block_rounds: int = 20
    #: ... spanning at most this long: without odometry the prediction is constant velocity, and over longer
    #: spans it left a block metres off and the rest of the track with it (a 0.25 s period, 20 rounds)
    block_s: float = 2.0
    #: ... and without odometry at most this long: over 2 s a round of a 100 s recording (3 known speakers)
    #: took the other solution of its range differences, 1.7 m off, the constant-velocity prediction from it
    #: took the next blocks, and the track ran 100 m off; with 0.5 s every round stayed within 0.5 m
    cv_block_s: float = 0.5

    def __post_init__(self) -> None:
        if self.window_rounds < 10:
            raise ConfigError(f"[init] window_rounds = {self.window_rounds}, expected at least 10")
        check_ranges("init", self, positive=("grid_step_m", "search_margin_m", "min_path_m", "block_s", "cv_block_s"),
                     at_least=(("max_search_rounds", 10), ("block_rounds", 1)))


# ---------------------------------------------------------------------------- pure maths
def grid(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    """Cell centres of a regular grid covering the box [lo, hi], (G, d)."""
    axes = [np.arange(a, b + step / 2, step) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(lo))


def _distances(cells: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distances between every cell and every point, (G, n), via one matrix product."""
    sq = (cells ** 2).sum(1)[:, None] - 2.0 * cells @ p.T + (p ** 2).sum(1)[None, :]
    return np.sqrt(np.maximum(sq, 0.0))


def ring_search(p_m: np.ndarray, z_m: np.ndarray, basis: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                step_m: float, truncate_m: float | None = None) -> np.ndarray:
    """Grid cells ranked by how well the rings ``|p - s| = z - basis @ c`` meet in them.

    Parameters
    ----------
    p_m : ndarray, (n, d)
        Microphone positions at the arrivals, m.
    z_m : ndarray, (n,)
        Pseudo-ranges (range plus an unknown offset), m.
    basis : ndarray, (n, q)
        The offset's model, e.g. ones (constant) or [1, k] (offset and drift).
    lo, hi : ndarray, (d,)
        Search box, m.
    truncate_m : float, optional
        Robust scoring: the offset model is fitted per cell from the median
        residual, then twice by least squares on the residuals within
        ``4 * truncate_m`` and ``truncate_m`` of it, and the score is the sum of
        squared residuals truncated at ``truncate_m`` -- echoes (arrivals metres
        late) would otherwise drag the least-squares offset and the score.
        Default: plain least squares.

    Returns
    -------
    ndarray, (G, d)
        Cells, best first (residual of the offset model).
    """
    q, _ = np.linalg.qr(basis)
    cells = grid(lo, hi, step_m)
    score = np.empty(len(cells))
    chunk = max(1, int(4e6 // max(len(z_m), 1)))
    for a in range(0, len(cells), chunk):
        e = z_m[None, :] - _distances(cells[a:a + chunk], p_m)
        if truncate_m is None:
            score[a:a + chunk] = (e ** 2).sum(1) - ((e @ q) ** 2).sum(1)
            continue
        e = e.astype(np.float32)  # micrometre precision at room ranges, half the memory traffic
        fit = np.median(e, axis=1, keepdims=True)
        nq = q.shape[1]
        qq = (q[:, :, None] * q[:, None, :]).reshape(len(q), nq * nq).astype(np.float32)
        for h in (4 * truncate_m, truncate_m):
            w = (np.abs(e - fit) < h).astype(np.float32)
            # weighted least squares of the offset model per cell: (q^T W q) c = q^T W e, as matrix products
            a_mat = (w @ qq).reshape(-1, nq, nq).astype(float) + 1e-9 * np.eye(nq)
            c = np.linalg.solve(a_mat, ((w * e) @ q)[..., None])[..., 0]
            fit = (c @ q.T).astype(np.float32)
        score[a:a + chunk] = np.minimum((e - fit) ** 2, truncate_m ** 2).sum(1)
    return cells[np.argsort(score)]


def _robust_offset(basis: np.ndarray, e: np.ndarray, h: float) -> np.ndarray:
    """Offset-model coefficients (q,) fitted to ``e`` from its median, then on the points within ``4h``, ``h``."""
    fit = np.full(len(e), np.median(e))
    c = np.zeros(basis.shape[1])
    for width in (4 * h, h):
        w = np.abs(e - fit) < width
        if w.sum() < basis.shape[1]:
            break
        c = np.linalg.lstsq(basis[w], e[w], rcond=None)[0]
        fit = basis @ c
    return c


def refine_ring(p_m: np.ndarray, z_m: np.ndarray, basis: np.ndarray, s0: np.ndarray, huber_m: float,
                lo: np.ndarray, hi: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust Levenberg-Marquardt on ``z = |p - s| + basis @ c`` from ``s0``, s in [lo, hi]: (s (d,), c (q,), cost).

    Started from a grid cell that is already near the solution, so the kernel
    redescends (Cauchy with scale ``huber_m``, the name kept from the former
    Huber kernel): echoes metres late get no say.
    The cost is the sum of squared residuals truncated at ``huber_m``.
    """
    s = s0.astype(float).copy()
    c = _robust_offset(basis, z_m - np.linalg.norm(p_m - s, axis=1), huber_m)

    def cost(s: np.ndarray, c: np.ndarray) -> float:
        r = np.linalg.norm(p_m - s, axis=1) + basis @ c - z_m
        return float(np.sum(np.log1p((r / huber_m) ** 2)))

    lam = 1e-3
    f = cost(s, c)
    for _ in range(iterations):
        diff = s - p_m
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-6)
        r = dist + basis @ c - z_m
        w = 1.0 / (1.0 + (r / huber_m) ** 2)
        jac = np.hstack([diff / dist[:, None], basis])
        h = jac.T @ (w[:, None] * jac)
        g = -jac.T @ (w * r)
        # Levenberg-Marquardt: a weak speaker-offset direction (a speaker seen from one side) must not
        # let the step run off; a step is kept only when the Cauchy cost falls
        while True:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-9), g)
            s_new = np.clip(s + step[:len(s)], lo, hi)
            f_new = cost(s_new, c + step[len(s):])
            if f_new <= f or lam > 1e6:
                break
            lam *= 10
        if f_new > f:
            break
        s, c, f = s_new, c + step[len(s):], f_new
        lam = max(lam / 10, 1e-6)
        if np.abs(step).max() < 1e-7:
            break
    r = np.linalg.norm(p_m - s, axis=1) + basis @ c - z_m
    return s, c, float(np.sum(np.minimum(r ** 2, huber_m ** 2)))


def localize(p_off_m: np.ndarray, m_round: np.ndarray, z_m: np.ndarray, s_m: np.ndarray, x0_m: np.ndarray,
             b0_m: np.ndarray, sigma_x_m: np.ndarray, sigma_b_m: np.ndarray, huber_m: float,
             sigma_m: float, iterations: int = 15) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Damped robust Gauss-Newton for every round at once: position and offset given the speakers.

    Parameters
    ----------
    p_off_m : ndarray, (M, d)
        Sensor offset from the pose at each arrival (frame of the result), m.
    m_round : ndarray, (M,) int
        Round (0..n-1) of each arrival.
    z_m : ndarray, (M,)
        Pseudo-range minus the speaker's latency, m.
    s_m : ndarray, (M, d)
        Speaker position of each arrival, m.
    x0_m, b0_m : ndarray, (n, d), (n,)
        Predictions (and priors) of position and offset.
    sigma_x_m, sigma_b_m : ndarray, (n,)
        Prior sigmas of the predictions.
    huber_m, sigma_m : float
        Robust scale and measurement sigma of the pseudo-ranges, m.

    Returns
    -------
    x_m (n, d), b_m (n,), rms_m (n,) : robust RMS residual per round (inf without arrivals).
    """
    n, d = x0_m.shape
    x, b = x0_m.copy(), b0_m.copy()
    prior = np.zeros((n, d + 1, d + 1))
    idx = np.arange(d)
    prior[:, idx, idx] = 1.0 / sigma_x_m[:, None] ** 2
    prior[:, d, d] = 1.0 / sigma_b_m ** 2
    for it in range(iterations):
        diff = x[m_round] + p_off_m - s_m
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-6)
        r = dist + b[m_round] - z_m
        # annealed Huber scale: wide while the prediction may be far off, then down to huber_m
        scale = max(huber_m, 0.5 * 0.5 ** it)
        w = np.minimum(1.0, scale / np.maximum(np.abs(r), 1e-12)) / sigma_m ** 2
        jac = np.hstack([diff / dist[:, None], np.ones((len(r), 1))])
        h = prior.copy()
        g = np.zeros((n, d + 1))
        g[:, :d] = -(x - x0_m) / sigma_x_m[:, None] ** 2
        g[:, d] = -(b - b0_m) / sigma_b_m ** 2
        np.add.at(h, m_round, w[:, None, None] * jac[:, :, None] * jac[:, None, :])
        np.add.at(g, m_round, -(w * r)[:, None] * jac)
        step = np.linalg.solve(h, g[..., None])[..., 0]
        # trust region: at most 0.3 m per iteration, so a far prediction cannot jump to another basin
        norm = np.linalg.norm(step, axis=1)
        step *= np.minimum(1.0, 0.3 / np.maximum(norm, 1e-12))[:, None]
        x += step[:, :d]
        b += step[:, d]
        if np.abs(step).max() < 1e-6 and scale == huber_m:
            break
    diff = x[m_round] + p_off_m - s_m
    r = np.linalg.norm(diff, axis=1) + b[m_round] - z_m
    cnt = np.bincount(m_round, minlength=n)
    rms = np.sqrt(np.bincount(m_round, weights=np.minimum(r ** 2, (3 * huber_m) ** 2), minlength=n)
                  / np.maximum(cnt, 1))
    rms[cnt == 0] = np.inf
    return x, b, rms


def align_yaw(src_m: np.ndarray, dst_m: np.ndarray) -> tuple[float, np.ndarray]:
    """Rotation about z and translation with ``dst ~= R(yaw) src + t`` (least squares), (yaw, t (d,)).

    One point gives a translation only (yaw 0).
    """
    mu_s, mu_d = src_m.mean(0), dst_m.mean(0)
    if len(src_m) < 2:
        return 0.0, mu_d - mu_s
    a, bb = src_m[:, :2] - mu_s[:2], dst_m[:, :2] - mu_d[:2]
    yaw = float(np.arctan2((a[:, 0] * bb[:, 1] - a[:, 1] * bb[:, 0]).sum(), (a * bb).sum()))
    rot = rotation(np.array([yaw]), src_m.shape[1])[0]
    return yaw, mu_d - rot @ mu_s


# ---------------------------------------------------------------------------- the initialisation
def _window(problem: Problem, icfg: InitConfig) -> int:
    r = problem.rounds
    n = min(len(r), icfg.window_rounds)
    if problem.has_odometry:
        path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.odo_position_m, axis=0), axis=1))])
        n = max(n, int(np.searchsorted(path, icfg.min_path_m)) + 1)
    return min(n, len(r))


def sensor_positions(problem: Problem, st: State, m: np.ndarray) -> np.ndarray:
    """Microphone position at arrivals ``m`` in the frame of ``st`` (pose plus rotated body offset)."""
    r = problem.rounds
    i = r.round_idx[m]
    return st.position_m[i] + rotate(st.yaw_rad[i], r.sensor_offset_m[m])


def _search_box(p: np.ndarray, margin: float, d: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = p.min(0) - margin, p.max(0) + margin
    if d == 3:  # speakers live within a room height of the path
        lo[2], hi[2] = p[:, 2].min() - min(margin, 2.0), p[:, 2].max() + min(margin, 2.0)
    return lo, hi


def _find_speakers(problem: Problem, st: State, n: int, icfg: InitConfig, offset_known: bool,
                   located: np.ndarray | None = None) -> None:
    """Fill ``st.speakers_m`` (unknown, active speakers) and offsets/latencies of the first ``n`` rounds.

    ``offset_known``: ``st.bias_m`` already holds per-round offsets (from multilateration);
    ``located`` (n,) bool: the rounds whose position is known (default: all).
    """
    r, d, J = problem.rounds, problem.d, problem.J
    m_all = np.nonzero(problem.mark & (r.round_idx < n))[0]
    if located is not None:
        m_all = m_all[located[r.round_idx[m_all]]]
    p_all = sensor_positions(problem, st, m_all)
    step = icfg.grid_step_m * (2.0 if d == 3 else 1.0)
    lo, hi = _search_box(st.position_m[:n], icfg.search_margin_m, d)
    huber = 3 * problem.cfg.range_sigma_m + step
    todo = [j for j in range(J) if problem.active[j] and not np.isfinite(st.speakers_m[j]).all()]
    rng = np.random.default_rng(0)

    def pick(m: np.ndarray) -> np.ndarray:
        return m if len(m) <= icfg.max_search_rounds else np.sort(rng.choice(m, icfg.max_search_rounds, False))

    if problem.clock == "unknown" and not offset_known:
        _find_speakers_tdoa(problem, st, n, icfg, m_all, p_all, lo, hi, step, todo)
        return
    for j in todo:
        sel = r.speaker[m_all] == j
        m, p = m_all[sel], p_all[sel]
        z = r.range_m[m] - (st.bias_m[r.round_idx[m]] if offset_known else 0.0)
        kk = r.k[r.round_idx[m]].astype(float)
        basis = (np.ones((len(m), 1)) if offset_known
                 else np.column_stack([np.ones(len(m)), (kk - kk.mean()) / max(np.ptp(kk), 1.0)]))
        sub = pick(np.arange(len(m)))
        cells = ring_search(p[sub], z[sub], basis[sub], lo, hi, step, truncate_m=huber)
        best = None
        for s0 in _distinct(cells[:200], 3 * step, 5):
            s, coef, cost = refine_ring(p, z, basis, s0, huber, lo - step, hi + step)
            if best is None or cost < best[2]:
                best = (s, coef, cost)
        st.speakers_m[j] = best[0]
        if offset_known and problem.latency_free[j]:
            st.latency_m[j] = best[1][0]  # the constant left over against the reference's offsets
        log.info("init: speaker '%s' found at %s (in the frame of the initial track)", problem.ds.speakers[j].id,
                 np.round(best[0], 3))
    if not offset_known:
        _offsets_from_speakers(problem, st, n, m_all, p_all)


def _find_speakers_tdoa(problem, st, n, icfg, m_all, p_all, lo, hi, step, todo) -> None:
    """Unknown clock: nested search of a reference speaker and each other speaker on range differences."""
    r = problem.rounds
    ref = problem.ref if problem.ref in todo else todo[0]
    coarse = max(2 * step, 0.25)
    cells = grid(lo, hi, coarse)
    rounds_ref = {int(r.round_idx[m]): (m, k) for k, m in enumerate(m_all) if r.speaker[m] == ref}
    total = np.zeros(len(cells))
    best_cell: dict[int, np.ndarray] = {}
    for j in todo:
        if j == ref:
            continue
        pairs = [(rounds_ref[int(r.round_idx[m])], (m, k)) for k, m in enumerate(m_all)
                 if r.speaker[m] == j and int(r.round_idx[m]) in rounds_ref]
        if len(pairs) < 10:
            continue
        pairs = pairs[:: max(1, len(pairs) // icfg.max_search_rounds)]
        mr = [a[0] for a, _ in pairs]
        kr = [a[1] for a, _ in pairs]
        mj = [b[0] for _, b in pairs]
        kj = [b[1] for _, b in pairs]
        dz = r.range_m[mj] - r.range_m[mr]
        score = _tdoa_scores(cells, p_all[kr], p_all[kj], dz)
        total += score.min(1)
        best_cell[j] = np.argmin(score, axis=1)
    if not best_cell:
        raise SolverError("initialisation (unknown clock): no pair of speakers heard together in enough rounds")
    g = int(np.argmin(total))
    st.speakers_m[ref] = cells[g]
    for j, arg in best_cell.items():
        st.speakers_m[j] = cells[arg[g]]
    for j in todo:
        if not np.isfinite(st.speakers_m[j]).all():
            st.speakers_m[j] = cells[g]
    _offsets_from_speakers(problem, st, n, m_all, p_all)


def _tdoa_scores(cells: np.ndarray, p_ref: np.ndarray, p_j: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """(G_ref, G_j) residual sums of ``dz = |p_j - s_j| - |p_ref - s_ref| + const``."""
    u_r = _distances(cells, p_ref)
    u_j = _distances(cells, p_j)
    u_r -= u_r.mean(1, keepdims=True)
    u_j -= u_j.mean(1, keepdims=True)
    c = dz - dz.mean()
    a = c[None, :] + u_r  # residual c + u_r - u_j, expanded: |a|^2 - 2 a.u_j + |u_j|^2
    return (a ** 2).sum(1)[:, None] - 2 * a @ u_j.T + (u_j ** 2).sum(1)[None, :]


def _distinct(cells: np.ndarray, min_sep: float, n: int) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for c in cells:
        if all(np.linalg.norm(c - o) > min_sep for o in out):
            out.append(c)
            if len(out) == n:
                break
    return out


def _offsets_from_speakers(problem: Problem, st: State, n: int, m_all: np.ndarray, p_all: np.ndarray) -> None:
    """Per-round offsets (median over speakers) and per-speaker latencies, given all speaker positions."""
    r = problem.rounds
    j = r.speaker[m_all]
    e = r.range_m[m_all] - np.linalg.norm(p_all - st.speakers_m[j], axis=1)
    ref = e[j == problem.ref] if np.any(j == problem.ref) else e
    i_ref = r.round_idx[m_all][j == problem.ref] if np.any(j == problem.ref) else r.round_idx[m_all]
    # latency of each speaker: its median offset against the reference speaker in shared rounds
    bias_ref = np.full(n, np.nan)
    bias_ref[i_ref] = ref
    for jj in np.nonzero(problem.latency_free)[0]:
        sel = j == jj
        diff = e[sel] - bias_ref[r.round_idx[m_all][sel]]
        diff = diff[np.isfinite(diff)]
        st.latency_m[jj] = float(np.median(diff)) if len(diff) else 0.0
    e_corr = e - st.latency_m[j]
    bias = np.full(n, np.nan)
    for i in range(n):
        sel = r.round_idx[m_all] == i
        if sel.any():
            bias[i] = np.median(e_corr[sel])
    good = np.isfinite(bias)
    st.bias_m[:n] = np.interp(np.arange(n), np.nonzero(good)[0], bias[good])


def initialize_window(problem: Problem, icfg: InitConfig) -> tuple[State, int]:
    """State of the first window of rounds in the map frame (already solved as a graph), and its size."""
    r, d, J = problem.rounds, problem.d, problem.J
    n = _window(problem, icfg)
    K = len(r)
    st = State(np.zeros((K, d)), np.zeros(K), np.full((J, d), np.nan), np.zeros(K), np.zeros(J))
    cfg = problem.cfg
    if problem.has_odometry:
        # 1. dead reckoning gives the window's trajectory in the odometry frame
        st.position_m[:n] = r.odo_position_m[:n]
        st.yaw_rad[:n] = r.odo_yaw_rad[:n]
        # 2. ring search for every speaker (known ones too: the odometry frame is not the map frame)
        _find_speakers(problem, st, n, icfg, offset_known=False)
        # 3. the window as a graph in the odometry frame
        graph = problem.round_factors(0, n, initial=True)
        graph.push_back(problem.frame_factors("odometry", st))
        res, _ = levenberg_marquardt(graph, problem.values(st, 0, n, True), cfg.max_iterations, cfg.relative_tol,
                                     lambda: problem.weak_priors(st, n, 10.0), "initial window (odometry frame)")
        st = _merge(problem.state(res, n, st), st, n)
        # 4. into the map frame: rotation about z and translation from the known points
        st = to_map_frame(problem, st, n)
    else:
        # 1-2. the known speakers locate the rounds they are heard in (3+ in 2D, 4+ in 3D); the rest are
        # found by the ring search from those rounds
        for j, s in enumerate(problem.ds.speakers):
            if s.position is not None:
                st.speakers_m[j] = s.position
        located = _multilaterate(problem, st, n, icfg)
        _find_speakers(problem, st, n, icfg, offset_known=True, located=located)
        # rounds before the first located one: localised backwards with every speaker (constant velocity)
        first = int(np.argmax(located))
        if first > 0:
            log.info("init: rounds 0..%d located backwards from round %d", first - 1, first)
            st = propagate_back(problem, st, first, icfg)
    for j, s in enumerate(problem.ds.speakers):
        if s.position is not None:
            st.speakers_m[j] = s.position
    # 5. the window as a graph in the map frame
    graph = problem.batch_graph(st, n, initial=True)
    res, _ = levenberg_marquardt(graph, problem.values(st, 0, n, True), cfg.max_iterations, cfg.relative_tol,
                                 lambda: problem.weak_priors(st, n, 10.0), "initial window (map frame)")
    st = _merge(problem.state(res, n, st), st, n)
    if not problem.has_odometry:
        # 6. without odometry: the motion within each round from the solved track, and solve again
        problem.velocity_offsets(st, 0, n)
        graph = problem.batch_graph(st, n, initial=True)
        res, _ = levenberg_marquardt(graph, problem.values(st, 0, n, True), cfg.max_iterations, cfg.relative_tol,
                                     lambda: problem.weak_priors(st, n, 10.0), "initial window (map frame)")
        st = _merge(problem.state(res, n, st), st, n)
    # 7. per-speaker range noise from the window's residuals, for every factor built from here on
    problem.refit_noise(st, n)
    return st, n


def _merge(small: State, full: State, n: int) -> State:
    out = full.copy()
    out.position_m[:n], out.yaw_rad[:n], out.bias_m[:n] = small.position_m, small.yaw_rad, small.bias_m
    out.speakers_m, out.latency_m = small.speakers_m, small.latency_m
    return out


def to_map_frame(problem: Problem, st: State, n: int) -> State:
    """Move an odometry-frame state onto the known points (speakers, start); identity without any."""
    src, dst = [], []
    for j, s in enumerate(problem.ds.speakers):
        if s.position is not None and problem.active[j]:
            src.append(st.speakers_m[j])
            dst.append(s.position)
    if problem.ds.start is not None:
        src.append(problem.start_position(st))
        dst.append(problem.ds.start.position)
    if not src:
        log.info("init: no known speaker or start prior, the map frame is the odometry frame")
        return st
    yaw, t = align_yaw(np.array(src), np.array(dst))
    if len(src) == 1:
        log.warning("init: only one known point; the map heading is unobservable and taken from odometry")
    rot = rotation(np.array([yaw]), problem.d)[0]
    out = st.copy()
    out.position_m[:n] = st.position_m[:n] @ rot.T + t
    out.yaw_rad[:n] = st.yaw_rad[:n] + yaw
    ok = np.isfinite(st.speakers_m).all(1)
    out.speakers_m[ok] = st.speakers_m[ok] @ rot.T + t
    log.info("init: odometry frame to map frame: yaw %.1f deg, translation %s", np.degrees(yaw), np.round(t, 3))
    return out


def line_ransac(k: np.ndarray, b_m: np.ndarray, tol_m: float) -> np.ndarray:
    """The line ``b = c0 * k + c1`` through the most points within ``tol_m``, refit on them: (c0, c1).

    Every pair of points proposes a line (all pairs, or a seeded sample of 20000 of
    them); the per-round offsets of a multilateration contain mirror solutions and
    echo-corrupted rounds, clustered in time, which pull an iteratively
    re-weighted fit started from least squares away from the line.
    """
    n = len(k)
    if n < 2:
        return np.array([0.0, float(b_m[0]) if n else 0.0])
    ia, ib = np.triu_indices(n, 1)
    if len(ia) > 20000:
        pick = np.random.default_rng(0).choice(len(ia), 20000, replace=False)
        ia, ib = ia[pick], ib[pick]
    ok = k[ib] != k[ia]
    ia, ib = ia[ok], ib[ok]
    slope = (b_m[ib] - b_m[ia]) / (k[ib] - k[ia])
    icpt = b_m[ia] - slope * k[ia]
    count = np.zeros(len(ia), int)
    for a in range(0, len(ia), 2000):  # (pairs, points) in chunks
        pred = slope[a:a + 2000, None] * k[None, :] + icpt[a:a + 2000, None]
        count[a:a + 2000] = (np.abs(pred - b_m[None, :]) < tol_m).sum(1)
    best = int(np.argmax(count))
    inl = np.abs(slope[best] * k + icpt[best] - b_m) < tol_m
    return np.polyfit(k[inl], b_m[inl], 1) if inl.sum() >= 2 else np.array([slope[best], icpt[best]])


def _multilaterate(problem: Problem, st: State, n: int, icfg: InitConfig) -> np.ndarray:
    """Positions and offsets of the first ``n`` rounds from the known speakers alone (no odometry).

    Returns the (n,) mask of the rounds located; the others are interpolated.
    """
    r, d = problem.rounds, problem.d
    known = np.nonzero(problem.known)[0]
    m = np.nonzero(problem.known[r.speaker] & (r.round_idx < n))[0]
    spk = np.array([problem.ds.speakers[j].position if problem.ds.speakers[j].position is not None
                    else np.zeros(d) for j in range(problem.J)])
    z = r.range_m[m]
    s_m = spk[r.speaker[m]]
    mi = r.round_idx[m]
    lo, hi = spk[known].min(0) - 1.0, spk[known].max(0) + 1.0
    starts = grid(lo, hi, max(float(np.max(hi - lo)) / 4, 0.5))
    huber = 3 * problem.cfg.range_sigma_m
    big = np.full(n, 1e3)
    cnt = np.bincount(mi, minlength=n)

    def multistart(b_prior: np.ndarray | None, sigma_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every round from every start point; the best (lowest robust RMS) solution per round."""
        best_x, best_b, best_rms = np.zeros((n, d)), np.zeros(n), np.full(n, np.inf)
        for x0 in starts:
            xs = np.repeat(x0[None], n, 0)
            if b_prior is None:  # offset of each round from the start point's ranges
                e = z - np.linalg.norm(x0 - s_m, axis=1)
                b0 = np.bincount(mi, weights=e, minlength=n) / np.maximum(cnt, 1)
            else:
                b0 = b_prior
            x, b, rms = localize(np.zeros((len(m), d)), mi, z, s_m, xs, b0, big, sigma_b, huber,
                                 problem.cfg.range_sigma_m, iterations=30)
            better = rms < best_rms
            best_x[better], best_b[better], best_rms[better] = x[better], b[better], rms[better]
        return best_x, best_b, best_rms

    best_x, best_b, best_rms = multistart(None, big)
    ok = (best_rms < 0.1) & (cnt >= d + 1)
    if problem.clock == "stable" and ok.sum() >= 3:
        # a stable clock makes the offsets a line in k: find it by consensus (mirror solutions and echoes
        # give wrong offsets), refine it robustly, then locate every round again with its offset held to
        # the line, which leaves redundancy to reject echo-corrupted rounds
        kk = r.k[:n].astype(float)
        coef = line_ransac(kk[ok], best_b[ok], max(0.05, 10 * problem.cfg.range_sigma_m))
        w = ok * (np.abs(best_b - np.polyval(coef, kk)) < 0.05)
        for _ in range(10):
            res = np.abs(best_b - np.polyval(coef, kk))
            scale = max(1.4826 * np.median(res[w > 0]), problem.cfg.range_sigma_m)
            w = ok * np.minimum(1.0, 2 * scale / np.maximum(res, 1e-12)) * (res < 10 * scale)
            coef = np.polyfit(kk[w > 0], best_b[w > 0], 1, w=np.sqrt(w[w > 0]))
        b_line = np.polyval(coef, kk)
        best_x, best_b, rms = multistart(b_line, np.full(n, 3 * scale))
        # with the offset known, d + 1 arrivals are redundant; d arrivals leave a mirror ambiguity that the
        # path of the redundant rounds resolves
        tol = max(3 * huber, 3 * scale)
        ok = (cnt >= d + 1) & (rms < tol) & (np.abs(best_b - b_line) < tol)
        if ok.sum() >= 2:
            idx = np.arange(n)
            path = np.column_stack([np.interp(idx, idx[ok], best_x[ok, a]) for a in range(d)])
            amb = ~ok & (cnt >= d)
            x, b, rms = localize(np.zeros((len(m), d)), mi, z, s_m, path, b_line, np.full(n, 0.3),
                                 np.full(n, 3 * scale), huber, problem.cfg.range_sigma_m, iterations=30)
            near = amb & (rms < tol) & (np.abs(b - b_line) < tol) & (np.linalg.norm(x - path, axis=1) < 0.5)
            best_x[near], best_b[near] = x[near], b[near]
            ok |= near
    if ok.sum() < max(3, n // 4):
        raise SolverError(f"initialisation: only {int(ok.sum())} of the first {n} rounds could be located from "
                          f"the {len(known)} known speakers; add odometry.csv or known speaker positions")
    idx = np.arange(n)
    for a in range(d):
        st.position_m[:n, a] = np.interp(idx, idx[ok], best_x[ok, a])
    st.bias_m[:n] = np.interp(idx, idx[ok], best_b[ok])
    log.info("init: %d of %d window rounds located from %d known speakers", int(ok.sum()), n, len(known))
    return ok


def propagate(problem: Problem, st: State, n0: int, icfg: InitConfig, n1: int | None = None) -> State:
    """Initial values for rounds n0..n1 (default: all) from the solved first ``n0`` rounds, block by block."""
    K = len(problem.rounds) if n1 is None else n1
    st = st.copy()
    n = block_size(problem, icfg)
    for i0 in range(n0, K, n):
        _localize_block(problem, st, np.arange(i0, min(K, i0 + n)), i0 - 1)
    return st


def block_size(problem: Problem, icfg: InitConfig) -> int:
    """Rounds per propagated block: ``block_rounds``, at most ``block_s`` (without odometry ``cv_block_s``) of
    emission periods (at least 1)."""
    span_s = icfg.block_s if problem.has_odometry else min(icfg.block_s, icfg.cv_block_s)
    return max(1, int(min(icfg.block_rounds, span_s / problem.ds.emission.period_s + 1e-9)))


def propagate_back(problem: Problem, st: State, n0: int, icfg: InitConfig) -> State:
    """Initial values for rounds 0..n0-1 from the solved rounds from ``n0`` on, block by block backwards."""
    st = st.copy()
    n = block_size(problem, icfg)
    for i1 in range(n0, 0, -n):
        _localize_block(problem, st, np.arange(max(0, i1 - n), i1), i1)
    return st


def _localize_block(problem: Problem, st: State, idx: np.ndarray, last: int) -> None:
    """Rounds ``idx`` of ``st`` predicted from round ``last`` (before or after them) and localised."""
    r, d, cfg = problem.rounds, problem.d, problem.cfg
    x_pred, sig_x, b_pred, sig_b = _predict(problem, st, idx, last)
    # the used arrivals of rounds idx[0]..idx[-1]: a slice of the round-sorted arrivals, not a scan of all
    lo, hi = problem.m_start[idx[0]], problem.m_start[idx[-1] + 1]
    m = lo + np.nonzero(problem.mark[lo:hi])[0]
    off = rotate(st.yaw_rad[r.round_idx[m]], r.sensor_offset_m[m])
    q, z, s = r.round_idx[m] - idx[0], r.range_m[m] - st.latency_m[r.speaker[m]], st.speakers_m[r.speaker[m]]
    x, b, _ = localize(off, q, z, s, x_pred, b_pred, sig_x, sig_b, 3 * cfg.range_sigma_m, cfg.range_sigma_m)
    # each round's fit, or its prediction refined under the graph's kernel where that scores better (see
    # predict_round: an echo among four arrivals in 2D; a span of 44 rounds started metres off without odometry)
    kernel, c_m = _KERNELS[cfg.robust], cfg.robust_k * cfg.range_sigma_m
    bounds = np.searchsorted(q, np.arange(len(idx) + 1))
    for n, (a, e) in enumerate(zip(bounds[:-1], bounds[1:])):
        if e > a:
            u = _prefer_kernel(np.append(x[n], b[n]), off[a:e], z[a:e], s[a:e], x_pred[n], float(b_pred[n]),
                               float(sig_x[n]), float(sig_b[n]), kernel, c_m, cfg.range_sigma_m)
            x[n], b[n] = u[:d], u[d]
    _align_heading(problem, st, idx, last, x)
    st.position_m[idx], st.bias_m[idx] = x, b


def predict_round(problem: Problem, st: State, i: int) -> None:
    """Round ``i`` of ``st`` (:class:`State`, rounds ``0..i`` long) predicted from round ``i - 1`` and localised, in place.

    The one-round block of :func:`propagate` -- the same prediction and priors
    (:func:`_predict`) and heading (:func:`_align_heading`) -- with the round's
    robust Gauss-Newton written for one round (:func:`_predict_one`): the online
    tracker predicts every new round, and :func:`localize`'s array machinery cost
    it more than the iSAM2 update (0.57 ms a round against 0.5 ms; compiled now).
    One more candidate: the motion prediction refined under the graph's own kernel
    (``[graph] robust``), kept where that kernel and the priors score it better. With
    one arrival an echo, the others can fit a wrong pose and offset exactly where
    their geometry is degenerate (three of four in 2D), and the annealed Huber fit
    pays 10-20 prior sigmas for that rather than the echo's linear cost; iSAM2
    linearised there and its map ran metres off (docs/online.md, "Echoes and the
    prediction"). Writes ``st.position_m[i]`` (d,) m, ``st.yaw_rad[i]`` rad and
    ``st.bias_m[i]`` m.
    """
    r, d, cfg = problem.rounds, problem.d, problem.cfg
    idx = np.array([i])
    x_pred, sig_x, b_pred, sig_b = _predict(problem, st, idx, i - 1)
    # the round's used arrivals, microphone offsets in the map frame
    lo, hi = problem.m_start[i], problem.m_start[i + 1]
    m = lo + np.nonzero(problem.mark[lo:hi])[0]
    j = r.speaker[m]
    off = r.sensor_offset_m[m] @ _rot(st.yaw_rad[i], d).T
    u = _predict_one(off, r.range_m[m] - st.latency_m[j], st.speakers_m[j], x_pred[0], float(b_pred[0]),
                     float(sig_x[0]), float(sig_b[0]), 3 * cfg.range_sigma_m, cfg.range_sigma_m,
                     _KERNELS[cfg.robust], cfg.robust_k * cfg.range_sigma_m)
    x, b = u[:d], float(u[d])
    _align_heading(problem, st, idx, i - 1, x[None, :])
    st.position_m[i], st.bias_m[i] = x, b


def _predict(problem: Problem, st: State, idx: np.ndarray, last: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Prediction of rounds ``idx`` (n,) from round ``last`` (before or after them); sets their headings.

    Returns position (n, d) m and its prior sigma (n,) m, emission offset (n,) m
    and its prior sigma (n,) m.
    """
    r, d, cfg = problem.rounds, problem.d, problem.cfg
    back = last > idx[-1]  # predicting backwards in time: the history lies after ``last``
    # predict positions: odometry increments from the last estimate, or constant velocity
    if problem.has_odometry:
        body = (r.odo_position_m[idx] - r.odo_position_m[last]) @ _rot(r.odo_yaw_rad[last], d)
        x_pred = st.position_m[last] + body @ _rot(st.yaw_rad[last], d).T
        st.yaw_rad[idx] = st.yaw_rad[last] + r.odo_yaw_rad[idx] - r.odo_yaw_rad[last]
        path = np.sqrt(np.einsum("ij,ij->i", body, body))
        sig_x = 0.05 + problem.odo_sigma_per_m * path + 0.5 * problem.odo_sigma_yaw_per_m * path ** 2
    else:
        j0 = min(len(r) - 1, last + 5) if back else max(0, last - 5)
        dt_hist = r.t_s[last] - r.t_s[j0]
        v = (st.position_m[last] - st.position_m[j0]) / dt_hist if dt_hist != 0 else np.zeros(d)
        dt = r.t_s[idx] - r.t_s[last]
        x_pred = st.position_m[last] + dt[:, None] * v
        st.yaw_rad[idx] = st.yaw_rad[last]
        sig_x = 0.1 + cfg.motion_sigma_mps * np.abs(dt)
    # predict offsets: least-squares line through the last 31 offsets (stable clock), or free
    if problem.clock == "stable":
        h = slice(last, min(len(r), last + 31)) if back else slice(max(0, last - 30), last + 1)
        kk, bb = r.k[h].astype(float), st.bias_m[h]
        if len(kk) >= 2:
            k_mean = kk.sum() / len(kk)
            kc = kk - k_mean
            b_pred = bb.sum() / len(bb) + (kc @ bb) / (kc @ kc) * (r.k[idx] - k_mean)
        else:
            b_pred = np.full(len(idx), st.bias_m[last])
        sig_b = 0.03 + 0.001 * np.abs(r.k[idx] - r.k[last])  # loose: the arrivals fix b, the line only guides
    else:
        b_pred, sig_b = np.full(len(idx), st.bias_m[last]), np.full(len(idx), 1e3)
    return x_pred, np.asarray(sig_x, float), np.asarray(b_pred, float), np.asarray(sig_b, float)


def _align_heading(problem: Problem, st: State, idx: np.ndarray, last: int, x_m: np.ndarray) -> None:
    """With odometry: headings of rounds ``idx`` from the rotation that maps their odometry path onto the
    localised positions ``x_m`` (n, d) (the odometry heading drifts, and ranges to point speakers do not observe
    yaw directly); only over a path of 0.3 m or more."""
    if not problem.has_odometry:
        return
    r = problem.rounds
    src = np.vstack([r.odo_position_m[last], r.odo_position_m[idx]])
    step = np.diff(src[:, :2], axis=0)
    if np.sqrt(np.einsum("ij,ij->i", step, step)).sum() > 0.3:
        theta, _ = align_yaw(src, np.vstack([st.position_m[last], x_m]))
        st.yaw_rad[idx] = r.odo_yaw_rad[idx] + theta


def _rot(yaw_rad: float, d: int) -> np.ndarray:
    """One rotation about z, (d, d) (:func:`rotation` for a single angle, without its array overhead)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s], [s, c]]) if d == 2 else np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_KERNELS = {"none": 0, "huber": 1, "cauchy": 2}  #: ``[graph] robust`` as the compiled kernels' code


def warm_up() -> None:
    """Run the compiled per-round fit once: numba compiles it on first use (about 8 s with a cold
    cache, after an install or upgrade), which inside a live stream would stall the bootstrap round."""
    s_m = np.eye(3, 2)  # (one compiled version serves 2D and 3D: the arrays' types do not change)
    z_m = np.linalg.norm(s_m, axis=1)
    u = _predict_one(np.zeros((3, 2)), z_m, s_m, np.zeros(2), 0.0, 0.1, 0.03, 0.009, 0.003, 2, 0.003)
    _prefer_kernel(u, np.zeros((3, 2)), z_m, s_m, np.zeros(2), 0.0, 0.1, 0.03, 2, 0.003, 0.003)


@jit
def _predict_one(p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, huber_m, sigma_m, kernel, c_m):
    """One round's position and offset given the speakers, (d + 1,): x (d,) m, then b m.

    Two fits of the round's (M,) arrivals (microphone offsets ``p_off_m`` (M, d),
    ranges ``z_m`` (M,), speakers ``s_m`` (M, d)) with the prior ``x0_m`` +-
    ``sigma_x_m``, ``b0_m`` +- ``sigma_b_m``: :func:`localize`'s for one round
    (:func:`_irls_round`, annealed Huber of width ``huber_m``) and the prior refined
    under the graph's kernel (``kernel``: 0 none, 1 Huber, 2 Cauchy, of width
    ``c_m``); the one of lower cost under that kernel and the prior. Every arrival
    has the sigma ``sigma_m`` (``range_sigma_m``, as the initial values always had),
    not the per-speaker sigmas a noise refit gives the graph later.
    """
    a = _irls_round(p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, 1, huber_m, sigma_m, True)
    return _prefer_kernel(a, p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m)


@jit
def _prefer_kernel(u, p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m):
    """``u`` (d + 1,) or the prior refined under the graph's kernel, whichever costs less under that kernel and
    the prior (arguments as :func:`_predict_one`)."""
    k = _irls_round(p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m, False)
    cost_u = _round_cost(u, p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m)
    cost_k = _round_cost(k, p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m)
    return k if cost_k < cost_u else u


@jit
def _irls_round(p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c_m, sigma_m, anneal, iterations=15):
    """Robust Gauss-Newton (IRLS) of one round from its prior, 0.3 m trust region, (d + 1,).

    ``anneal`` (Huber only): :func:`localize`'s iterations -- the Huber width starts
    wide while the prediction may be far off and halves down to ``c_m`` -- but
    starting at the width that covers the prediction's residuals: the wider ones
    before it weigh every arrival alike (least squares), as that one does, and only
    repeated its step. Three iterations instead of seven or eight; within 1 um of
    :func:`localize` in most rounds, within 0.5 mm where an outlier arrival takes
    another path through the robust weights. The iterations are :func:`irls_fit`'s.
    """
    d, n_arr = x0_m.shape[0], z_m.shape[0]
    u0 = np.empty(d + 1)
    u0[:d] = x0_m
    u0[d] = b0_m
    start = 0
    if anneal:
        r0 = c_m  # the largest residual of the prediction, at least c_m
        for m in range(n_arr):
            r0 = max(r0, abs(_dist(u0, p_off_m, s_m, m, d) + b0_m - z_m[m]))
        start = min(max(0, int(np.floor(np.log2(0.5 / r0)))), int(np.ceil(np.log2(0.5 / c_m))))
    return irls_fit(u0.copy(), u0, _diagonal_prior(d, sigma_x_m, sigma_b_m), p_off_m, z_m, s_m, np.ones(n_arr),
                    kernel, c_m, sigma_m, anneal, start, iterations)


@jit
def irls_fit(u, u0, prior, p_off_m, z_m, s_m, q_m, kernel, c_m, sigma_m, anneal=False, start=0, iterations=15,
             tol_m=1e-6):
    """Robust Gauss-Newton (IRLS) of one round's position and offset from ``u`` (d + 1,), 0.3 m trust region.

    The cost is :func:`fit_cost`'s: the round's arrivals (microphone offsets
    ``p_off_m`` (M, d), ranges ``z_m`` (M,), speakers ``s_m`` (M, d)), arrival m with
    sigma ``sigma_m * q_m[m]`` and kernel width ``c_m * q_m[m]`` (``kernel``: 0 none,
    1 Huber, 2 Cauchy), plus the Gaussian prior ``0.5 (u - u0)' prior (u - u0)``
    (``prior`` the (d + 1, d + 1) precision). ``anneal``: the Huber width halves from
    0.5 m over iterations ``start, start + 1, ...`` down to ``c_m``
    (:func:`_irls_round`). Stops when no step exceeds ``tol_m``; returns the fit (d + 1,).
    """
    d, n_arr = u0.shape[0] - 1, z_m.shape[0]
    n = d + 1
    u = u.copy()
    jac = np.ones(n)
    h = np.empty((n, n))
    g = np.empty(n)
    for it in range(start, start + iterations):
        scale = max(c_m, 0.5 * 0.5 ** it) if anneal else c_m
        h[:, :] = 0.0
        g[:] = 0.0
        for m in range(n_arr):
            dist = max(_dist(u, p_off_m, s_m, m, d), 1e-6)
            for a in range(d):
                jac[a] = (u[a] + p_off_m[m, a] - s_m[m, a]) / dist
            res = dist + u[d] - z_m[m]
            w = _weight(res, kernel, scale * q_m[m]) / (sigma_m * q_m[m]) ** 2
            for a in range(n):
                g[a] += w * jac[a] * res
                for c in range(n):
                    h[a, c] += w * jac[a] * jac[c]
        h += prior
        step = np.linalg.solve(h, -(prior @ (u - u0)) - g)
        # trust region: at most 0.3 m per iteration, so a far prediction cannot jump to another basin
        norm = np.sqrt(np.sum(step * step))
        if norm > 0.3:
            step *= 0.3 / norm
        u += step
        if np.abs(step).max() < tol_m and scale == c_m:
            break
    return u


@jit
def _diagonal_prior(d, sigma_x_m, sigma_b_m):
    """Precision (d + 1, d + 1) of independent priors on a round's position (``sigma_x_m``) and offset."""
    prior = np.zeros((d + 1, d + 1))
    for a in range(d):
        prior[a, a] = 1.0 / sigma_x_m ** 2
    prior[d, d] = 1.0 / sigma_b_m ** 2
    return prior


@jit
def _dist(u, p_off_m, s_m, m, d):
    """Distance from the microphone at arrival ``m`` (position ``u[:d]`` plus its offset) to its speaker, m."""
    dist2 = 0.0
    for a in range(d):
        dist2 += (u[a] + p_off_m[m, a] - s_m[m, a]) ** 2
    return np.sqrt(dist2)


@jit
def _weight(res, kernel, c):
    """IRLS weight of a residual ``res`` (m) under ``kernel`` (0 none, 1 Huber, 2 Cauchy) of width ``c`` (m)."""
    if kernel == 1:
        return min(1.0, c / max(abs(res), 1e-12))
    if kernel == 2:
        return 1.0 / (1.0 + (res / c) ** 2)
    return 1.0


@jit
def _round_cost(u, p_off_m, z_m, s_m, x0_m, b0_m, sigma_x_m, sigma_b_m, kernel, c, sigma_m):
    """Cost of one round's fit ``u`` (d + 1,): the arrivals' robust loss (GTSAM's) plus the prior's."""
    d = x0_m.shape[0]
    u0 = np.empty(d + 1)
    u0[:d] = x0_m
    u0[d] = b0_m
    return fit_cost(u, u0, _diagonal_prior(d, sigma_x_m, sigma_b_m), p_off_m, z_m, s_m, np.ones(z_m.shape[0]),
                    kernel, c, sigma_m)


@jit
def fit_cost(u, u0, prior, p_off_m, z_m, s_m, q_m, kernel, c, sigma_m):
    """Cost of one round's fit ``u`` (d + 1,) (arguments as :func:`irls_fit`): each arrival's robust loss as
    GTSAM's ``Robust`` noise model has it (whitened by its sigma ``sigma_m * q_m[m]``, kernel width ``c`` sigmas
    given as ``c * q_m[m]`` m), plus ``0.5 (u - u0)' prior (u - u0)``."""
    d = u0.shape[0] - 1
    cost = 0.0
    for m in range(z_m.shape[0]):
        r = _dist(u, p_off_m, s_m, m, d) + u[d] - z_m[m]
        cm = c * q_m[m]
        if kernel == 1 and abs(r) > cm:
            rho = cm * abs(r) - 0.5 * cm * cm
        elif kernel == 2:
            rho = 0.5 * cm * cm * np.log1p((r / cm) ** 2)
        else:
            rho = 0.5 * r * r
        cost += rho / (sigma_m * q_m[m]) ** 2
    e = u - u0
    return cost + 0.5 * (e @ (prior @ e))
