"""The incremental estimator: completed rounds in, the latest pose out.

The same model and the same steps as :func:`fgslam.backend.solve.solve_isam2`,
but fed one round at a time, with only the odometry recorded so far:

1. each completed round becomes backend measurements (pose time, pseudo-ranges,
   odometry at the pose time and within the round) by the backend's own
   :func:`~fgslam.backend.measurements.build_rounds`, applied to that round alone;
2. until the initial window is complete (``[init] window_rounds`` rounds and
   ``min_path_m`` of odometry path), rounds are only collected;
3. then the window is initialised and solved in batch
   (:func:`~fgslam.backend.init.initialize_window`) and handed to iSAM2;
4. after that, every round is predicted from the latest estimate
   (:func:`~fgslam.backend.init.propagate`) and added with one ``isam.update``;
   an update that fails re-bootstraps from a batch solve of everything so far.
   By default iSAM2 runs as a fixed-lag smoother (``[online] lag_s``): rounds
   older than the lag are marginalised and keep their last estimate, so an
   update costs the same at any length of recording;
5. at the end, a batch Levenberg-Marquardt polish of the whole graph from the
   last estimate (``[online] final_polish``) gives the batch solution.

The model decisions of :class:`~fgslam.backend.graph.Problem` (mapped
speakers, reference speaker) are taken once, on the bootstrap window.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gtsam
import numpy as np
from gtsam.symbol_shorthand import D, L, S, X

from fgslam.backend.graph import GraphConfig, Problem, State
from fgslam.backend.init import InitConfig, initialize_window, propagate
from fgslam.backend.measurements import Rounds, build_rounds
from fgslam.backend.optimize import levenberg_marquardt
from fgslam.backend.solve import (Isam2Config, estimate_from_state, read_round, relinearize_thresholds,
                                  start_isam2, update_stats)
from fgslam.errors import ConfigError, SolverError
from fgslam.estimate import Estimate
from fgslam.online.source import OdometryStream
from fgslam.tools.dataset import Arrivals, Dataset, replace
from frontend.stream import Arrival

log = logging.getLogger(__name__)

#: odometry kept before a round's first arrival when its measurements are built, s
ODOMETRY_MARGIN_S = 1.0


@dataclass
class OnlineConfig:
    """Section ``[online]``: the streaming loop."""

    #: samples per audio block handed to the frontend
    block_size: int = 4096
    #: the status line is redrawn at most this often, s
    status_interval_s: float = 0.25
    #: the status line's speaker sigmas (iSAM2 marginals) are refreshed at most this often, s
    sigma_interval_s: float = 2.0
    #: iSAM2 back-substitution stops where a variable's update is below this (GTSAM's wildfire threshold);
    #: every pose sees the speakers, so a small one makes each update revisit the whole trajectory
    wildfire_threshold: float = 0.001
    #: > 0: iSAM2 as a fixed-lag smoother -- rounds older than this many seconds are marginalised into
    #: the speakers' prior (their last estimate is kept), so an update costs the same at any length of
    #: recording; 0: full iSAM2 (every pose stays, as ``fgslam run --backend isam2``; the update cost
    #: grows with the recording, since every round sees every speaker)
    lag_s: float = 30.0
    #: after the stream, refine the last iSAM2 estimate with batch Levenberg-Marquardt over the whole graph
    #: (from a start that is already close, so a few iterations): the written results are then those of
    #: the batch solver; iSAM2 alone ends some millimetres away (relinearisation thresholds, robust weights)
    final_polish: bool = True

    def __post_init__(self) -> None:
        if self.block_size < 64:
            raise ConfigError(f"[online] block_size = {self.block_size}, expected at least 64 samples")
        for name in ("status_interval_s", "sigma_interval_s", "wildfire_threshold"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"[online] {name} = {getattr(self, name)!r}, expected a positive number")
        if self.lag_s < 0:
            raise ConfigError(f"[online] lag_s = {self.lag_s!r}, expected 0 (full iSAM2) or a lag in seconds")


class PoseUpdate(NamedTuple):
    """The estimate right after one round: round number, pose time (s), position (d,) m, yaw rad."""

    round: int
    t_s: float
    position_m: np.ndarray
    yaw_rad: float


def concat_rounds(a: Rounds, b: Rounds) -> Rounds:
    """Rounds ``a`` followed by rounds ``b`` (both built by :func:`build_rounds`, ``b`` later)."""
    cat = lambda x, y: None if x is None else np.concatenate([x, y])  # noqa: E731
    return Rounds(k=cat(a.k, b.k), t_s=cat(a.t_s, b.t_s), round_idx=cat(a.round_idx, b.round_idx + len(a)),
                  speaker=cat(a.speaker, b.speaker), range_m=cat(a.range_m, b.range_m), dt_s=cat(a.dt_s, b.dt_s),
                  odo_position_m=cat(a.odo_position_m, b.odo_position_m),
                  odo_yaw_rad=cat(a.odo_yaw_rad, b.odo_yaw_rad),
                  sensor_offset_m=cat(a.sensor_offset_m, b.sensor_offset_m), n_speakers=a.n_speakers,
                  dimension=a.dimension)


class GrowingProblem(Problem):
    """A :class:`Problem` whose rounds grow; the model decisions stay those of the first rounds."""

    def extend(self, more: Rounds) -> None:
        """Append later rounds (their arrivals of unmapped speakers are not used, as in the batch)."""
        self.rounds = concat_rounds(self.rounds, more)
        self.mark = self.active[self.rounds.speaker]
        self.m_idx = np.nonzero(self.mark)[0]
        self.m_start = np.searchsorted(self.rounds.round_idx, np.arange(len(self.rounds) + 1))


def _grow(st: State, n: int) -> State:
    """``st`` with room for ``n`` rounds (new rows zero; :func:`propagate` predicts them)."""
    k = len(st.bias_m)
    if n <= k:
        return st
    pad = lambda a: np.concatenate([a, np.zeros((n - k,) + a.shape[1:])])  # noqa: E731
    return State(pad(st.position_m), pad(st.yaw_rad), st.speakers_m, pad(st.bias_m), st.latency_m)


class OnlineSession:
    """Incremental map and track: :meth:`add_round` per completed round, :meth:`estimate` at any time.

    Parameters
    ----------
    ds : Dataset
        Speakers, ``[emission]``, ``[start]``, odometry noise; its arrivals and
        odometry are not read (they come from the stream).
    sections : dict
        Typed config sections ``"graph"``, ``"init"``, ``"isam2"`` (missing ones default).
    odometry : OdometryStream, optional
        The platform's odometry, read only up to the stream time.
    """

    def __init__(self, ds: Dataset, sections: dict[str, Any], odometry: OdometryStream | None = None):
        self.gcfg: GraphConfig = sections.get("graph") or GraphConfig()
        self.icfg: InitConfig = sections.get("init") or InitConfig()
        self.acfg: Isam2Config = sections.get("isam2") or Isam2Config()
        self.ds = replace(ds, arrivals=None, odometry=None)
        self.odometry = odometry if self.gcfg.use_odometry else None
        self.pending: Rounds | None = None  # rounds collected before the bootstrap
        self.problem: GrowingProblem | None = None
        self.isam: gtsam.ISAM2 | None = None
        self.graph_all = gtsam.NonlinearFactorGraph()  # every factor so far, for a re-bootstrap
        self.st: State | None = None
        self.found: list[Arrival] = []
        self.last_k: int | None = None
        self.update_ms: list[float] = []
        self.predict_ms: list[float] = []
        self.rebootstraps = 0
        self.dropped_rounds = 0
        self.bootstrap_s = 0.0
        self.bootstrap_round: int | None = None
        self._one = InitConfig(**{**self.icfg.__dict__, "block_rounds": 1})
        self._params = gtsam.ISAM2Params()
        self._thresholds_set = False  # per-type thresholds need the dimension: set at the bootstrap
        self._params.relinearizeSkip = self.acfg.relinearize_skip
        ocfg: OnlineConfig = sections.get("online") or OnlineConfig()
        self.lag_s = ocfg.lag_s
        self.final_polish = ocfg.final_polish
        self._frozen = 0  # rounds [0, _frozen) read for the last time (marginalised, or about to be)
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(ocfg.wildfire_threshold)
        self._params.setOptimizationParams(gn)

    # ------------------------------------------------------------------ state
    @property
    def n_rounds(self) -> int:
        """Rounds received (with at least one arrival)."""
        src = self.problem.rounds if self.problem is not None else self.pending
        return 0 if src is None else len(src)

    @property
    def tracking(self) -> bool:
        """True once bootstrapped: every new round gives a pose."""
        return self.isam is not None

    def arrivals(self) -> Arrivals:
        """Every arrival received so far, packed like the batch frontend's output."""
        from frontend.pipeline import to_arrivals

        return to_arrivals(self.found)

    # ------------------------------------------------------------------ input
    def add_round(self, arrivals: Sequence[Arrival], now_s: float) -> PoseUpdate | None:
        """Add one completed round's arrivals (all of the same round), known at stream time ``now_s``.

        Returns
        -------
        PoseUpdate or None
            The pose of this round, or None while the bootstrap window fills
            (or when the round is refused: out of order, or no odometry yet).
        """
        k = int(arrivals[0].round)
        if self.last_k is not None and k <= self.last_k:
            log.warning("round %d after round %d: out of order, dropped", k, self.last_k)
            self.dropped_rounds += 1
            return None
        # 1. the round's measurements, with the odometry recorded up to now
        one = self._measure(arrivals, now_s)
        if one is None:
            self.dropped_rounds += 1
            return None
        self.last_k = k
        self.found.extend(arrivals)
        if self.problem is None:
            # 2. collect until the initial window is complete, then 3. bootstrap
            self.pending = one if self.pending is None else concat_rounds(self.pending, one)
            if not self._window_complete():
                return None
            self.bootstrap(now_s)
            i = len(self.problem.rounds) - 1
        else:
            # 4. one iSAM2 update
            self.problem.extend(one)
            i = len(self.problem.rounds) - 1
            self._update(i)
        return PoseUpdate(k, float(self.problem.rounds.t_s[i]), self.st.position_m[i].copy(),
                          float(self.st.yaw_rad[i]))

    def _measure(self, arrivals: Sequence[Arrival], now_s: float) -> Rounds | None:
        arr = Arrivals(round=np.array([a.round for a in arrivals], np.int64),
                       speaker=np.array([a.speaker for a in arrivals], np.int64),
                       t_s=np.array([a.t_s for a in arrivals]), snr_db=np.array([a.snr_db for a in arrivals]))
        odo = None
        if self.odometry is not None:
            odo = self.odometry.until(now_s, since_s=float(arr.t_s.min()) - ODOMETRY_MARGIN_S)
            if odo is None:
                log.warning("round %d: no odometry recorded yet, round dropped", arr.round[0])
                return None
        return build_rounds(replace(self.ds, arrivals=arr, odometry=odo), use_odometry=odo is not None)

    def _window_complete(self) -> bool:
        """The rule of :func:`initialize_window`'s window: enough rounds and enough odometry path."""
        r = self.pending
        if len(r) < max(self.icfg.window_rounds, self.acfg.bootstrap_rounds):
            return False
        if r.odo_position_m is None:
            return True
        return float(np.linalg.norm(np.diff(r.odo_position_m, axis=0), axis=1).sum()) >= self.icfg.min_path_m

    # ------------------------------------------------------------------ estimation
    def bootstrap(self, now_s: float) -> None:
        """Initialise and batch-solve the rounds collected so far, start iSAM2 on them.

        Raises
        ------
        SolverError
            Too few rounds or speakers to start (see :meth:`Problem.check_solvable`).
        """
        if self.pending is None:
            raise SolverError(f"dataset '{self.ds.name}': no arrivals received, nothing to estimate")
        t0 = time.perf_counter()
        ds = replace(self.ds, odometry=None if self.odometry is None else self.odometry.until(now_s))
        problem = GrowingProblem(ds, self.pending, self.gcfg)
        problem.check_solvable()
        gcfg, icfg, acfg = self.gcfg, self.icfg, self.acfg
        # the batch bootstrap of solve_isam2, on the rounds received so far
        st, n = initialize_window(problem, icfg)
        K = len(problem.rounds)
        if acfg.bootstrap_rounds > n:
            m = min(K, acfg.bootstrap_rounds)
            st = propagate(problem, st, n, icfg, m)
            n = m
        graph = problem.round_factors(0, n)
        graph.push_back(problem.frame_factors("map", st))
        values = problem.values(st, 0, n, True)
        if n > 0 and acfg.bootstrap_rounds > 0:
            values, _ = levenberg_marquardt(graph, values, gcfg.max_iterations, gcfg.relative_tol,
                                            lambda: problem.weak_priors(st, n, 10.0), "iSAM2 bootstrap")
        # predictions continue from the window's solution, as in solve_isam2
        self.problem, self.graph_all, self.pending, self.st = problem, graph, None, st
        self._start_solver(graph, values)
        self.bootstrap_round = int(problem.rounds.k[n - 1])
        # rounds past the window (a stream that ended early bootstraps on fewer): one update each
        for i in range(n, K):
            self._update(i)
        self.bootstrap_s = time.perf_counter() - t0
        log.info("bootstrap: %d rounds solved in batch in %.2f s, tracking from round %d", n, self.bootstrap_s,
                 self.bootstrap_round)

    def _update(self, i: int) -> None:
        """Predict round ``i`` and add it to iSAM2 (the loop body of ``solve_isam2``)."""
        problem = self.problem
        tp = time.perf_counter()
        # predict round i from the latest estimate (odometry or constant velocity, then local multilateration)
        st = propagate(problem, _grow(self.st, i + 1), i, self._one, i + 1)
        problem.velocity_offsets(st, i, i + 1)
        g = problem.round_factors(i, i + 1)
        v = problem.values(st, i, i + 1, False)
        self.predict_ms.append(1e3 * (time.perf_counter() - tp))
        tu = time.perf_counter()
        try:
            self._solver_update(g, v, i, st)
        except RuntimeError as exc:
            # indeterminate or diverged: re-bootstrap from a batch solve of everything so far
            self.rebootstraps += 1
            log.warning("iSAM2 update of round %d failed (%s); re-bootstrapping with a batch solve",
                        problem.rounds.k[i], " ".join(str(exc).split())[:100])
            self.graph_all.push_back(g)
            cur = self._current(st, i)
            cur.insert(v)
            cur, _ = levenberg_marquardt(self.graph_all, cur, self.gcfg.max_iterations, self.gcfg.relative_tol,
                                         lambda: problem.weak_priors(problem.state(cur, i + 1, st), i + 1, 10.0),
                                         "iSAM2 re-bootstrap")
            self._frozen = 0
            self._start_solver(self.graph_all, cur)
        else:
            self.graph_all.push_back(g)
        self.update_ms.append(1e3 * (time.perf_counter() - tu))
        # keep the latest pose and offset for the next prediction
        read_round(problem, self.isam, st, i)
        self.st = st

    # ------------------------------------------------------------------ the solver: iSAM2 or fixed-lag iSAM2
    def _start_solver(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        if not self._thresholds_set:
            self._params.setRelinearizeThreshold(relinearize_thresholds(self.problem.d, self.acfg))
            self._thresholds_set = True
        if self.lag_s > 0:
            self.isam = gtsam.IncrementalFixedLagSmoother(self.lag_s, self._params)
            times = self._timestamps(values, None)
            self.isam.update(graph, values, times)
            # rounds already past the lag leave at once, with the values they came with
            t = self.problem.rounds.t_s[:int(np.max([gtsam.Symbol(k).index() for k in times
                                                     if chr(gtsam.Symbol(k).chr()) == "x"])) + 1]
            self._frozen = int(np.searchsorted(t, t[-1] - self.lag_s, side="left"))
        else:
            st, n = self.st, len(self.problem.rounds)
            self.isam = start_isam2(self._params, graph, values, lambda: self.problem.weak_priors(st, n, 10.0))

    def _timestamps(self, values: gtsam.Values, i: int | None) -> dict[int, float]:
        """Smoother time of each new key (its round's pose time); speakers and latencies always the newest."""
        t = self.problem.rounds.t_s
        latest = float(t[-1] if i is None else t[i])
        out = {}
        for key in values.keys():
            sym = gtsam.Symbol(key)
            c, idx = chr(sym.chr()), sym.index()
            out[key] = latest if c in "ld" else float(t[0 if c == "s" else idx // self.problem.J if c == "c" else idx])
        for j in np.nonzero(self.problem.active)[0]:
            out[L(int(j))] = latest
        for j in np.nonzero(self.problem.latency_free)[0]:
            out[D(int(j))] = latest
        return out

    def _solver_update(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, i: int, st: State) -> None:
        if self.lag_s <= 0:
            self.isam.update(g, v)
            return
        # rounds leaving the window: keep their last estimate (they are marginalised in this update); the
        # first round that stays is read now too, as the marginalisation disturbs its neighbour's estimate
        t = self.problem.rounds.t_s
        first_kept = int(np.searchsorted(t, t[i] - self.lag_s, side="left"))
        upto = min(first_kept + 1, i) if first_kept > self._frozen else self._frozen
        for m in range(self._frozen, upto):
            read_round(self.problem, self.isam, st, m)
        self._frozen = max(self._frozen, upto)
        self.isam.update(g, v, self._timestamps(v, i))

    def _current(self, st: State, n: int) -> gtsam.Values:
        """The estimate of rounds [0, n) and the globals: the solver's, plus the frozen rounds from ``st``."""
        cur = self.isam.calculateEstimate()
        gone = self._frozen
        while gone > 0 and cur.exists(X(gone - 1)):  # read ahead of its marginalisation, still in the window
            gone -= 1
        if gone:
            cur.insert(self.problem.values(st, 0, gone, False))
            if self.problem.start_delta is not None and not cur.exists(S(0)):
                cur.insert(S(0), self.problem.pose(st.position_m[0], st.yaw_rad[0]).compose(self.problem.start_delta))
        return cur

    # ------------------------------------------------------------------ output
    def speakers(self, sigma: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Current speaker estimates: id -> (position (d,) m, one-sigma per axis (d,) m or None)."""
        if self.isam is None:
            return {}
        out = {}
        get = self.isam.calculateEstimatePoint2 if self.problem.d == 2 else self.isam.calculateEstimatePoint3
        for j in np.nonzero(self.problem.active)[0]:
            s = None
            if sigma:
                try:
                    s = np.sqrt(np.diag(self.isam.marginalCovariance(L(int(j)))))
                except RuntimeError:
                    pass
            out[self.ds.speakers[j].id] = (np.asarray(get(L(int(j)))), s)
        return out

    def estimate(self) -> Estimate:
        """The estimate of every round so far (final iSAM2 iterations, then marginal speaker sigmas).

        Before the bootstrap window is complete, bootstraps on what was received.

        Raises
        ------
        SolverError
            Too little data to estimate anything.
        """
        if self.isam is None:
            self.bootstrap(float("inf"))
        problem, isam = self.problem, self.isam
        K = len(problem.rounds)
        if self.lag_s > 0:
            for _ in range(self.acfg.final_iterations):
                isam.update()
            result = self._current(self.st, K)
        else:
            # final iterations with a full back-substitution (the per-round ones stop at the wildfire threshold)
            full = gtsam.ISAM2UpdateParams()
            full.forceFullSolve = True
            for _ in range(self.acfg.final_iterations):
                isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), full)
            result = isam.calculateBestEstimate()
        polish: dict = {}
        if self.final_polish:
            t0 = time.perf_counter()
            before = problem.state(result, K, self.st)
            result, lm = levenberg_marquardt(self.graph_all, result, self.gcfg.max_iterations, self.gcfg.relative_tol,
                                             lambda: problem.weak_priors(before, K, 10.0), "final batch polish")
            after = problem.state(result, K, self.st)
            polish = {"s": time.perf_counter() - t0, "iterations": lm.get("iterations"),
                      "moved_max_m": float(np.linalg.norm(after.position_m - before.position_m, axis=1).max()),
                      "moved_median_m": float(np.median(np.linalg.norm(after.position_m - before.position_m, axis=1))),
                      "speakers_moved_max_m": float(np.nanmax(np.linalg.norm(after.speakers_m - before.speakers_m,
                                                                             axis=1)))}
        final = problem.state(result, K, self.st)
        marg = {}
        for j in np.nonzero(problem.active)[0]:
            try:
                marg[int(j)] = np.sqrt(np.diag(isam.marginalCovariance(L(int(j)))))
            except RuntimeError:
                pass
        info = {"backend": "online-isam2" if self.lag_s <= 0 else "online-fixed-lag", "lag_s": self.lag_s,
                "marginalised_rounds": self._frozen,
                "bootstrap_rounds": int(K - len(self.update_ms)),
                "bootstrap_s": self.bootstrap_s, "rebootstraps": self.rebootstraps,
                "dropped_rounds": self.dropped_rounds,
                **update_stats(self.update_ms),
                "predict_ms_median": float(np.median(self.predict_ms)) if self.predict_ms else 0.0,
                "error_final": self.graph_all.error(result), "final_polish": polish}
        if self.gcfg.pose_covariance and self.lag_s <= 0:
            info["pose_sigma_m"] = [np.sqrt(np.diag(isam.marginalCovariance(X(i))))[-problem.d:].tolist()
                                    for i in range(K)]
        return estimate_from_state(problem, final, marg, info)
