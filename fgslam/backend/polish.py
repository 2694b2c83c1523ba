"""Per-round multi-start polish: each round (and pair of neighbours) re-solved alone from several starts.

Without odometry single rounds of a solution, or two neighbours together, can
sit in one of two local optima of nearly the same cost (an echo absorbed by the
pose and offset, or not), and which one a solver ends in depends on where it
started: batch LM and iSAM2 ended 1-2.5 cm apart at such rounds (docs/backend.md,
"Convergence: iSAM2 against batch"). Both solvers run :func:`polish_rounds`
before each fit of the noise model and at the end, each time followed by LM of
every factor from the polished values (so the result is a joint optimum), so
that they pick the same optimum and fit the model there.

For each block of ``w`` consecutive rounds (``POLISH_BLOCKS``: single rounds,
then pairs) the sub-problem is the block's positions and emission offsets, with
the other rounds, the speakers and the latencies fixed: its own arrival
factors with the graph's kernel and noise model (:func:`_arrivals`), and every
other factor on those variables (motion, constant velocity, clock, priors) as
the Gaussian it is about the solution (:func:`_gaussian_prior`). It is solved
from the current value, from that Gaussian's mean (the neighbours' prediction),
and from each round's fit with each of its arrivals left out (the per-round
IRLS of :mod:`fgslam.backend.init`, rounds of a block in turn); a block moves
only where that lowers its cost by more than ``POLISH_MARGIN``.

Blocks that share no factor are independent given the rest, so they are
polished in classes ``i mod (w + span)`` (``span``: the most rounds apart two
variables of one factor are, 2 with the constant-velocity and clock factors),
each class at the values the classes before it left; every move lowers the
cost of the whole graph by its block's drop. With odometry it does nothing:
there the solvers already agree to 1-2 mm (docs/backend.md).
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, X

from fgslam.backend.graph import Problem
from fgslam.backend.init import _KERNELS, fit_cost, irls_fit
from fgslam.backend.measurements import rotate
from frontend.kernels import jit

log = logging.getLogger(__name__)

#: a round moves to another start's optimum only when its cost (GTSAM's error, 0.5 chi^2) falls by more than this;
#: a round at its optimum gains ~1e-9 from being solved again
POLISH_MARGIN = 1e-3
#: IRLS iterations per round fit (each stops earlier once no step exceeds POLISH_TOL_M)
POLISH_ITERATIONS = 50
#: sweeps over a block's rounds per start (each stops earlier once no round moves by more than POLISH_TOL_M)
POLISH_SWEEPS = 30
POLISH_TOL_M = 1e-5  #: a round's and a block's fit have converged when a step or sweep moves no coordinate more, m
#: block widths in rounds, polished in this order: single rounds, then neighbours together (two neighbours of
#: a solution can sit in another optimum jointly, which moving one of them alone does not reach)
POLISH_BLOCKS = (1, 2)


def polish_rounds(problem: Problem, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int
                  ) -> tuple[gtsam.Values, list[int]]:
    """Rounds [0, n) of ``values`` moved, block by block, to the best optimum of the block's own sub-problem.

    Parameters
    ----------
    problem : Problem
        Its arrivals, noise model (fitted sigmas, late-side weights) and kernel define each round's arrival cost.
    graph : gtsam.NonlinearFactorGraph
        The solver's graph of every factor; those without a speaker or latency variable (motion, clock, priors)
        give each block's Gaussian prior, linearised at ``values``.
    values : gtsam.Values
        A solution of ``graph`` (rounds [0, n), speakers, latencies).

    Returns
    -------
    The polished values (a copy; ``values`` itself where nothing moved) and the rounds that moved.
    Without odometry only: with odometry the solvers already agree to 1-2 mm (docs/backend.md).
    """
    if problem.has_odometry or n < 3:
        return values, []
    st = problem.state(values, n)
    links, span = _round_links(problem, graph, n)
    kernel, k = _KERNELS[problem.cfg.robust], problem.cfg.robust_k
    out, moved = values, set()
    for w in POLISH_BLOCKS:
        step = w + span  # blocks this far apart share no factor
        for colour in range(step):
            for i in range(colour, n - w + 1, step):
                rounds = range(i, i + w)
                u = np.concatenate([np.append(st.position_m[r], st.bias_m[r]) for r in rounds])
                u0, prior = _gaussian_prior(problem, links, out, rounds, st.yaw_rad)
                arr = [_arrivals(problem, st, r) for r in rounds]
                if min(len(a[1]) for a in arr) < 2:
                    # a round of one arrival (or none) has no other optimum to find, and with an unknown clock
                    # (no factor on its offset) leaving that arrival out determines nothing
                    continue
                bounds = np.cumsum([0] + [len(a[1]) for a in arr])
                off, z, s, q = (np.concatenate([a[c] for a in arr]) for c in range(4))
                try:
                    best, drop = _polish_block(u, u0, prior, off, z, s, q, bounds, kernel, k)
                except np.linalg.LinAlgError:  # a start its arrivals and prior do not determine: left as it is
                    continue
                if drop > POLISH_MARGIN:
                    if out is values:
                        out = gtsam.Values(values)
                    for t, r in enumerate(rounds):
                        _move(problem, out, st, r, best[t * (problem.d + 1):(t + 1) * (problem.d + 1)])
                        moved.add(r)
    if moved:
        log.info("polish: %d of %d rounds moved to a lower optimum of their own factors", len(moved), n)
    return out, sorted(moved)


def _round_links(problem: Problem, graph: gtsam.NonlinearFactorGraph, n: int
                 ) -> tuple[list[list[tuple[int, gtsam.NonlinearFactor]]], int]:
    """Per round, the factors of ``graph`` (index, factor) on its pose or offset that touch no speaker,
    latency or combined offset (those are the arrivals and the latency links, modelled in :func:`_arrivals`);
    and their widest span in rounds."""
    links: list[list] = [[] for _ in range(n)]
    span = 0
    for idx in range(graph.size()):
        f = graph.at(idx)
        if f is None:
            continue
        rounds = []
        for key in f.keys():
            sym = gtsam.Symbol(key)
            if chr(sym.chr()) not in "xb":
                rounds = []
                break
            rounds.append(sym.index())
        if rounds and max(rounds) < n:
            span = max(span, max(rounds) - min(rounds))
            for i in set(rounds):
                links[i].append((idx, f))
    return links, span


def _gaussian_prior(problem: Problem, links: list, values: gtsam.Values, rounds: range, yaw_rad: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The block ``rounds``' prior from their link factors about ``values``: mean (w (d + 1),) (each round's
    position m, then offset m) and precision.

    Each factor linearised there, ``0.5 |A delta - b|^2``, its columns of the
    poses' translations (body axes, turned into the map's) and of the offsets; the
    other variables stay where they are. Exact for the linear motion and clock
    factors.
    """
    d = problem.d
    n = d + 1
    dim_x = 3 if d == 2 else 6
    trans = slice(0, 2) if d == 2 else slice(3, 6)
    col_of = {}
    for t, i in enumerate(rounds):
        col_of[X(i)], col_of[B(i)] = t * n, t * n + d
    prec = np.zeros((n * len(rounds), n * len(rounds)))
    grad = np.zeros(n * len(rounds))
    u = np.empty(n * len(rounds))
    for t, i in enumerate(rounds):
        pose = values.atPose2(X(i)) if d == 2 else values.atPose3(X(i))
        u[t * n:t * n + d] = (pose.x(), pose.y()) if d == 2 else pose.translation()
        u[t * n + d] = values.atDouble(B(i))
    # R^T (row a: R e_a) of each round: a map-frame move t is R^T t in the pose's body axes
    r_t = {X(i): rotate(np.full(d, yaw_rad[i]), np.eye(d)) for i in rounds}
    factors = dict(f for i in rounds for f in links[i])
    for f in factors.values():
        a, b = f.linearize(values).jacobian()
        jac = np.zeros((a.shape[0], len(u)))
        col = 0
        for key in f.keys():
            c = chr(gtsam.Symbol(key).chr())
            w = dim_x if c == "x" else 1
            at = col_of.get(key)
            if at is not None and c == "x":
                jac[:, at:at + d] = a[:, col:col + w][:, trans] @ r_t[key]
            elif at is not None:
                jac[:, at] = a[:, col]
            col += w
        prec += jac.T @ jac
        grad += jac.T @ np.ravel(b)
    return u + np.linalg.pinv(prec) @ grad, prec


def _arrivals(problem: Problem, st, i: int) -> tuple[np.ndarray, ...]:
    """Round ``i``'s used arrivals: microphone offsets in the map frame (M, d), ranges less the speaker's latency
    (M,), speakers (M, d), and each arrival's range sigma (M,) m as :meth:`Problem.range_noise` builds it."""
    r = problem.rounds
    lo, hi = problem.m_start[i], problem.m_start[i + 1]
    m = lo + np.nonzero(problem.mark[lo:hi])[0]
    j = r.speaker[m]
    off = rotate(np.full(len(m), st.yaw_rad[i]), r.sensor_offset_m[m])
    return off, r.range_m[m] - st.latency_m[j], st.speakers_m[j], problem.arrival_sigma_m(m)


def _move(problem: Problem, values: gtsam.Values, st, i: int, u: np.ndarray) -> None:
    """Round ``i``'s position and offset set to ``u`` in ``values`` and ``st`` (and its combined offsets)."""
    d = problem.d
    st.position_m[i], st.bias_m[i] = u[:d], u[d]
    if d == 2:
        yaw = values.atPose2(X(i)).theta()
        values.update(X(i), gtsam.Pose2(float(u[0]), float(u[1]), yaw))
    else:
        rot = values.atPose3(X(i)).rotation()
        values.update(X(i), gtsam.Pose3(rot, gtsam.Point3(*map(float, u[:d]))))
    values.update(B(i), float(u[d]))
    r = problem.rounds
    for m in range(problem.m_start[i], problem.m_start[i + 1]):
        j = int(r.speaker[m])
        if problem.mark[m] and problem.latency_free[j]:
            values.update(C(i * problem.J + j), float(u[d] + st.latency_m[j]))


@jit
def _block_cost(u, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k):
    """A block's cost at ``u`` (w (d + 1),): each round's arrivals (:func:`~fgslam.backend.init.fit_cost`,
    arrivals ``bounds[t]:bounds[t + 1]`` of round t) plus the block's Gaussian prior."""
    n = p_off_m.shape[1] + 1
    none = np.zeros((n, n))
    cost = 0.0
    for t in range(bounds.shape[0] - 1):
        a, e = bounds[t], bounds[t + 1]
        ut = u[t * n:(t + 1) * n].copy()
        cost += fit_cost(ut, ut, none, p_off_m[a:e], z_m[a:e], s_m[a:e], sigma_m[a:e], kernel, k, 1.0)
    e = u - u0
    return cost + 0.5 * (e @ (prior @ e))


@jit
def _round_fit(u, t, u0, prior, p_off_m, z_m, s_m, sigma_m, kernel, k, leave_out=-1):
    """Round t of the block ``u`` fitted by IRLS (:func:`~fgslam.backend.init.irls_fit`) under its prior given
    the others (the block's Gaussian conditioned on their values), optionally without its arrival
    ``leave_out``; in place."""
    n = p_off_m.shape[1] + 1
    lo, hi = t * n, (t + 1) * n
    p_rr = np.ascontiguousarray(prior[lo:hi, lo:hi])
    mean = u0[lo:hi].copy()
    if prior.shape[0] > n:  # the others' pull: p_rr (mean - u0) = -p_ro (u_o - u0_o); a free offset (no clock
        # factor) has a zero row in both, which the tiny ridge leaves at 0
        other = u - u0
        other[lo:hi] = 0.0
        ridge = 1e-12 * max(1.0, np.abs(p_rr).max()) * np.eye(n)
        mean -= np.linalg.solve(p_rr + ridge, np.ascontiguousarray(prior[lo:hi, :]) @ other)
    keep = np.arange(z_m.shape[0]) != leave_out
    u[lo:hi] = irls_fit(u[lo:hi].copy(), mean, p_rr, p_off_m[keep], z_m[keep], s_m[keep], sigma_m[keep], kernel,
                        k, 1.0, False, 0, POLISH_ITERATIONS, POLISH_TOL_M)


@jit
def _block_fit(u, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k):
    """The block from ``u`` to an optimum of its sub-problem: its rounds fitted in turn until none moves more
    than ``POLISH_TOL_M`` (at most ``POLISH_SWEEPS`` sweeps); a copy."""
    u = u.copy()
    w = bounds.shape[0] - 1
    for _ in range(POLISH_SWEEPS):
        before = u.copy()
        for t in range(w):
            a, e = bounds[t], bounds[t + 1]
            _round_fit(u, t, u0, prior, p_off_m[a:e], z_m[a:e], s_m[a:e], sigma_m[a:e], kernel, k)
        if w == 1 or np.abs(u - before).max() < POLISH_TOL_M:
            break
    return u


@jit
def _polish_block(u, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k):
    """A block's sub-problem from every start; the best fit (w (d + 1),) and how much it lowers the cost.

    Starts: the current value ``u``, the prior's mean ``u0``, and for each round
    and each of its arrivals, that round's fit without the arrival (the others at
    ``u``). Arrival m has the sigma ``sigma_m[m]`` and the kernel ``kernel`` (0 none,
    1 Huber, 2 Cauchy) of width ``k`` sigmas, as in the graph.
    """
    cost_u = _block_cost(u, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k)
    best, best_cost = u.copy(), cost_u
    w = bounds.shape[0] - 1
    n_starts = 2 + bounds[w]
    for start in range(n_starts):
        if start == 0:
            x = u.copy()
        elif start == 1:
            x = u0.copy()
        else:
            m = start - 2
            t = 0
            while bounds[t + 1] <= m:
                t += 1
            a, e = bounds[t], bounds[t + 1]
            x = u.copy()
            _round_fit(x, t, u0, prior, p_off_m[a:e], z_m[a:e], s_m[a:e], sigma_m[a:e], kernel, k, m - a)
        x = _block_fit(x, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k)
        cost = _block_cost(x, u0, prior, p_off_m, z_m, s_m, sigma_m, bounds, kernel, k)
        if cost < best_cost:
            best, best_cost = x, cost
    return best, cost_u - best_cost
