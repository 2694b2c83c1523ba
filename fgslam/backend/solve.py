"""The round-model backends: batch Levenberg-Marquardt and incremental iSAM2.

Both read the dataset's arrivals (and odometry), initialise without ground
truth (:mod:`fgslam.backend.init`), solve the factor graph of
:mod:`fgslam.backend.graph` and return an :class:`~fgslam.estimate.Estimate`
in the map frame with marginal speaker sigmas.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from tqdm import tqdm

from fgslam.backend.graph import OUTLIER_SIGMAS, GraphConfig, Problem, State, detour_ran_off, position_sigma_m
from fgslam.backend.init import InitConfig, initialize_window, propagate
from fgslam.backend.isam2 import (CONVERGED_M, Isam2Config, Isam2Tracker, bootstrap_window, refit_model,
                                  refit_passes)
from fgslam.backend.measurements import build_rounds
from fgslam.backend.mirror import EXPLORE_CONVERGED_M, resolve_mirrors, warn_ambiguous
from fgslam.backend.optimize import levenberg_marquardt
from fgslam.backend.polish import polish_rounds
from fgslam.errors import SolverError
from fgslam.estimate import Estimate
from fgslam.tools.dataset import Dataset

log = logging.getLogger(__name__)


#: config sections of the round-model backends: name -> dataclass
SECTIONS = {"graph": GraphConfig, "init": InitConfig, "isam2": Isam2Config}


def _sections(config: dict[str, Any]) -> tuple[GraphConfig, InitConfig, Isam2Config]:
    return (config.get("graph") or GraphConfig(), config.get("init") or InitConfig(),
            config.get("isam2") or Isam2Config())


def make_problem(ds: Dataset, gcfg: GraphConfig) -> Problem:
    """Measurements and model decisions of ``ds``; refuses unsolvable inputs with the reason."""
    rounds = build_rounds(ds, use_odometry=gcfg.use_odometry)
    problem = Problem(ds, rounds, gcfg)
    problem.check_solvable()
    return problem


def solve_batch(ds: Dataset, config: dict[str, Any]) -> Estimate:
    """Map the speakers and track the microphone over the whole recording with one batch LM solve.

    Parameters
    ----------
    ds : Dataset
        Needs ``arrivals`` (run the frontend first for audio-only datasets).
    config : dict
        Sections ``"graph"`` (:class:`GraphConfig`), ``"init"`` (:class:`InitConfig`); missing ones default.
    """
    gcfg, icfg, _ = _sections(config)
    t0 = time.perf_counter()
    problem = make_problem(ds, gcfg)
    st, n = initialize_window(problem, icfg)
    st = propagate(problem, st, n, icfg)
    t_init = time.perf_counter() - t0
    K = len(problem.rounds)
    # one graph over every round, solved from the propagated initial values
    t1 = time.perf_counter()
    values = problem.values(st, 0, K, True)
    ordering = round_ordering(problem, values)
    t_build = time.perf_counter() - t1
    t2 = time.perf_counter()
    graph, result, final, info = batch_refine(problem, st, values, gcfg, ordering)
    t_graphs = info.pop("build_s")
    t_solve = time.perf_counter() - t2 - t_graphs
    t3 = time.perf_counter()
    marg = marginals(problem, graph, result, K, ordering)
    info.update({"backend": "batch", "init_s": t_init, "build_s": t_build + t_graphs, "solve_s": t_solve,
                 "marginals_s": time.perf_counter() - t3, "window_rounds": n})
    return estimate_from_state(problem, final, marg, info)


def batch_refine(problem: Problem, frame: State, values: gtsam.Values, gcfg: GraphConfig,
                 ordering: gtsam.Ordering | None = None
                 ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, State, dict]:
    """The batch solve of every round from ``values``: LM, then the noise refit and solve again.

    ``frame`` is the state whose first pose fixes the gauge (:meth:`Problem.frame_factors`).
    After the first solve, a speaker that a flat path left on its mirror side is
    moved across (:func:`~fgslam.backend.mirror.resolve_mirrors`: LM from the
    mirror side, then LM to convergence; ``info["mirror_moves"]``); speakers
    whose side the arrivals do not decide are named in
    ``info["mirror_ambiguous"]`` (and a warning). With the Cauchy kernel and echoes
    in the far tails (:meth:`Problem.huber_detour`) LM then runs with the Huber
    kernel and with Cauchy again (``info["huber_detour"]``), so that solves from
    different starts end in the same optimum; without odometry the within-round
    motion is first taken from the solution (the refit's pass 0, and LM), as the
    iSAM2 finish does: a detour with each solver's own stale motion gave the two
    Huber optima different models (docs/backend.md, "Three seeds per case"). Then
    (:func:`~fgslam.backend.isam2.refit_model`), without
    odometry the motion within each round is first taken from the solved track
    (constant velocity) and LM runs again; then each speaker's range sigma is
    refitted from the residuals and the late-side kernel's weights are fitted
    (:meth:`Problem.fit_late_weights`); when that changes the model, LM runs
    again (with the motion from the track); then up to ``LATE_PASSES`` more
    reweightings, each with LM. Without odometry, before each fit of the noise model and at the end, every
    round (and pair of neighbours) is re-solved alone from several starts and LM runs from there where any
    moved (:func:`~fgslam.backend.polish.polish_rounds`, ``info["polished_rounds"]``), at the same places as
    the iSAM2 finish, so that both end in the same optimum. Every LM call iterates to convergence
    (``CONVERGED_M``). Returns the final graph, the solution, it as a :class:`State`, and the LM info
    (with ``build_s``, the time spent building graphs).
    """
    K = len(problem.rounds)
    final = frame  # the weak priors of a retry sit at the latest solution

    def lm(g: gtsam.NonlinearFactorGraph, start: gtsam.Values, what: str = "batch solve",
           converged_m: float = CONVERGED_M) -> tuple[gtsam.Values, dict]:
        return levenberg_marquardt(g, start, gcfg.max_iterations, gcfg.relative_tol,
                                   lambda: problem.weak_priors(final, K, 10.0), what, ordering, converged_m)

    def again(g: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> tuple[gtsam.Values, State]:
        result, more = lm(g, start)
        info["iterations"] += more["iterations"]
        info["error_final"] = more["error_final"]
        return result, problem.state(result, K, frame)

    tb = time.perf_counter()
    graph = problem.batch_graph(frame, K)
    t_build = time.perf_counter() - tb
    result, info = lm(graph, values)
    info["polished_rounds"] = 0
    final = problem.state(result, K, frame)
    # a speaker on the wrong side of a flat path: the graph solved again from its mirror side
    result, moved, ambiguous = resolve_mirrors(
        problem, final, K, result, lambda v: lm(graph, v, "batch solve (mirror side)", EXPLORE_CONVERGED_M)[0],
        graph.error)
    warn_ambiguous(problem, ambiguous, info)
    info["mirror_moves"] = len(moved)
    if moved:  # the mirror side's solve stopped at 1 cm: on to the optimum
        result, final = again(graph, result)

    def polish() -> None:
        # without odometry single rounds (or two neighbours) have near-tie optima: each re-solved alone from
        # several starts, the lowest kept, then LM of every factor from there (the iSAM2 finish does the same)
        nonlocal result, final
        polished, moved = polish_rounds(problem, graph, result, K)
        info["polished_rounds"] += len(moved)
        if moved:
            result, final = again(graph, polished)

    def refit(p: int) -> bool:
        # pass p of the model refit at the (polished) solution (without odometry pass 0 is the motion within
        # each round from the solved track, constant velocity; then per-speaker noise from the residuals (first
        # fit), the late-side kernel's weights); when the model changed, the graph built anew and solved again
        nonlocal graph, result, final, t_build
        if p >= int(not problem.has_odometry):  # before each fit of the noise model (not the motion pass)
            polish()
        if not refit_model(problem, final, None, p):
            return False
        problem.velocity_offsets(final, 0, K)
        tb = time.perf_counter()
        graph = problem.batch_graph(frame, K)
        t_build += time.perf_counter() - tb
        result, final = again(graph, result)
        return True

    detour = problem.huber_detour(final)
    rejected = False
    first = int(detour and not problem.has_odometry)
    if first:
        refit(0)  # the within-round motion from this solution before the detour, as the iSAM2 finish does
    if detour:
        # through the Huber optimum, then back to Cauchy: with echoes in the far tails the redescending kernel
        # has a local minimum wherever an echo's weight can go either way, and which one LM ends in depends on
        # where it started (the initial track here, iSAM2's estimate in the online polish: 10.7-10.8 mm apart
        # at one round of the 10-minute recording); from Huber's optimum they end in the same one
        # (docs/backend.md, "Solvers"). Not first: from the initial track, Huber's pull of far-off speakers
        # on the whole path left four speakers of a 3D seed metres off
        log.info("echoes beyond %g sigma: the batch solve passes through the Huber optimum", OUTLIER_SIGMAS)
        tb = time.perf_counter()
        huber = problem.batch_graph(frame, K, huber=True)
        t_build += time.perf_counter() - tb
        before, final_before, error_before = result, final, graph.error(result)
        result, _ = again(huber, result)
        result, final = again(graph, result)
        rejected = detour_ran_off(error_before, graph.error(result))
        if rejected:
            result, final, info["error_final"] = before, final_before, error_before
    info["huber_detour"] = detour
    info["huber_detour_rejected"] = rejected
    for p in range(first, refit_passes(problem)):
        if not refit(p):
            break  # (the model stayed: the solution is the polished one)
    else:
        polish()
    info["build_s"] = t_build
    return graph, result, final, info


def solve_isam2(ds: Dataset, config: dict[str, Any]) -> Estimate:
    """Map and track round by round with iSAM2: a batch bootstrap, then one update per round.

    Parameters
    ----------
    config : dict
        Sections ``"graph"``, ``"init"``, ``"isam2"`` (:class:`Isam2Config`; ``lag_s > 0``: fixed-lag smoother).
    """
    gcfg, icfg, acfg = _sections(config)
    t0 = time.perf_counter()
    problem = make_problem(ds, gcfg)
    st, n = bootstrap_window(problem, icfg, acfg)
    K = len(problem.rounds)
    t_init = time.perf_counter() - t0
    # bootstrap: the first rounds as one batch problem, then one iSAM2 update per round
    tracker = Isam2Tracker(problem, gcfg, icfg, acfg)
    tracker.bootstrap(st, n)
    steps = range(n, K)
    for i in (tqdm(steps, desc="iSAM2", unit="round", leave=False) if acfg.progress else steps):
        tracker.add_round(i)
    # final iterations: the incremental thresholds leave weakly observed directions slightly behind
    result = tracker.finish()
    final = problem.state(result, K, tracker.st)
    info = {"backend": "isam2", "init_s": t_init, **tracker.info(),
            "error_final": tracker.graph_all.error(result)}
    if gcfg.pose_covariance:
        if acfg.lag_s > 0:
            log.warning("[graph] pose_covariance: iSAM2 gives pose sigmas only without a lag ([isam2] lag_s = 0)")
        else:
            info["pose_sigma_m"] = tracker.pose_sigmas()
    return estimate_from_state(problem, final, tracker.speaker_sigmas(), info)


def round_ordering(problem: Problem, values: gtsam.Values) -> gtsam.Ordering:
    """Elimination ordering: the rounds in time order (pose, offset, combined offsets), then the globals.

    The graph is a chain of rounds that all see the same few speakers, so this
    ordering keeps every separator to the next round and the globals, and the
    speakers end in the root clique (their marginals are then cheap). COLAMD
    finds the same fill but costs 0.9 s per LM call at 10k rounds.
    """
    def rank(key: int) -> tuple:
        sym = gtsam.Symbol(key)
        c, idx = chr(sym.chr()), sym.index()
        if c in "xbc":
            return 0, idx // problem.J if c == "c" else idx, "xbc".index(c), idx
        return 1, 0, 0, key

    ordering = gtsam.Ordering()
    for key in sorted(values.keys(), key=rank):
        ordering.push_back(key)
    return ordering


def marginals(problem: Problem, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, K: int,
               ordering: gtsam.Ordering) -> dict:
    """Marginal sigmas of the speakers (and with ``pose_covariance`` of the poses) at ``result``."""
    def eliminate(g: gtsam.NonlinearFactorGraph):
        if problem.cfg.pose_covariance:
            return gtsam.Marginals(g, result)
        # speakers only: one elimination in the round ordering leaves them in the root clique
        return g.linearize(result).eliminateMultifrontal(ordering)

    out: dict = {}
    try:
        bayes = eliminate(graph)
    except RuntimeError as exc:
        # some variable is not fixed by the data: its marginal under weak priors shows which
        log.warning("indeterminate at the solution (%s); marginals under weak priors",
                    " ".join(str(exc).split())[:90])
        g = gtsam.NonlinearFactorGraph(graph)
        g.push_back(problem.weak_priors(problem.state(result, K), K, 10.0))
        try:
            bayes = eliminate(g)
        except RuntimeError:
            return out
    for j in np.nonzero(problem.active)[0]:
        out[int(j)] = np.sqrt(np.diag(bayes.marginalCovariance(L(int(j)))))
    if problem.cfg.pose_covariance:
        at = result.atPose3 if problem.d == 3 else result.atPose2
        out["poses"] = [position_sigma_m(at(X(i)), bayes.marginalCovariance(X(i))) for i in range(K)]
    return out


def estimate_from_state(problem: Problem, st: State, marg: dict, info: dict) -> Estimate:
    ds, r = problem.ds, problem.rounds
    c = ds.speed_of_sound_mps
    res = problem.residuals(st)
    ids = ds.speaker_ids
    speakers = {ids[j]: st.speakers_m[j].copy() for j in np.nonzero(problem.active)[0]}
    # a speaker the data do not fix (huge marginal sigma, or none at all) is reported as unmapped
    unmapped = [ids[j] for j in np.nonzero(problem.active)[0]
                if (j in marg and np.max(marg[j]) > problem.cfg.max_speaker_sigma_m)
                or (marg and j not in marg)]
    for sid in unmapped:
        log.warning("speaker '%s': not determined by the data (marginal sigma above %.2f m), not mapped",
                    sid, problem.cfg.max_speaker_sigma_m)
        speakers.pop(sid)
        marg.pop(ids.index(sid), None)
    info["unmapped_speakers"] = unmapped + [ids[j] for j in np.nonzero(~problem.active)[0]]
    if not all(np.isfinite(p).all() for p in speakers.values()):
        raise SolverError("the solution has non-finite speaker positions")
    # emission clock: offset and drift of the estimated per-round offsets (recording clock)
    period, first = ds.emission.period_s, ds.emission.first_s or 0.0
    t_nom = first + period * r.k
    coef = np.polyfit(t_nom, st.bias_m / c, 1) if len(r) >= 2 else np.array([0.0, st.bias_m[0] / c])
    info.update({
        "n_rounds": len(r), "n_arrivals": int(len(problem.m_idx)), "clock": problem.clock,
        "reference_speaker": ids[problem.ref],
        "residual_rms_m": float(np.sqrt(np.mean(res ** 2))),
        "residual_median_abs_m": float(np.median(np.abs(res))),
        "outlier_fraction": problem.outlier_share(st, k=3.0, res=res),  # 3 sigma of each arrival's own model
        "clock_offset_s": float(coef[1]), "clock_drift_ppm": float(coef[0] * 1e6),
        "latency_s": {ids[j]: float(st.latency_m[j] / c) for j in np.nonzero(problem.latency_free)[0]},
    })
    if "poses" in marg:
        info["pose_sigma_m"] = marg.pop("poses")
    return Estimate(t_s=r.t_s.copy(), position_m=st.position_m, yaw_rad=st.yaw_rad, speakers=speakers,
                    speaker_sigma_m={ids[j]: s for j, s in marg.items()}, info=info)
