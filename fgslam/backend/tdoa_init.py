"""Initial values for the pairwise (TDOA) solver, from the measurements and known speakers only.

No truth and no start prior are needed: the start position is found by a coarse
grid search over the first second (the receiver is assumed nearly still), each
later knot by a few robust Gauss-Newton steps from its predecessor, and each
unknown speaker by robust multilateration from the initial track.
"""

from __future__ import annotations

import logging

import numpy as np

from fgslam.backend.tdoa_factor import robust_weight
from fgslam.errors import SolverError

log = logging.getLogger(__name__)


def range_diff_residuals(p: np.ndarray, s: np.ndarray, a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Range-difference residuals ``|p - s_b| - |p - s_a| - m`` for positions p (..., n, 3)."""
    vb, va = p - s[b], p - s[a]
    return np.sqrt(np.sum(vb * vb, axis=-1)) - np.sqrt(np.sum(va * va, axis=-1)) - m


def search_start(s: np.ndarray, a: np.ndarray, b: np.ndarray, m: np.ndarray, sigma_m: float,
                 loss: str, loss_scale: float, grid_m: float, margin_m: float = 0.5) -> tuple[np.ndarray, float]:
    """Static position (d,) best explaining measurements ``m`` (n,) of pairs (a, b): grid search, then GN.

    The grid spans the speakers' bounding box plus ``margin_m`` with spacing
    ``grid_m`` (the receiver is taken to be among the speakers); the robust cost
    is summed over all measurements. Returns the position and the fraction of
    measurements within 2 sigma of it (how well a static receiver explains them).
    """
    if len(m) < 3:
        raise SolverError(f"only {len(m)} range differences between known speakers in the start window, "
                          "expected at least 3 to find the start position")
    used = np.unique(np.concatenate([a, b]))
    lo, hi = s[used].min(axis=0) - margin_m, s[used].max(axis=0) + margin_m
    axes = [np.arange(lo[i], hi[i] + grid_m / 2, grid_m) for i in range(s.shape[1])]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, s.shape[1])
    cost = np.zeros(len(grid))
    for chunk in np.array_split(np.arange(len(m)), max(1, len(m) // 64)):
        e = range_diff_residuals(grid[:, None, :], s, a[chunk], b[chunk], m[chunk]) / sigma_m
        cost += np.sum(np.log1p((e / loss_scale) ** 2), axis=1)
    p = grid[np.argmin(cost)]
    p = np.clip(refine_position(p, s, a, b, m, sigma_m, loss, loss_scale, iterations=10), lo, hi)
    return p, float(np.mean(np.abs(range_diff_residuals(p, s, a, b, m)) < 2 * sigma_m))


def refine_position(p: np.ndarray, s: np.ndarray, a: np.ndarray, b: np.ndarray, m: np.ndarray,
                    sigma_m: float, loss: str, loss_scale: float, iterations: int = 3,
                    prior_m: np.ndarray | None = None, prior_sigma_m: float = 1.0) -> np.ndarray:
    """A few IRLS Gauss-Newton steps on one static position (3,), optionally with a position prior."""
    p = np.array(p, dtype=np.float64)
    for _ in range(iterations):
        va, vb = p - s[a], p - s[b]
        da = np.maximum(np.linalg.norm(va, axis=1), 1e-9)
        db = np.maximum(np.linalg.norm(vb, axis=1), 1e-9)
        r = (db - da - m) / sigma_m
        w = robust_weight(r, loss, loss_scale)
        jac = (vb / db[:, None] - va / da[:, None]) / sigma_m
        h = (jac * w[:, None]).T @ jac
        g = (jac * w[:, None]).T @ r
        if prior_m is not None:
            h += np.eye(len(p)) / prior_sigma_m ** 2
            g += (p - prior_m) / prior_sigma_m ** 2
        try:
            step = np.linalg.solve(h + 1e-6 * np.eye(len(p)), g)
        except np.linalg.LinAlgError:
            break
        p -= step
        if np.linalg.norm(step) < 1e-4:
            break
    return p


def initial_track(knot_t_s: np.ndarray, t_s: np.ndarray, s: np.ndarray, a: np.ndarray, b: np.ndarray,
                  m: np.ndarray, start_m: np.ndarray, sigma_m: float, loss: str, loss_scale: float,
                  window_s: float, prior_sigma_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Knot positions (K, 3) and velocities (K, 3) by robust GN per knot, each from its predecessor.

    Each knot uses the measurements (sorted by ``t_s``) within ``window_s / 2`` of
    it and a prior at the constant-velocity prediction from the previous knots,
    which bridges gaps and weakly observed spans.
    """
    prev = np.asarray(start_m, dtype=np.float64)
    pos, vel = np.zeros((len(knot_t_s), len(prev))), np.zeros(len(prev))
    for k, tk in enumerate(knot_t_s):
        i0, i1 = np.searchsorted(t_s, [tk - window_s / 2, tk + window_s / 2])
        pred = prev + (vel * (tk - knot_t_s[k - 1]) if k else 0.0)
        if i1 - i0 >= 3:
            pos[k] = refine_position(pred, s, a[i0:i1], b[i0:i1], m[i0:i1], sigma_m, loss, loss_scale,
                                     iterations=4, prior_m=pred, prior_sigma_m=prior_sigma_m)
        else:
            pos[k] = pred
        if k:
            vel = 0.5 * vel + 0.5 * (pos[k] - prev) / (tk - knot_t_s[k - 1])
        prev = pos[k]
    vel = np.gradient(pos, knot_t_s, axis=0) if len(knot_t_s) > 1 else np.zeros_like(pos)
    return pos, vel


def multilaterate(p: np.ndarray, range_m: np.ndarray, sigma_m: float, loss: str, loss_scale: float,
                  iterations: int = 20, height_range_m: tuple[float, float] | None = None) -> np.ndarray:
    """Robust position (d,) of a speaker from receiver positions ``p`` (n, d) and ranges ``range_m`` (n,).

    Linear least squares on ``|p|^2 - r^2 = 2 p.s - |s|^2`` for the start, then IRLS
    Gauss-Newton. With ``height_range_m`` the last coordinate is also started on a
    0.5 m grid over that range and the lowest robust cost wins: a receiver moving
    near one plane sees a speaker and its mirror image almost alike.
    """
    if len(range_m) < 4:
        raise SolverError(f"only {len(range_m)} ranges to initialise an unknown speaker, expected at least 4")
    dim = p.shape[1]
    a_mat = np.column_stack([2 * p, -np.ones(len(p))])
    rhs = np.sum(p * p, axis=1) - range_m ** 2
    sol, *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    starts = [sol[:dim]]
    if height_range_m is not None:
        for z in np.arange(height_range_m[0], height_range_m[1] + 0.25, 0.5):
            starts.append(np.append(sol[:dim - 1], z))
    best, best_cost = starts[0], np.inf
    for s in starts:
        s = np.array(s, dtype=np.float64)
        for _ in range(iterations):
            v = s - p
            dist = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
            r = (dist - range_m) / sigma_m
            w = robust_weight(r, loss, loss_scale)
            jac = v / dist[:, None] / sigma_m
            h = (jac * w[:, None]).T @ jac + 1e-6 * np.eye(dim)
            step = np.linalg.solve(h, (jac * w[:, None]).T @ r)
            s = s - step
            if np.linalg.norm(step) < 1e-5:
                break
        e = (np.linalg.norm(s - p, axis=1) - range_m) / sigma_m
        cost = float(np.sum(np.log1p((e / loss_scale) ** 2)))
        if cost < best_cost:
            best, best_cost = s, cost
    return best


def initial_speakers(p_at_meas: np.ndarray, s: np.ndarray, known: np.ndarray, a: np.ndarray, b: np.ndarray,
                     m: np.ndarray, sigma_m: float, loss: str, loss_scale: float,
                     height_range_m: tuple[float, float] | None = None) -> np.ndarray:
    """Positions (K, 3) with the unknown speakers initialised by multilateration.

    A measurement between a placed speaker ``q`` and an unknown one ``u`` gives
    the range to ``u``: ``|p - s_u| = m + |p - s_q|`` (u = b) or ``|p - s_q| - m``
    (u = a). Speakers are placed in turn, most-measured first, so chains of
    unknown speakers resolve.
    """
    s = np.array(s, dtype=np.float64)
    placed = known.copy()
    while not placed.all():
        best, best_n = -1, 0
        for u in np.nonzero(~placed)[0]:
            n = int(np.sum(((a == u) & placed[b]) | ((b == u) & placed[a])))
            if n > best_n:
                best, best_n = u, n
        if best < 0:
            raise SolverError("unknown speakers with no range difference to a placed speaker: "
                              f"speaker index {int(np.nonzero(~placed)[0][0])} cannot be initialised")
        u = best
        as_b = (b == u) & placed[a]
        as_a = (a == u) & placed[b]
        r_b = m[as_b] + np.linalg.norm(p_at_meas[as_b] - s[a[as_b]], axis=1)
        r_a = np.linalg.norm(p_at_meas[as_a] - s[b[as_a]], axis=1) - m[as_a]
        pts = np.vstack([p_at_meas[as_b], p_at_meas[as_a]])
        rng = np.concatenate([r_b, r_a])
        ok = rng > 0
        s[u] = multilaterate(pts[ok], rng[ok], sigma_m, loss, loss_scale, height_range_m=height_range_m)
        placed[u] = True
        log.debug("initialised speaker %d at %s from %d ranges", u, np.round(s[u], 3), int(ok.sum()))
    return s
