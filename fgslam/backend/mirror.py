"""Mirror check: a speaker on the wrong side of the microphone's path.

Ranges from a path that stays near a plane (3D) or a line (2D) fit a speaker
and its mirror image across that plane equally well; only the path's small
excursions out of it tell the two apart. The initial window is often too flat
to decide (the 3D hall's first 15 s: 4 cm height spread), so the ring search
may start a speaker on the wrong side, and the least-squares solve cannot
cross the plane: in the 3D hall a speaker 2.6 m above the floor ended 0.7 m
below it, 3.4 m from the truth. Once the solved path spans more of the room,
each unknown speaker's mirror side is tried where the path is flat (its
smallest spread below ``FLAT_RATIO`` of its largest; a 2D loop never is):

1. with the path fixed, the speaker's arrivals are refitted from its mirror
   image (cheap); a fit that comes back to the same point ends the check for
   that speaker. The refit cannot decide: the solved path has adapted to the
   speaker where it is (on an exactly flat path, where both sides are equal,
   it favoured the current side by 200 range variances, and iSAM2's path at
   the finish the wrong one by 130; for a speaker itself 2.6 m off, on the
   wrong side, it favoured that side by 2300); it only orders the candidates;
2. the whole graph is solved again from the mirror side, and the speaker moves
   when that optimum is decisively lower; within that margin either way, and
   more than ``AMBIGUOUS_M`` apart, the speaker is *ambiguous*: its side of the
   path is a guess, reported, unless ``[graph] speaker_side`` (3D) puts it
   "above" or "below" the plane.
"""

from __future__ import annotations

import logging
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import D, L

from fgslam.backend.graph import Problem, State
from fgslam.backend.init import refine_ring, sensor_positions
from fgslam.errors import SolverError

log = logging.getLogger(__name__)

#: a speaker moves to its mirror side when the graph's optimum there is lower by this many range variances
#: (chi-square; a decisive likelihood ratio; on an exactly flat path both sides are equal)
MIN_GAIN_SIGMA2 = 25.0
#: the check runs where the path's smallest spread (standard deviation across its best-fitting plane or line)
#: is below this share of its largest: the 3D hall 0.06, synthetic 3D loops 0.05-0.12, 2D loops 0.37-0.74 (the
#: elongated path of 2d-5spk-noodo 0.22)
FLAT_RATIO = 0.25
#: two equally good sides closer than this are not reported as ambiguous (a speaker near the path's plane)
AMBIGUOUS_M = 0.1
#: ``[graph] speaker_side`` needs a horizontal plane: the z component of its normal at least this
VERTICAL_NORMAL = 0.5
#: the exploratory solves (each side's optimum) stop this close to it: the comparison is of optima metres
#: apart, and a millimetre cost 3D online 1.7 s of one update at the first check
EXPLORE_CONVERGED_M = 0.01
#: arrivals per speaker the path-fixed refit uses at most (evenly spread over the rounds): it decides between
#: two points metres apart, and at an hour of rounds the refits would cost 0.1 s
MAX_ARRIVALS = 3000
#: residuals are truncated at this many of the speaker's range sigmas (echoes get no say)
TRUNCATE_SIGMA = 3.0


def plane(p_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best-fitting hyperplane (3D: plane, 2D: line) of the points ``p_m`` (n, d): centre (d,) m, unit normal (d,)
    (pointing to +z in 3D)."""
    centre = p_m.mean(0)
    normal = np.linalg.svd(p_m - centre, full_matrices=False)[2][-1]
    return centre, (-normal if normal[-1] < 0 else normal)


def reflect(s_m: np.ndarray, p_m: np.ndarray) -> np.ndarray:
    """``s_m`` (d,) mirrored across the best-fitting hyperplane of the points ``p_m`` (n, d) (:func:`plane`)."""
    return _reflect(s_m, *plane(p_m))


def _reflect(s_m: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    return s_m - 2.0 * ((s_m - centre) @ normal) * normal


def flatness(path_m: np.ndarray) -> float:
    """The points ``path_m`` (n, d): their smallest spread over their largest (0: on a plane)."""
    spread = np.linalg.svd(path_m - path_m.mean(0), compute_uv=False)
    return float(spread[-1] / spread[0])


def flat(path_m: np.ndarray) -> bool:
    """Whether the points ``path_m`` (n, d) lie near a plane: smallest spread below ``FLAT_RATIO`` of the largest."""
    ratio = flatness(path_m)
    log.debug("mirror check: the path's spread across its plane is %.3f of its largest", ratio)
    return ratio <= FLAT_RATIO


def clearly_not_flat(problem: Problem, st: State, n: int) -> bool:
    """Is the path of rounds [0, n) in ``st`` far from flat (``FLAT_RATIO`` x 1.5)? Then there is no mirror image
    to check, whatever the last millimetres of smoothing (a cheap test before reading the whole estimate)."""
    return flatness(_path(problem, st, n)) > 1.5 * FLAT_RATIO


def mirror_candidates(problem: Problem, st: State, n: int, centre: np.ndarray, normal: np.ndarray
                      ) -> list[tuple[float, int, np.ndarray, float]]:
    """Step 1: unknown speakers whose mirror side is worth a solve, path of rounds [0, n) fixed, best first.

    Each active speaker without a known position is refitted (robust, path and
    per-round offsets of ``st`` fixed, its latency free where it is estimated)
    from where it is and from its mirror image across the path's plane
    (``centre``, ``normal``: :func:`plane`). Returns (gain: how much lower the
    mirror fit's truncated squared residuals are, in the speaker's range
    variances; speaker; mirror fit position (d,) m; its latency m) where the
    mirror fit is another point, highest gain first.
    """
    r = problem.rounds
    m_all = problem.used_arrivals(n)
    out = []
    for j in np.nonzero(problem.active & ~problem.known)[0]:
        m = m_all[r.speaker[m_all] == j]
        if len(m) < problem.cfg.min_speaker_arrivals:
            continue
        m = m[::-(-len(m) // MAX_ARRIVALS)]
        p = sensor_positions(problem, st, m)
        z = r.range_m[m] - st.bias_m[r.round_idx[m]]
        if problem.latency_free[j]:
            basis = np.ones((len(m), 1))  # the latency, fitted with the position
        else:
            z = z - st.latency_m[j]
            basis = np.zeros((len(m), 0))
        sigma = problem.speaker_sigma_m[j]
        h = TRUNCATE_SIGMA * sigma
        box = np.full(problem.d, np.inf)
        here = refine_ring(p, z, basis, st.speakers_m[j], h, -box, box)
        there = refine_ring(p, z, basis, _reflect(st.speakers_m[j], centre, normal), h, -box, box)
        gain = (here[2] - there[2]) / sigma ** 2
        log.debug("mirror check of '%s' on %d rounds: %s (mirror fit %s), path-fixed gain %.1f",
                  problem.ds.speakers[j].id, n, np.round(here[0], 3), np.round(there[0], 3), gain)
        if np.linalg.norm(there[0] - here[0]) > h:
            latency_m = float(there[1][0]) if problem.latency_free[j] else float(st.latency_m[j])
            out.append((gain, int(j), there[0], latency_m))
    return sorted(out, key=lambda c: -c[0])


def resolve_mirrors(problem: Problem, st: State, n: int, values: gtsam.Values,
                    solve: Callable[[gtsam.Values], gtsam.Values], error: Callable[[gtsam.Values], float],
                    optimal: bool = True, min_path_gain: float = -np.inf) -> tuple[gtsam.Values, list[int], list[int]]:
    """Move speakers to the mirror side of the path where the arrivals say so (module docstring).

    Parameters
    ----------
    problem : Problem
        The measurements and model.
    st : State
        The estimate of rounds [0, n) that ``values`` holds.
    n : int
        Rounds [0, n) are checked.
    values : gtsam.Values
        The solution the check starts from (every speaker segment's variable is moved with its speaker).
    solve : callable
        Values -> the optimum of the graph from there (the solver's own LM); a ``SolverError`` skips the
        candidate.
    error : callable
        Values -> the graph's error (half the sum of the robust kernels of the whitened residuals: a
        chi-square where the residuals are inliers).
    optimal : bool
        ``values`` is the graph's optimum; otherwise it is solved first where
        there is a candidate, so that both sides are compared at their optima.
    min_path_gain : float
        Candidates whose path-fixed refit (step 1) is worse than this many
        range variances are not solved (a cheap check while tracking; the
        finish and the batch try every candidate).

    Returns
    -------
    values : gtsam.Values
        ``values`` (the same object when no candidate was solved), or the
        optimum it was compared at, or that with the moved speakers on their
        mirror side.
    moved, ambiguous : list of int
        The speakers now on their mirror side; those whose side the arrivals do not decide.
    """
    path = _path(problem, st, n)
    if not flat(path):
        return values, [], []
    centre, normal = plane(path)
    candidates = [(j, pos_m, latency_m) for gain, j, pos_m, latency_m
                  in mirror_candidates(problem, st, n, centre, normal) if gain >= min_path_gain]
    if not candidates:
        return values, [], []
    try:
        best = values if optimal else solve(values)
    except SolverError as exc:
        log.info("mirror check not solvable (%s); skipped", exc)
        return values, [], []
    best_err = error(best)
    ambiguous = []
    side = {"above": 1.0, "below": -1.0}.get(problem.cfg.speaker_side) if problem.d == 3 else None
    if side is not None and abs(normal[2]) < VERTICAL_NORMAL:
        log.warning("[graph] speaker_side = %r ignored: the path's plane is not horizontal (normal %s)",
                    problem.cfg.speaker_side, np.round(normal, 2))
        side = None
    for j, pos_m, latency_m in candidates:
        here_m = _speaker(best, problem, j)
        if np.linalg.norm(here_m - pos_m) < np.linalg.norm(here_m - st.speakers_m[j]):
            continue  # solving ``values`` already took it across
        try:
            cand = solve(_with_speaker(best, problem, j, pos_m, latency_m))
        except SolverError as exc:
            log.info("mirror side of '%s' not solvable (%s); it stays", problem.ds.speakers[j].id, exc)
            continue
        at_m = _speaker(cand, problem, j)
        if np.linalg.norm(at_m - pos_m) > np.linalg.norm(at_m - here_m):
            continue  # the solve went back across: one solution
        gain = 2.0 * (best_err - error(cand))
        log.debug("mirror side of '%s': graph optimum lower by %.1f range variances",
                  problem.ds.speakers[j].id, gain)
        undecided = abs(gain) <= MIN_GAIN_SIGMA2 and np.linalg.norm(at_m - here_m) > AMBIGUOUS_M
        wrong_side = side is not None and side * ((here_m - centre) @ normal) < 0 < side * ((at_m - centre) @ normal)
        if undecided and wrong_side:
            log.info("speaker '%s': its side of the path's plane from [graph] speaker_side = %r",
                     problem.ds.speakers[j].id, problem.cfg.speaker_side)
            best, best_err = cand, error(cand)
        elif gain > MIN_GAIN_SIGMA2:
            best, best_err = cand, error(cand)
        elif undecided and (side is None or side * ((here_m - centre) @ normal) < 0):
            ambiguous.append(j)  # (with a side: both optima on the wrong side of the whole path's plane)
    moved = []
    for j, pos_m, _ in candidates:
        now_m = _speaker(best, problem, j)
        if np.linalg.norm(now_m - pos_m) < np.linalg.norm(now_m - st.speakers_m[j]):
            log.info("speaker '%s': moved to the mirror side of the path, %s -> %s m", problem.ds.speakers[j].id,
                     np.round(st.speakers_m[j], 3), np.round(now_m, 3))
            moved.append(j)
    return best, moved, ambiguous


def _path(problem: Problem, st: State, n: int) -> np.ndarray:
    """Microphone positions at the arrivals of rounds [0, n), at most ``MAX_ARRIVALS`` evenly spread, (m, d) m."""
    m = problem.used_arrivals(n)
    return sensor_positions(problem, st, m[::-(-len(m) // MAX_ARRIVALS)])


def _speaker(values: gtsam.Values, problem: Problem, j: int) -> np.ndarray:
    """Speaker ``j``'s position in ``values``, (d,) m."""
    return np.asarray(values.atPoint2(L(j)) if problem.d == 2 else values.atPoint3(L(j)))


def _with_speaker(values: gtsam.Values, problem: Problem, j: int, pos_m: np.ndarray, latency_m: float
                  ) -> gtsam.Values:
    """A copy of ``values`` with speaker ``j`` at ``pos_m`` with latency ``latency_m``.

    Every speaker segment's L and D of ``j`` move, and with its latency
    estimated the per-round combined offsets C = B + D shift with D (their
    links are exact: a candidate with the old C started 1e8 off the optimum).
    """
    out = gtsam.Values(values)
    shift_m = latency_m - values.atDouble(D(j)) if values.exists(D(j)) else 0.0
    for key in out.keys():
        sym = gtsam.Symbol(key)
        if sym.index() % problem.J != j:
            continue
        c = chr(sym.chr())
        if c == "l":
            out.update(key, np.asarray(pos_m, dtype=float))
        elif c == "d":
            out.update(key, float(latency_m))
        elif c == "c":
            out.update(key, out.atDouble(key) + shift_m)
    return out


def warn_ambiguous(problem: Problem, ambiguous: list[int], info: dict) -> None:
    """Log the speakers ``resolve_mirrors`` found ambiguous, once, and list their ids in ``info``."""
    ids = [problem.ds.speakers[j].id for j in ambiguous]
    info["mirror_ambiguous"] = ids
    for sid in ids:
        log.warning("speaker '%s': its mirror image through the plane of the path fits the arrivals as well; "
                    "its side of that plane is a guess (only a path that leaves the plane can tell, or "
                    "[graph] speaker_side = \"above\" / \"below\" in 3D)", sid)
