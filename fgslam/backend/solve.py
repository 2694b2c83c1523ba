"""The round-model backends: batch Levenberg-Marquardt and incremental iSAM2.

Both read the dataset's arrivals (and odometry), initialise without ground
truth (:mod:`fgslam.backend.init`), solve the factor graph of
:mod:`fgslam.backend.graph` and return an :class:`~fgslam.estimate.Estimate`
in the map frame with marginal speaker sigmas.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, X
from tqdm import tqdm

from fgslam.backend.graph import GraphConfig, Problem, State
from fgslam.backend.init import InitConfig, initialize_window, propagate
from fgslam.backend.measurements import build_rounds, rotation
from fgslam.backend.optimize import levenberg_marquardt
from fgslam.errors import ConfigError, SolverError
from fgslam.estimate import Estimate
from fgslam.tools.dataset import Dataset

log = logging.getLogger(__name__)


@dataclass
class Isam2Config:
    """Section ``[isam2]``: the incremental solver (one update per round after a batch bootstrap)."""

    bootstrap_rounds: int = 0
    relinearize_threshold: float = 0.01
    relinearize_threshold_rad: float = 0.05
    relinearize_threshold_global: float = 0.05
    relinearize_skip: int = 1
    final_iterations: int = 3
    final_relinearizations: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if (self.bootstrap_rounds < 0 or self.relinearize_skip < 1 or self.final_iterations < 0
                or self.final_relinearizations < 0):
            raise ConfigError("[isam2] bootstrap_rounds and final_iterations must be >= 0, relinearize_skip >= 1")
        for name in ("relinearize_threshold", "relinearize_threshold_rad", "relinearize_threshold_global"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"[isam2] {name} = {getattr(self, name)!r}, expected > 0")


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
    graph = problem.round_factors(0, K)
    graph.push_back(problem.frame_factors("map", st))
    values = problem.values(st, 0, K, True)
    t_build = time.perf_counter() - t1
    t2 = time.perf_counter()
    result, info = levenberg_marquardt(graph, values, gcfg.max_iterations, gcfg.relative_tol,
                                       lambda: problem.weak_priors(st, K, 10.0), "batch solve")
    final = problem.state(result, K, st)
    if not problem.has_odometry:
        # the motion within each round from the solved track (constant velocity), then solve again
        problem.velocity_offsets(final, 0, K)
        graph = problem.round_factors(0, K)
        graph.push_back(problem.frame_factors("map", st))
        result, info2 = levenberg_marquardt(graph, result, gcfg.max_iterations, gcfg.relative_tol,
                                            lambda: problem.weak_priors(final, K, 10.0), "batch solve")
        info["iterations"] += info2["iterations"]
        info["error_final"] = info2["error_final"]
        final = problem.state(result, K, st)
    t_solve = time.perf_counter() - t2
    marg = _marginals(problem, graph, result, K)
    info.update({"backend": "batch", "init_s": t_init, "build_s": t_build, "solve_s": t_solve,
                 "window_rounds": n})
    return estimate_from_state(problem, final, marg, info)


def solve_isam2(ds: Dataset, config: dict[str, Any]) -> Estimate:
    """Map and track round by round with iSAM2: a batch bootstrap, then one update per round.

    Parameters
    ----------
    config : dict
        Sections ``"graph"``, ``"init"``, ``"isam2"`` (:class:`Isam2Config`).
    """
    gcfg, icfg, acfg = _sections(config)
    t0 = time.perf_counter()
    problem = make_problem(ds, gcfg)
    st, n = initialize_window(problem, icfg)
    K = len(problem.rounds)
    if acfg.bootstrap_rounds > n:
        m = min(K, acfg.bootstrap_rounds)
        st = propagate(problem, st, n, icfg, m)
        n = m
    t_init = time.perf_counter() - t0
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_thresholds(problem.d, acfg))
    params.relinearizeSkip = acfg.relinearize_skip
    # bootstrap: the first rounds as one batch problem
    graph_all = problem.round_factors(0, n)
    graph_all.push_back(problem.frame_factors("map", st))
    values = problem.values(st, 0, n, True)
    if n > 0:  # the window again with the configured kernel (the initial windows use Huber)
        values, _ = levenberg_marquardt(graph_all, values, gcfg.max_iterations, gcfg.relative_tol,
                                        lambda: problem.weak_priors(st, n, 10.0), "iSAM2 bootstrap")
    isam = start_isam2(params, graph_all, values, lambda: problem.weak_priors(st, n, 10.0))
    update_ms: list[float] = []
    predict_ms: list[float] = []
    rebootstraps = 0
    one = InitConfig(**{**icfg.__dict__, "block_rounds": 1})
    steps = range(n, K)
    for i in (tqdm(steps, desc="iSAM2", unit="round", leave=False) if acfg.progress else steps):
        # predict round i from the latest estimate (odometry or constant velocity, then local multilateration)
        tp = time.perf_counter()
        st = propagate(problem, st, i, one, i + 1)
        problem.velocity_offsets(st, i, i + 1)
        g = problem.round_factors(i, i + 1)
        v = problem.values(st, i, i + 1, False)
        predict_ms.append(1e3 * (time.perf_counter() - tp))
        tu = time.perf_counter()
        try:
            isam.update(g, v)
        except RuntimeError as exc:
            # indeterminate or diverged: re-bootstrap from a batch solve of everything so far
            rebootstraps += 1
            log.warning("iSAM2 update of round %d failed (%s); re-bootstrapping with a batch solve", i,
                        " ".join(str(exc).split())[:100])
            graph_all.push_back(g)
            cur = isam.calculateEstimate()
            for key in v.keys():
                if not cur.exists(key):  # a failed update may already hold some of the new variables
                    cur.insert(key, v.atPose2(key) if problem.d == 2 and gtsam.Symbol(key).chr() == ord("x")
                               else v.atPose3(key) if gtsam.Symbol(key).chr() == ord("x") else v.atDouble(key))
            cur, _ = levenberg_marquardt(graph_all, cur, gcfg.max_iterations, gcfg.relative_tol,
                                         lambda: problem.weak_priors(problem.state(cur, i + 1, st), i + 1, 10.0),
                                         "iSAM2 re-bootstrap")
            isam = start_isam2(params, graph_all, cur,
                                lambda: problem.weak_priors(problem.state(cur, i + 1, st), i + 1, 10.0))
        else:
            graph_all.push_back(g)
        update_ms.append(1e3 * (time.perf_counter() - tu))
        # keep the latest pose and offset for the next prediction
        read_round(problem, isam, st, i)
    # final iterations relinearise everything once more: the incremental thresholds leave weakly
    # observed directions (the frame's rotation about a single known speaker) slightly behind
    for _ in range(acfg.final_iterations):
        isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
    result = isam.calculateBestEstimate()  # full back-substitution, no wildfire threshold
    for _ in range(acfg.final_relinearizations):
        # the incremental thresholds leave a stale linearisation (robust weights, weak directions):
        # relinearise every factor at the estimate and take one Gauss-Newton step
        isam = gtsam.ISAM2(params)
        isam.update(graph_all, result)
        result = isam.calculateBestEstimate()
    final = problem.state(result, K, st)
    marg = {}
    for j in np.nonzero(problem.active)[0]:
        try:
            marg[int(j)] = np.sqrt(np.diag(isam.marginalCovariance(L(int(j)))))
        except RuntimeError:
            pass
    info = {"backend": "isam2", "init_s": t_init, "bootstrap_rounds": n, "rebootstraps": rebootstraps,
            **update_stats(update_ms),
            "predict_ms_median": float(np.median(predict_ms)) if predict_ms else 0.0,
            "error_final": graph_all.error(result)}
    if gcfg.pose_covariance:
        info["pose_sigma_m"] = [np.sqrt(np.diag(isam.marginalCovariance(X(i))))[-problem.d:].tolist()
                                for i in range(K)]
    return estimate_from_state(problem, final, marg, info)


def update_stats(update_ms: list[float]) -> dict:
    """``info`` entries for per-round iSAM2 update times (ms): summary, growth, and every update (s).

    Without any update (the bootstrap covered every round) the summary is empty, not zeros.
    """
    u = np.asarray(update_ms, dtype=float)
    if len(u) == 0:
        return {"update_ms": {"n": 0}, "update_times_s": []}
    return {"update_ms": {"median": float(np.median(u)), "p95": float(np.percentile(u, 95)), "max": float(u.max()),
                          "n": len(u),
                          # cost growth: median per-update time of each block of 1000 updates
                          "median_per_1000": [float(np.median(u[a:a + 1000])) for a in range(0, len(u), 1000)]},
            # every update, in s, for the report's update-time plot
            "update_times_s": [round(x * 1e-3, 7) for x in u]}


def relinearize_thresholds(d: int, acfg: Isam2Config) -> gtsam.ISAM2ThresholdMap:
    """Relinearisation thresholds per variable type.

    Speakers and latencies sit in every separator of the Bayes tree (every round
    sees them), so relinearising them re-eliminates the whole tree: they get the
    larger ``relinearize_threshold_global``, which keeps the update cost flat.
    """
    th = gtsam.ISAM2ThresholdMap()
    local, glob, rad = acfg.relinearize_threshold, acfg.relinearize_threshold_global, acfg.relinearize_threshold_rad
    # pose tangent: (x, y, theta) in 2D, (rx, ry, rz, x, y, z) in 3D; headings are weakly observed
    pose = np.array([local, local, rad]) if d == 2 else np.array([rad, rad, rad, local, local, local])
    th.insert(("x", pose))
    th.insert(("s", pose))
    th.insert(("b", np.array([local])))
    th.insert(("c", np.array([glob])))  # C = B + D follows every change of a latency D
    th.insert(("l", np.full(d, glob)))
    th.insert(("d", np.array([glob])))
    return th


def start_isam2(params: gtsam.ISAM2Params, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                 fallback) -> gtsam.ISAM2:
    """A new iSAM2 holding ``graph``; weak priors (added to ``graph``) when it is indeterminate."""
    isam = gtsam.ISAM2(params)
    try:
        isam.update(graph, values)
    except RuntimeError as exc:
        log.warning("iSAM2 bootstrap: %s; adding weak priors on every variable", " ".join(str(exc).split())[:100])
        graph.push_back(fallback())
        isam = gtsam.ISAM2(params)
        try:
            isam.update(graph, values)
        except RuntimeError as exc2:
            raise SolverError("iSAM2: the system is indeterminate even with weak priors "
                              f"({' '.join(str(exc2).split())[:120]})") from None
    return isam


def read_round(problem: Problem, isam: gtsam.ISAM2, st: State, i: int) -> None:
    if problem.d == 2:
        p = isam.calculateEstimatePose2(X(i))
        st.position_m[i] = (p.x(), p.y())
        st.yaw_rad[i] = p.theta()
    else:
        p = isam.calculateEstimatePose3(X(i))
        st.position_m[i] = p.translation()
        st.yaw_rad[i] = p.rotation().yaw()
    st.bias_m[i] = isam.calculateEstimateDouble(B(i))


def _marginals(problem: Problem, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, K: int) -> dict:
    out: dict = {}
    try:
        marginals = gtsam.Marginals(graph, result)
    except RuntimeError as exc:
        # some variable is not fixed by the data: its marginal under weak priors shows which
        log.warning("indeterminate at the solution (%s); marginals under weak priors",
                    " ".join(str(exc).split())[:90])
        g = gtsam.NonlinearFactorGraph(graph)
        g.push_back(problem.weak_priors(problem.state(result, K), K, 10.0))
        try:
            marginals = gtsam.Marginals(g, result)
        except RuntimeError:
            return out
    for j in np.nonzero(problem.active)[0]:
        out[int(j)] = np.sqrt(np.diag(marginals.marginalCovariance(L(int(j)))))
    if problem.cfg.pose_covariance:
        out["poses"] = [np.sqrt(np.diag(marginals.marginalCovariance(X(i))))[-problem.d:].tolist()
                        if problem.d == 3 else np.sqrt(np.diag(marginals.marginalCovariance(X(i))))[:2].tolist()
                        for i in range(K)]
    return out


def residuals(problem: Problem, st: State) -> np.ndarray:
    """Arrival residuals ``|x + R off - s| + b + d - z`` of the used arrivals, m, (M_used,)."""
    r = problem.rounds
    m = problem.m_idx
    i = r.round_idx[m]
    j = r.speaker[m]
    rot = rotation(st.yaw_rad[i], problem.d)
    p = st.position_m[i] + np.einsum("nij,nj->ni", rot, r.sensor_offset_m[m])
    return np.linalg.norm(p - st.speakers_m[j], axis=1) + st.bias_m[i] + st.latency_m[j] - r.range_m[m]


def estimate_from_state(problem: Problem, st: State, marg: dict, info: dict) -> Estimate:
    ds, r = problem.ds, problem.rounds
    c = ds.speed_of_sound_mps
    res = residuals(problem, st)
    sigma = problem.cfg.range_sigma_m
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
        "outlier_fraction": float(np.mean(np.abs(res) > 3 * sigma)),
        "clock_offset_s": float(coef[1]), "clock_drift_ppm": float(coef[0] * 1e6),
        "latency_s": {ids[j]: float(st.latency_m[j] / c) for j in np.nonzero(problem.latency_free)[0]},
    })
    if "poses" in marg:
        info["pose_sigma_m"] = marg.pop("poses")
    return Estimate(t_s=r.t_s.copy(), position_m=st.position_m, yaw_rad=st.yaw_rad, speakers=speakers,
                    speaker_sigma_m={ids[j]: s for j, s in marg.items()}, info=info)
