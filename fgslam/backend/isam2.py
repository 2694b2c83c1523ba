"""The incremental solver of the round model: iSAM2 fed one round at a time.

:class:`Isam2Tracker` is the loop that ``fgslam run --backend isam2``
(:func:`fgslam.backend.solve.solve_isam2`) and the online mode
(:class:`fgslam.online.session.OnlineSession`) share:

1. **bootstrap**: the first rounds (the initial window) are solved in batch
   (Levenberg-Marquardt with the configured kernel) and handed to iSAM2;
2. **one update per round**: the round is predicted from the latest estimate
   (odometry or constant velocity, then local multilateration), its factors go
   into one ``update``; an update that fails re-bootstraps from a batch solve of
   everything so far;
3. **read**: the new pose and emission offset become the start of the next
   prediction;
4. **finish**: final iterations, then the estimate of every round.

With ``[isam2] lag_s > 0`` (the default, 30 s) iSAM2 runs as a fixed-lag
smoother (``gtsam.IncrementalFixedLagSmoother``): rounds older than the lag are
marginalised, a chunk of ``marginalize_every_s`` at a time, into a prior on the
speakers and the rounds still in the window, and keep the estimate they had
when they left. The update cost is then bounded by the window. With
``lag_s = 0`` every pose stays (full iSAM2); every round sees every speaker, so
each update would gather every factor on the speakers: the speakers get new
variables every ``segment_rounds`` rounds, tied to the previous ones, which
keeps that to one segment. What is left grows slowly with the recording (GTSAM
walks the whole Bayes tree once per update). Measured in docs/backend.md, "iSAM2".
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, D, L, S, X

from fgslam.backend.graph import (LATE_PASSES, GraphConfig, Problem, State, detour_ran_off, insert_double,
                                  position_sigma_m)
from fgslam.backend.init import InitConfig, initialize_window, predict_round, propagate
from fgslam.backend.measurements import Columns
from fgslam.backend.mirror import EXPLORE_CONVERGED_M, clearly_not_flat, resolve_mirrors, warn_ambiguous
from fgslam.backend.optimize import largest_change, levenberg_marquardt
from fgslam.backend.polish import polish_rounds
from fgslam.errors import ConfigError, SolverError

log = logging.getLogger(__name__)

#: the shortest fixed lag, in emission periods (the clock and velocity factors span three rounds)
MIN_LAG_PERIODS = 3
#: fixed lag: at finish, a speaker further than this from its (fixed) linearisation point is re-solved in batch
STALE_LINEARIZATION_M = 0.01
#: fixed lag, while tracking: the check for a speaker far from its fixed linearisation point runs every this many
#: rounds (the speakers' estimates and the smoother's linearisation point read each time), twice as many after
#: each re-solve it started
STALE_CHECK_ROUNDS = 25
#: fixed lag, while tracking: the re-solve comes at this distance of a speaker from its fixed linearisation point, m
#: (coarser than the finish's: each one is a batch solve of every round so far, 4.7 s after 9 minutes, and a
#: centimetre is harmless where the map has settled; the maps that ran off moved 5 -> 17 -> 46 cm in 5 rounds)
STALE_TRACKING_M = 0.03
#: the batch solves (and the tracker's re-solves) iterate until the estimated distance to the optimum is below
#: this, and the tracker's final iterations until they move no coordinate by more than this, m (or rad): GTSAM's
#: relative-decrease test alone stopped 1-6 cm short (:func:`fgslam.backend.optimize.levenberg_marquardt`)
CONVERGED_M = 1e-3
#: full iSAM2: the final iterations stop after this many in a row that did not lower the error (the best is kept)
FINAL_PATIENCE = 3
#: the unknown speakers' mirror check (:func:`~fgslam.backend.mirror.resolve_mirrors`) runs this many seconds
#: of rounds after the bootstrap, then each time the recording has doubled, and at the finish
MIRROR_CHECK_S = 10.0
#: while tracking, the mirror check solves only candidates whose path-fixed refit is at most this many range
#: variances worse (each solve is a batch solve of every round so far: 0.4-1 s at 25 s of 3D rounds); the
#: finish tries every candidate (the refit favoured a speaker's wrong side by up to 2300 when it was metres off)
TRACKING_PATH_GAIN = 250.0
TIE_SIGMA_M = 1e-5  #: sigma of the equality between a speaker's (or latency's) variables of consecutive segments


@dataclass
class Isam2Config:
    """Section ``[isam2]``: the incremental solver (one update per round after a batch bootstrap)."""

    bootstrap_rounds: int = 0
    #: relinearisation thresholds (m, rad): an estimate further than this from its linearisation point is
    #: relinearised. Coarse ones (1 cm / 5 cm) left iSAM2 centimetres from the batch optimum before the
    #: finish was completed by LM; 2 mm instead of 1 mm changes nothing there and saves a third of the mean
    #: online update; the speakers' (``_global``) 5 mm instead of 2 mm another quarter, as relinearising a
    #: speaker re-eliminates the whole tree (docs/backend.md, "iSAM2")
    relinearize_threshold: float = 0.002
    relinearize_threshold_rad: float = 0.005
    relinearize_threshold_global: float = 0.005
    #: the relinearisation check runs every this many updates (each relinearisation of the speakers
    #: re-eliminates every clique that holds them); 0: none between the final iterations, which force theirs
    relinearize_skip: int = 5
    #: check only the top of the Bayes tree for relinearisation, down to where nothing exceeds the thresholds
    partial_relinearization_check: bool = True
    #: iSAM2 back-substitution stops where a variable's update is below this (GTSAM's wildfire threshold)
    wildfire_threshold: float = 0.001
    #: > 0: fixed-lag smoother -- rounds older than this many seconds are marginalised (they keep the
    #: estimate they had when they left the window), so an update costs the same at any length of
    #: recording; 0: full iSAM2 (every pose stays; the update cost grows slowly with the recording).
    #: ``fgslam run --backend isam2``'s; the online tracker has its own, ``[online] lag_s``
    lag_s: float = 30.0
    #: fixed lag: rounds leave the window in chunks of this many seconds (at most half the lag; 0: one
    #: round per update)
    marginalize_every_s: float = 5.0
    #: full iSAM2: every this many rounds the speakers (and latencies) get new variables, tied to the
    #: previous ones by an exact equality, so an update touches only the current segment's factors on
    #: them (0: one variable each for the whole recording)
    segment_rounds: int = 200
    #: at most this many final iterations (forced relinearisations; fixed lag: of the smoother's iSAM2) after
    #: the last round; they stop once the estimate moves by less than 1 mm (:meth:`Isam2Tracker.finish`)
    final_iterations: int = 20
    final_relinearizations: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("bootstrap_rounds", "final_iterations", "final_relinearizations", "segment_rounds"):
            if getattr(self, name) < 0:
                raise ConfigError(f"[isam2] {name} = {getattr(self, name)!r}, expected an integer >= 0")
        check_relinearize_skip(self.relinearize_skip, "[isam2]")
        for name in ("relinearize_threshold", "relinearize_threshold_rad", "relinearize_threshold_global",
                     "wildfire_threshold"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"[isam2] {name} = {getattr(self, name)!r}, expected > 0")
        if not self.marginalize_every_s >= 0:  # (NaN too)
            raise ConfigError(f"[isam2] marginalize_every_s = {self.marginalize_every_s!r}, expected >= 0")
        if not self.lag_s >= 0:
            raise ConfigError(f"[isam2] lag_s = {self.lag_s!r}, expected 0 (full iSAM2) or a lag in seconds")


#: the largest ``relinearize_skip`` (GTSAM's is a C int)
MAX_RELINEARIZE_SKIP = 2 ** 31 - 1


def check_relinearize_skip(skip: int, section: str) -> None:
    """Refuse a ``relinearize_skip`` that is not an integer in [0, MAX_RELINEARIZE_SKIP] (``ConfigError``)."""
    if isinstance(skip, bool) or not isinstance(skip, int) or not 0 <= skip <= MAX_RELINEARIZE_SKIP:
        raise ConfigError(f"{section} relinearize_skip = {skip!r}, expected an integer from 0 (no relinearisation "
                          f"check while tracking) to {MAX_RELINEARIZE_SKIP}")


def relinearize_thresholds(d: int, acfg: Isam2Config) -> gtsam.ISAM2ThresholdMap:
    """Relinearisation thresholds per variable type.

    Speakers and latencies sit in every separator of the Bayes tree (every round
    sees them), so relinearising them re-eliminates the whole tree: they get the
    larger ``relinearize_threshold_global``.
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


def grow(st: State, n: int) -> State:
    """``st`` with room for ``n`` rounds (new rows zero; :func:`propagate` predicts them)."""
    k = len(st.bias_m)
    if n <= k:
        return st
    pad = lambda a: np.concatenate([a, np.zeros((n - k,) + a.shape[1:])])  # noqa: E731
    return State(pad(st.position_m), pad(st.yaw_rad), st.speakers_m, pad(st.bias_m), st.latency_m)


def _one_line(exc: Exception, n: int) -> str:
    return " ".join(str(exc).split())[:n]


def bootstrap_window(problem: Problem, icfg: InitConfig, acfg: Isam2Config) -> tuple[State, int]:
    """The initial estimate and the number of rounds ``n`` the tracker's batch bootstrap solves.

    The initialisation window (:func:`~fgslam.backend.init.initialize_window`),
    propagated to ``[isam2] bootstrap_rounds`` when that is longer (capped at the
    rounds there are).
    """
    st, n = initialize_window(problem, icfg)
    if acfg.bootstrap_rounds > n:
        m = min(len(problem.rounds), acfg.bootstrap_rounds)
        st = propagate(problem, st, n, icfg, m)
        n = m
    return st, n


class Isam2Tracker:
    """iSAM2 over the rounds of ``problem``: :meth:`bootstrap`, :meth:`add_round` per round, :meth:`finish`.

    The rounds of ``problem`` may grow between calls (online mode); round ``i``
    must exist when :meth:`add_round` gets it.

    Parameters
    ----------
    problem : Problem
    gcfg, icfg, acfg : GraphConfig, InitConfig, Isam2Config
    """

    def __init__(self, problem: Problem, gcfg: GraphConfig, icfg: InitConfig, acfg: Isam2Config):
        self.problem, self.gcfg, self.acfg = problem, gcfg, acfg
        self.lag_s = acfg.lag_s
        check_lag(acfg, problem.ds.emission.period_s)
        self.params = gtsam.ISAM2Params()
        self.params.setRelinearizeThreshold(relinearize_thresholds(problem.d, acfg))
        # 0: no check in the per-round updates; the final iterations force theirs (force_relinearize)
        self.params.enableRelinearization = acfg.relinearize_skip > 0
        self.params.relinearizeSkip = max(1, acfg.relinearize_skip)
        self.params.enablePartialRelinearizationCheck = acfg.partial_relinearization_check
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(acfg.wildfire_threshold)
        self.params.setOptimizationParams(gn)
        self.isam: gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother | None = None
        self.graph_all = gtsam.NonlinearFactorGraph()  # every factor so far, for a re-bootstrap and the error
        self.st: State | None = None  # latest estimate of every round (frozen ones: their last one)
        self.frame: State | None = None  # the state the frame factors were built from
        self.n_rounds = 0  # rounds in the solver so far
        self.bootstrap_rounds = 0
        self.update_ms: list[float] = []  # wall time of each update
        self.update_cpu_ms: list[float] = []  # its CPU time (this process), the cost on a shared machine
        self.predict_ms: list[float] = []
        self.rebootstraps = 0
        self.final_resolves = 0  # fixed lag: batch re-solves at finish (:meth:`_relinearize_stale`)
        self.tracking_resolves = 0  # fixed lag: the same while tracking (:meth:`add_round`)
        self.relinearized = 0  # variables relinearised by the per-round updates (their relinearisation checks)
        #: fixed lag, while tracking: the round of the next stale-linearisation check, and the rounds between checks
        self._stale_next, self._stale_every = 0, STALE_CHECK_ROUNDS
        self.final_huber_passes = 0  # finish: batch re-solves through the Huber optimum (:meth:`_huber_detour`)
        self.huber_detour_rejected = 0  # ... and those that ended at a worse optimum (not kept)
        #: model refits at finish that changed the model (:meth:`refit_noise`; without odometry the first,
        #: the within-round motion from the track, always counts)
        self.refit_passes = 0
        self.final_iterations_run = 0  # forced relinearisations run by :meth:`finish`
        self.final_lm = 0  # finish and refit passes: LM of every factor that moved the estimate (:meth:`_complete`)
        self.polished_rounds = 0  # rounds the finish's polish moved (:func:`~fgslam.backend.polish.polish_rounds`)
        self._unpolished = True  # the model changed since the last polish
        self.mirror_moves = 0  # speakers moved to the mirror side of the path (:meth:`_check_mirrors`)
        self.mirror_resolves = 0  # restarts at a batch solve of every round so far after a mirror move
        self._mirror_next_s = np.inf  # round time of the next mirror check, s
        #: rounds of the last check and whether it tried every candidate, its ambiguous speakers
        self._mirror_n: tuple[int, bool] = (0, False)
        self._mirror_ambiguous: list[int] = []
        self.mirror_info: dict = {}  # the finish's check: ``mirror_ambiguous``
        self.frozen = 0  # rounds [0, frozen) read for the last time (marginalised, or about to be)
        #: speaker segments (full iSAM2 only): segment c > 0 holds L(c*J + j) and D(c*J + j) for L(j), D(j)
        self.segment_rounds = acfg.segment_rounds if self.lag_s <= 0 else 0
        self.segment = 0
        self._segment_start = 0
        self._rekey: dict[int, int] = {}
        #: the last added round, its arrival factors' indices in the solver and in graph_all
        self._arrivals_prev: tuple[int, list[int], list[int]] | None = None
        #: every round's arrival factors: their indices in the solver and in graph_all (for :meth:`refit_noise`)
        self._arrival_idx: dict[int, tuple[list[int], list[int]]] = {}
        #: buffers with room for more rounds behind the round arrays of ``st`` (:meth:`_grown`)
        self._room = Columns()

    # ------------------------------------------------------------------ the loop
    def bootstrap(self, st: State, n: int) -> None:
        """Solve rounds [0, n) from ``st`` in batch and start iSAM2 on them.

        Raises
        ------
        SolverError
            The window stays indeterminate even with weak priors.
        """
        problem = self.problem
        graph = problem.batch_graph(st, n)
        values = problem.values(st, 0, n, True)
        # the window again with the configured kernel (the initial windows use Huber)
        values, _ = levenberg_marquardt(graph, values, self.gcfg.max_iterations, self.gcfg.relative_tol,
                                        lambda: problem.weak_priors(st, n, 10.0), "iSAM2 bootstrap")
        self.st = self._merge(st, values, n)
        self.frame = st  # its first pose fixes the gauge where the known points do not
        self.graph_all = graph
        self.n_rounds = self.bootstrap_rounds = n
        self.frozen = 0
        self._mirror_next_s = float(problem.rounds.t_s[n - 1]) + MIRROR_CHECK_S
        self._start(graph, values, lambda: problem.weak_priors(self.st, n, 10.0))
        self._arrival_idx = {}
        for k in range(graph.size()):  # a fresh solver numbers the factors as the graph does
            if self._is_arrival(graph.at(k)):
                solver_idx, pos = self._arrival_idx.setdefault(gtsam.Symbol(graph.at(k).keys()[0]).index(), ([], []))
                solver_idx.append(k)
                pos.append(k)

    def add_round(self, i: int) -> None:
        """Predict round ``i`` (the next one) from the latest estimate, add it with one update, read it.

        Fixed lag: every ``STALE_CHECK_ROUNDS`` rounds (doubling after each re-solve) a speaker far from its fixed
        linearisation point has everything solved again in batch (:meth:`_relinearize_stale`).
        """
        problem = self.problem
        tp = time.perf_counter()
        # predict round i from the latest estimate (odometry or constant velocity, then local multilateration)
        st = self._grown(i + 1)
        predict_round(problem, st, i)
        # without odometry the motion within a round comes from the track: round i backwards only, and the
        # previous round again, now centred on its neighbours (as the batch solver does), its arrival
        # factors replaced in this update
        refresh = not problem.has_odometry and self._arrivals_prev is not None and self._arrivals_prev[0] == i - 1
        problem.velocity_offsets(st, i - 1 if refresh else i, i + 1)
        redo = self._segment_keys(self._arrival_factors(i - 1)) if refresh else gtsam.NonlinearFactorGraph()
        g = problem.round_factors(i, i + 1)
        v = problem.values(st, i, i + 1, False)
        ties = (self._new_segment(v, i) if self.segment_rounds and i - self._segment_start >= self.segment_rounds
                else None)
        g = self._segment_keys(g)
        if ties is not None:
            g.push_back(ties)
        n_new = g.size()
        mine = [k for k in range(n_new) if self._is_arrival(g.at(k))]  # round i's arrival factors in g
        g.push_back(redo)
        remove = self._arrivals_prev[1] if refresh else []
        self.predict_ms.append(1e3 * (time.perf_counter() - tp))
        tu, tc = time.perf_counter(), time.process_time()
        base = self.graph_all.size()
        rebootstrapped = False
        try:
            idx = self._update(g, v, i, st, remove)
        except RuntimeError as exc:
            # indeterminate or diverged: re-bootstrap from a batch solve of everything so far
            self.rebootstraps += 1
            rebootstrapped = True
            log.warning("iSAM2 update of round %d failed (%s); re-bootstrapping with a batch solve",
                        problem.rounds.k[i], _one_line(exc, 100))
            self._push(g, n_new, refresh)
            cur = self.current(st, i)
            for key in v.keys():
                if not cur.exists(key):  # a failed update may already hold some of the new variables
                    cur.insert(key, _value(v, key, problem.d))
            self._restart(self._solve_all(cur, i + 1, "iSAM2 re-bootstrap"), i + 1)
            st = self.st
            idx = list(range(base, base + n_new))  # a fresh solver numbers the factors as graph_all does
        else:
            self._push(g, n_new, refresh)
            if refresh:  # round i-1's arrival factors were replaced: their new indices in the solver
                self._arrival_idx[i - 1] = ([int(idx[n_new + k]) for k in range(redo.size())],
                                            self._arrivals_prev[2])
        # where round i's arrival factors are: in the solver, in graph_all
        self._arrivals_prev = (i, [int(idx[k]) for k in mine], [base + k for k in mine])
        self._arrival_idx[i] = (self._arrivals_prev[1], self._arrivals_prev[2])
        self.update_ms.append(1e3 * (time.perf_counter() - tu))
        self.update_cpu_ms.append(1e3 * (time.process_time() - tc))
        self.n_rounds = i + 1
        # keep the latest pose and offset for the next prediction (a fresh solver: the whole estimate is there)
        if rebootstrapped:
            self.read_round(st, i)
        else:
            self._read_new(st, i, v)
        self.st = st
        if self.lag_s > 0 and i >= self._stale_next:
            # once rounds have left the window iSAM2 keeps the speakers where they were linearised (the marginal
            # factor holds them), so every later arrival is linearised, and its robust weight computed, at that
            # point: a map that moves on from it by centimetres (one known speaker, echoes) ran off by metres
            if self._relinearize_stale(i + 1, STALE_TRACKING_M):
                self.tracking_resolves += 1
                self._stale_every *= 2  # each re-solve solves every round so far: fewer while the map still moves
                self.read_round(self.st, i)
            self._stale_next = i + self._stale_every
        if problem.rounds.t_s[i] >= self._mirror_next_s:
            self._check_mirrors(i + 1)

    def _check_mirrors(self, n: int, final: bool = False) -> list[int]:
        """Move speakers to the mirror side of the path where rounds [0, n) say so; re-solve then.

        The bootstrap window's path is often too flat to tell a speaker from its
        mirror image (:mod:`fgslam.backend.mirror`); once the path has left its
        plane the arrivals decide, and a speaker on the wrong side cannot cross
        it by iSAM2's small steps. Where the mirror side is a candidate, every
        factor so far is solved in batch from both sides, and when a speaker
        moves iSAM2 restarts at that optimum (``info["mirror_moves"]`` counts the
        moves, ``info["mirror_resolves"]`` the restarts). The next check
        comes when the recording has doubled (a path that grows adds sides to
        tell apart): a few checks, each reading the whole estimate; while
        tracking only likely candidates are solved (``TRACKING_PATH_GAIN``),
        ``final``: every one. Returns the speakers whose side the arrivals do
        not decide.
        """
        problem = self.problem
        t0 = float(problem.rounds.t_s[0])
        self._mirror_next_s = t0 + 2.0 * (float(problem.rounds.t_s[n - 1]) - t0)
        if self._mirror_n == (n, True) or self._mirror_n == (n, final):
            return self._mirror_ambiguous  # these rounds were checked already (at least as thoroughly)
        self._mirror_n = (n, final)
        # a path far from any plane has no mirror images: decided on the tracker's own state, before reading the
        # whole estimate from the solver (that read cost 58 ms at 4000 rounds, growing with the recording)
        if clearly_not_flat(problem, self.st, n):
            self._mirror_ambiguous = []
            return []
        cur = self.current(self.st, n)
        st = self._merge(self.st, cur, n)  # smoothed as far as the solver holds the rounds
        for j in np.nonzero(problem.active & ~problem.known)[0]:  # the current speaker segment's
            st.speakers_m[j] = self.speaker(int(j))
            if problem.latency_free[j]:
                st.latency_m[j] = self.isam.calculateEstimateDouble(self._rekey.get(D(int(j)), D(int(j))))
        new, moved, ambiguous = resolve_mirrors(
            problem, st, n, cur, lambda v: self._solve_all(v, n, "iSAM2 mirror check", EXPLORE_CONVERGED_M),
            self.graph_all.error, optimal=False, min_path_gain=-np.inf if final else -TRACKING_PATH_GAIN)
        self.mirror_moves += len(moved)
        if moved:  # a new solver at the batch optimum with the moved speakers (else iSAM2 keeps its own)
            self.mirror_resolves += 1
            self._restart(new, n)
            self.read_round(self.st, n - 1)  # the new solver's estimate of the latest round, as after a re-bootstrap
        self._mirror_ambiguous = ambiguous
        return ambiguous

    def _grown(self, n: int) -> State:
        """:func:`grow` of the latest estimate to ``n`` rounds, a new state, without copying every round.

        Its round arrays are the first ``n`` rows of buffers with room
        (:class:`~fgslam.backend.measurements.Columns`), shared with the latest estimate's; :func:`grow` copied them
        all, every round. So ``self.st`` is live: the next :meth:`add_round`
        writes its new row and, with a fixed lag, the rows of rounds leaving the
        window (their last estimate) into the arrays an earlier ``self.st``
        shares; copy a state to keep it.
        """
        st, cols = self.st, self._room
        k = len(st.bias_m)
        if n <= k:
            return st.copy()
        arrays = {"position_m": st.position_m, "yaw_rad": st.yaw_rad, "bias_m": st.bias_m}
        if not all(cols.holds(name, a) for name, a in arrays.items()):
            cols.reset()  # a state from elsewhere (bootstrap, re-solve): its rows are taken over
        new = {name: cols.append(name, a, np.zeros((n - k,) + a.shape[1:])) for name, a in arrays.items()}
        return State(new["position_m"], new["yaw_rad"], st.speakers_m, new["bias_m"], st.latency_m)

    def _push(self, g: gtsam.NonlinearFactorGraph, n_new: int, refresh: bool) -> None:
        """Round i's factors (the first ``n_new`` of ``g``) into graph_all, the refreshed ones in place."""
        if n_new == g.size():
            self.graph_all.push_back(g)  # one call (each factor alone: 3 us apiece)
        else:
            for k in range(n_new):
                self.graph_all.push_back(g.at(k))
        if refresh:
            for k, pos in enumerate(self._arrivals_prev[2]):
                self.graph_all.replace(pos, g.at(n_new + k))

    def _arrival_factors(self, i: int) -> gtsam.NonlinearFactorGraph:
        """The arrival (range) factors of round ``i`` alone, with its current sensor offsets."""
        out = gtsam.NonlinearFactorGraph()
        g = self.problem.round_factors(i, i + 1)
        for k in range(g.size()):
            if self._is_arrival(g.at(k)):
                out.push_back(g.at(k))
        return out

    @staticmethod
    def _is_arrival(f) -> bool:
        # of a round's factors only the arrivals touch a speaker (ties touch two and come last)
        keys = f.keys()
        return len(keys) == 3 and chr(gtsam.Symbol(keys[1]).chr()) == "l"

    def finish(self) -> gtsam.Values:
        """Final iterations; the estimate of every round so far and of the speakers and latencies.

        iSAM2 iterates to convergence (:meth:`_converge`, completed by LM of every
        factor where its steps stop short: :meth:`_complete`); with echoes everything
        is solved again in batch through the Huber optimum (:meth:`_huber_detour`),
        as the batch does after its first solve (without odometry after the
        within-round motion is taken from the estimate, the refit's pass 0, as
        there); the noise model is
        refitted there as the batch does next
        (:meth:`refit_noise`), and iSAM2 iterates to convergence again; without
        odometry the estimate is polished (:meth:`_polish`) before each noise fit
        and at the end, where the batch polishes its solution. Fixed
        lag, before and after the refit: when a speaker has moved more than
        ``STALE_LINEARIZATION_M`` from the linearisation point the marginal
        prior fixed it at, everything is re-solved in batch
        (``info["final_resolves"]``); marginalised rounds keep their last
        estimate. The iterations stop once none moves a coordinate by more than
        ``CONVERGED_M`` (``info["final_iterations"]`` counts them): with the
        robust kernels each step is only 0.5-0.85 of the previous one
        (:func:`fgslam.backend.optimize._iterate`), and the former three
        iterations left the estimate up to 1-3 cm short of its optimum.
        """
        n = self.n_rounds
        warn_ambiguous(self.problem, self._check_mirrors(n, final=True), self.mirror_info)
        # fixed lag: speakers that moved on after rounds left the window are solved again in batch, so that
        # the noise refit starts from the optimum, and again after it, so that the smoother ends linearised
        # near the optimum; iSAM2's own iterations before the refit too: the batch fits the model at its
        # solution, and the 3D hall's estimate was 21 cm from it after the last update (full iSAM2)
        self.final_resolves += self._relinearize_stale(n)
        self._converge()
        # the gate decided once, here, as the batch decides it at its first solution
        detour = self._detour_due(n)
        first = int(detour and not self.problem.has_odometry)
        if first:
            self.refit_passes += self.refit_noise(range(1))  # the within-round motion from this estimate first
        if detour:
            self._huber_detour(n)
        self.refit_passes += self.refit_noise(range(first, refit_passes(self.problem)))
        self.final_resolves += self._relinearize_stale(n)
        result = self._complete(self._converge(), n)
        if self._unpolished and self._polish(n):  # (after a refit pass that kept the model: polished already)
            result = self.isam.calculateEstimate()
        if self.lag_s > 0:
            return self.current(self.st, n, result)
        for _ in range(self.acfg.final_relinearizations):
            # relinearise every factor at the estimate in a fresh iSAM2 and take one Gauss-Newton step
            self.isam = gtsam.ISAM2(self.params)
            self.isam.update(self.graph_all, result)
            result = self.isam.calculateBestEstimate()
        return result

    def _huber_detour(self, n: int) -> None:
        """Every factor so far solved in batch through the Huber optimum, then with the configured kernel, and
        the solver restarted there, as the batch solver does after its first solve
        (:func:`~fgslam.backend.solve.batch_refine`); ``info["final_huber_passes"]`` counts it. Run by
        :meth:`finish` when :meth:`_detour_due` (echoes in the far tails).

        Not with speaker segments (full iSAM2 past ``segment_rounds``): the
        Huber graph is built anew from the problem, without the segments' keys
        and ties that ``graph_all`` has. The gate is decided at iSAM2's
        estimate, in the batch at its first solution: near ``HUBER_DETOUR_SHARE``
        one may take the detour and the other not.
        """
        cur = self.current(self.st, n)
        self.final_huber_passes += 1
        huber = self._solve_all(cur, n, "iSAM2 finish (Huber)", graph=self.problem.batch_graph(self.frame, n, huber=True))
        back = self._solve_all(huber, n, "iSAM2 re-solve")
        # kept unless it ends worse than the estimate before it, as in the batch; that estimate is iSAM2's
        # converged one, not an LM optimum (one more whole solve), so this rejects a little less readily than
        # the batch does, which is enough for a detour that ran off (cost +27 % in docs/backend.md)
        if detour_ran_off(self.graph_all.error(cur), self.graph_all.error(back)):
            self.huber_detour_rejected += 1
            return
        self._restart(back, n)

    def _detour_due(self, n: int) -> bool:
        """Does the finish take the Huber detour (:meth:`_huber_detour`) at the current estimate? Never once
        speaker segments exist (:meth:`_huber_detour`)."""
        return not self._rekey and self.problem.huber_detour(self.problem.state(self.current(self.st, n), n,
                                                                                self.st), n)

    def _complete(self, result: gtsam.Values, n: int) -> gtsam.Values:
        """LM of every factor from iSAM2's last estimate ``result``; where it moves on, the solver restarted there.

        iSAM2's steps are Gauss-Newton steps on the robust costs: along a weak
        direction they fall below ``CONVERGED_M`` (or go up and down) while the
        cost still falls (2d-5spk-noodo: 5.4 cm from the batch solution, its
        own factors' error 3.3 above their LM optimum). LM from there is
        damped and iterates to its convergence; at an optimum it stops after
        a step or two (``info["final_lm"]`` counts the calls that moved the
        estimate by more than ``CONVERGED_M``).
        """
        cur = self.current(self.st, n, result)
        solved = self._solve_all(cur, n, "iSAM2 finish (LM)")
        if largest_change(cur, solved) <= CONVERGED_M:
            return result
        self.final_lm += 1
        self._restart(solved, n)
        return solved

    def _polish(self, n: int) -> bool:
        """Without odometry: each round (and pair of neighbours) of the estimate re-solved alone from several
        starts (:func:`~fgslam.backend.polish.polish_rounds`), as the batch does before each model fit and at
        its end; where rounds moved, LM of every factor from there and the solver restarted at its optimum.
        Whether any moved (``info["polished_rounds"]`` counts them)."""
        cur = self.current(self.st, n)
        polished, moved = polish_rounds(self.problem, self.graph_all, cur, n)
        self.polished_rounds += len(moved)
        self._unpolished = False
        if moved:
            self._restart(self._solve_all(polished, n, "iSAM2 finish (polish)"), n)
        return bool(moved)

    def _converge(self) -> gtsam.Values:
        """iSAM2's own iterations until no coordinate moves by more than ``CONVERGED_M``; the estimate.

        Full iSAM2: up to ``final_iterations`` forced relinearisations with a full
        back-substitution; an undamped Gauss-Newton step on robust costs can
        overshoot, so the one with the lowest error of the whole graph is
        returned, and they stop after ``FINAL_PATIENCE`` in a row that did not
        lower it (stopping at the first one left 2d-6spk-lat 2.5 cm from batch,
        with three 0.87 cm); the solver itself stays at the last iterate (up to
        ``FINAL_PATIENCE`` steps past the best), where :meth:`refit_noise` and the
        sigmas read it. Fixed lag: the same on the smoother's iSAM2, the error
        that of its factors; its window's estimate is returned. A failed
        iteration keeps the last estimate.
        """
        # fixed lag: the same iterations on the smoother's own iSAM2 (no keys come or go) and its factors
        # (the marginal prior of the rounds that left); its thresholds alone stopped 3.6 cm short along the
        # weak direction without odometry (2d-4spk-noodo-lat)
        isam = self.isam if self.lag_s <= 0 else self.isam.getISAM2()
        error = self.graph_all.error if self.lag_s <= 0 else isam.getFactorsUnsafe().error
        result = prev = isam.calculateBestEstimate()  # full back-substitution, no wildfire threshold
        err, worse = error(result), 0
        for _ in range(self.acfg.final_iterations):
            try:
                isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
            except RuntimeError as exc:
                log.warning("iSAM2 final iteration failed (%s); keeping the last estimate", _one_line(exc, 100))
                break
            cand = isam.calculateBestEstimate()
            e = error(cand)
            self.final_iterations_run += 1
            step = largest_change(prev, cand)
            prev = cand
            if e < err:
                result, err, worse = cand, e, 0
            else:
                worse += 1
            if step < CONVERGED_M or worse >= FINAL_PATIENCE:
                break
        return result

    def refit_noise(self, which: range | None = None) -> int:
        """The batch solve's noise model at the current estimate; the number of passes that changed it.

        Parameters
        ----------
        which : range, optional
            The passes to run (default: all, ``range(refit_passes(problem))``); the finish runs
            pass 0 (without odometry: the within-round motion) before the Huber detour, the rest after it.

        As :func:`fgslam.backend.solve.batch_refine` does after its first solve:
        each speaker's range sigma from the residuals of every round so far,
        the late-side kernel's weights (``[graph] late_robust_k``), and without
        odometry the motion within each round from the track; then the arrival
        factors of the rounds still in the solver are replaced by ones with that
        model (one update) and iterated to convergence (:meth:`_converge`). Up to
        :func:`refit_passes` passes, as the batch (:func:`refit_model`). The latency links of the
        rounds in the solver are removed and added again unchanged in the same
        update, so that iSAM2 may order every key freely (see below). With a
        fixed lag and rounds already marginalised (the smoother holds them only
        as a linear prior with the old model), each pass is a batch re-solve of
        ``graph_all`` with the new model instead (:meth:`_resolve_all`, counted
        in ``info["final_resolves"]``). Run by :meth:`finish`; the rounds added
        after it use the new model too.
        """
        problem, n = self.problem, self.n_rounds
        passes = 0
        for p in which if which is not None else range(refit_passes(problem)):
            if p >= int(not problem.has_odometry):  # each noise fit where the batch fits it: at the polished optimum
                self._polish(n)
            st = problem.state(self.current(self.st, n), n, self.st)
            if not refit_model(problem, st, n, p):
                break
            passes += 1
            self._unpolished = True
            est = self.isam.calculateEstimate()
            rounds = [i for i in sorted(self._arrival_idx) if i < n]
            live = [i for i in rounds if est.exists(X(i))]
            if not live:
                break
            problem.velocity_offsets(st, rounds[0], n)
            g, remove, where = gtsam.NonlinearFactorGraph(), [], []
            for i in rounds:
                solver_idx, pos = self._arrival_idx[i]
                new = self._arrival_factors(i)
                for k in range(new.size()):
                    old_keys = list(self.graph_all.at(pos[k]).keys())  # the segment's speaker keys
                    f = new.at(k)
                    f = f if list(f.keys()) == old_keys else f.rekey(old_keys)
                    # marginalised rounds: the new model only in graph_all, for a batch re-solve
                    self.graph_all.replace(pos[k], f)
                    if est.exists(X(i)):
                        g.push_back(f)
                if est.exists(X(i)):
                    remove += solver_idx
                    where.append((i, len(pos)))
            cur = self.current(self.st, n)
            if not est.exists(X(0)):
                # fixed lag, rounds gone: the smoother holds them only as a linear prior with the old model, so
                # solve everything again in batch, as the batch solver does after each refit
                log.info("iSAM2: noise model refitted with rounds marginalised; re-solving in batch")
                self.final_resolves += 1
                self._resolve_all(cur, n)
                continue
            # the latency links go out and back in unchanged: with only the arrivals new, iSAM2 orders their
            # keys (X, L, C) last and eliminates B and D first, through the 1e-5 m links, and Cholesky fails
            # ("indeterminate ... near c..."); with every key observed the ordering is free (COLAMD)
            link_idx, links = self._latency_links()
            g.push_back(links)
            remove += link_idx
            try:
                if self.lag_s <= 0:
                    idx = list(self.isam.update(g, gtsam.Values(), remove).getNewFactorsIndices())
                else:
                    self.isam.update(g, gtsam.Values(), self._timestamps(gtsam.Values(), n - 1), remove)
                    idx = list(self.isam.getISAM2Result().getNewFactorsIndices())
            except RuntimeError as exc:
                # the exchange left iSAM2 indeterminate: a batch solve of everything with the new model
                log.warning("iSAM2 noise refit failed (%s); re-bootstrapping with a batch solve", _one_line(exc, 100))
                self.rebootstraps += 1
                self._resolve_all(cur, n)
            else:
                a = 0
                for i, cnt in where:
                    self._arrival_idx[i] = ([int(x) for x in idx[a:a + cnt]], self._arrival_idx[i][1])
                    a += cnt
            if self._arrivals_prev is not None and self._arrivals_prev[0] in self._arrival_idx:
                self._arrivals_prev = (self._arrivals_prev[0], *self._arrival_idx[self._arrivals_prev[0]])
            self._complete(self._converge(), n)  # the next pass fits the model at the optimum, as the batch does
            log.info("iSAM2: noise model refitted, arrival factors of %d rounds replaced", len(live))
        return passes

    def _latency_links(self) -> tuple[list[int], gtsam.NonlinearFactorGraph]:
        """The latency links ``C(i*J+j) - B(i) - D(j) = 0`` in the solver: their indices there, and the factors."""
        J = self.problem.J
        factors = self.isam.getFactorsUnsafe() if self.lag_s <= 0 else self.isam.getFactors()
        idx, out = [], gtsam.NonlinearFactorGraph()
        for k in range(factors.size()):
            f = factors.at(k)
            if f is None or f.size() != 3:  # removed slots are empty
                continue
            c, b, d = (gtsam.Symbol(key) for key in f.keys())
            link = (chr(c.chr()), chr(b.chr()), chr(d.chr())) == ("c", "b", "d")
            if link and c.index() == b.index() * J + d.index() % J:
                idx.append(k)
                out.push_back(f)
        return idx, out

    def _resolve_all(self, cur: gtsam.Values, n: int) -> None:
        """A batch solve of every factor so far from ``cur``, and a new solver at its optimum."""
        self._restart(self._solve_all(cur, n, "iSAM2 re-solve"), n)

    def _solve_all(self, cur: gtsam.Values, n: int, what: str, converged_m: float = CONVERGED_M,
                   graph: gtsam.NonlinearFactorGraph | None = None) -> gtsam.Values:
        """The optimum of every factor so far (rounds [0, n)), by LM from ``cur`` (``what``: for its messages);
        of ``graph`` instead when given."""
        problem = self.problem
        return levenberg_marquardt(self.graph_all if graph is None else graph, cur, self.gcfg.max_iterations,
                                   self.gcfg.relative_tol,
                                   lambda: problem.weak_priors(problem.state(cur, n, self.st), n, 10.0), what,
                                   converged_m=converged_m)[0]

    def _restart(self, cur: gtsam.Values, n: int) -> None:
        """A new solver of every factor so far at ``cur`` (an optimum of them)."""
        problem = self.problem
        self.st = self._merge(self.st, cur, n)
        frozen, self.frozen = self.frozen, 0
        self._start(self.graph_all, cur, lambda: problem.weak_priors(self.st, n, 10.0))
        self.frozen = max(self.frozen, frozen)  # rounds read ahead of their marginalisation stay read
        # a fresh solver numbers the factors as graph_all does
        self._arrival_idx = {r: (list(q), list(q)) for r, (_, q) in self._arrival_idx.items()}
        if self._arrivals_prev is not None and self._arrivals_prev[0] in self._arrival_idx:
            self._arrivals_prev = (self._arrivals_prev[0], *self._arrival_idx[self._arrivals_prev[0]])

    def _relinearize_stale(self, n: int, tol_m: float = STALE_LINEARIZATION_M) -> bool:
        """Fixed lag: a batch re-solve (:meth:`_resolve_all`) when a speaker is further than ``tol_m`` from its
        linearisation point; whether it ran."""
        stale = self.stale_linearization_m()
        if stale <= tol_m:
            return False
        log.info("iSAM2: a speaker is %.1f cm from its fixed linearisation point; re-solving in batch", 100 * stale)
        self._resolve_all(self.current(self.st, n), n)
        return True

    def stale_linearization_m(self) -> float:
        """Fixed lag: the largest distance of a speaker's estimate from its fixed linearisation point, m.

        0 with full iSAM2 and before any round left the window.

        The marginal prior of the rounds that left the window is linear: iSAM2
        never relinearises its variables (the speakers, latencies and first kept
        round) again, so a speaker that moves on afterwards is solved on a linear
        model of its ranges around the old point.
        """
        if self.lag_s <= 0:
            return 0.0
        lin = self.isam.getLinearizationPoint()
        if lin.exists(X(0)) and self.params.enableRelinearization:
            return 0.0  # nothing marginalised yet: iSAM2 relinearises every variable as usual
        # (a speaker first heard after the first chunk left is fixed only at a later marginalisation: read each time)
        get = lin.atPoint2 if self.problem.d == 2 else lin.atPoint3
        return max((float(np.linalg.norm(self.speaker(j) - np.asarray(get(key)))) for key, j in self._globals()
                    if chr(gtsam.Symbol(key).chr()) == "l" and lin.exists(key)), default=0.0)

    # ------------------------------------------------------------------ speaker segments
    def _globals(self) -> list[tuple[int, int]]:
        """(variable L(j) or D(j), its index j) of every speaker and latency in the graph."""
        p = self.problem
        return ([(L(int(j)), int(j)) for j in np.nonzero(p.active)[0]]
                + [(D(int(j)), int(j)) for j in np.nonzero(p.latency_free)[0]])

    def _new_segment(self, v: gtsam.Values, i: int) -> gtsam.NonlinearFactorGraph:
        """Start the next segment at round ``i``: new speaker and latency variables (into ``v``), and the ties.

        Every round sees every speaker, so with one variable per speaker each
        update would gather all factors on it (iSAM2 re-eliminates the speakers
        every time); with a variable per segment, only those of the current one.
        """
        p = self.problem
        self.segment += 1
        self._segment_start = i
        g = gtsam.NonlinearFactorGraph()
        for key, j in self._globals():
            old = self._rekey.get(key, key)
            new = gtsam.Symbol(chr(gtsam.Symbol(key).chr()), self.segment * p.J + j).key()
            if chr(gtsam.Symbol(key).chr()) == "l":
                pt = self.speaker(j)
                v.insert(new, pt)
                cls = gtsam.BetweenFactorPoint2 if p.d == 2 else gtsam.BetweenFactorPoint3
                g.add(cls(old, new, np.zeros(p.d), gtsam.noiseModel.Isotropic.Sigma(p.d, TIE_SIGMA_M)))
            else:
                insert_double(v, new, self.isam.calculateEstimateDouble(old))
                g.add(gtsam.BetweenFactorDouble(old, new, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, TIE_SIGMA_M)))
            self._rekey[key] = new
        return g

    def _segment_keys(self, g: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
        """``g`` with the speakers and latencies of the current segment in place of L(j), D(j)."""
        if not self._rekey:
            return g
        out = gtsam.NonlinearFactorGraph()
        for k in range(g.size()):
            f = g.at(k)
            keys = list(f.keys())
            new = [self._rekey.get(key, key) for key in keys]
            out.add(f if new == keys else f.rekey(new))
        return out

    # ------------------------------------------------------------------ the solver: iSAM2 or fixed-lag iSAM2
    def _start(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, fallback) -> None:
        if self.lag_s <= 0:
            self.isam = start_isam2(self.params, graph, values, fallback)
            return
        last = max(gtsam.Symbol(k).index() for k in values.keys() if chr(gtsam.Symbol(k).chr()) == "x")
        self.isam = start_isam2(self.params, graph, values, fallback,
                                lambda: gtsam.IncrementalFixedLagSmoother(self.lag_s, self.params),
                                self._timestamps(values, last))
        # rounds already past the lag leave at once, with the values they came with
        t = self._stamps(slice(0, last + 1))
        self.frozen = int(np.searchsorted(t, t[-1] - self.lag_s, side="left"))

    def _stamps(self, rounds: slice | np.ndarray) -> np.ndarray:
        """Smoother times of ``rounds`` (a slice or indices): their pose time, rounded up to the end of its
        ``marginalize_every_s`` chunk, so rounds leave the window a chunk at a time, s.

        Making old rounds leaves of the Bayes tree re-eliminates the whole window: once a chunk, not once a
        round.
        """
        t = self.problem.rounds.t_s[rounds]
        c = min(self.acfg.marginalize_every_s, 0.5 * self.lag_s)
        if c <= 0:
            return t
        t0 = self.problem.rounds.t_s[0]
        return t0 + np.ceil((t - t0) / c - 1e-9) * c

    def _timestamps(self, values: gtsam.Values, i: int, one_round: bool = False) -> dict[int, float]:
        """Smoother time of each new key (its round's); speakers and latencies: that of round ``i``.

        ``one_round``: ``values`` hold round ``i``'s variables only (an update's), all at its time.
        """
        problem = self.problem
        if one_round:  # (reading each key's symbol cost more than the rest of the update's Python)
            latest = float(self._stamps(np.array([i]))[0])
            out = dict.fromkeys(values.keys(), latest)
        else:
            keys = list(values.keys())
            rounds = []  # each key's round
            for key in keys:
                sym = gtsam.Symbol(key)
                c, idx = chr(sym.chr()), sym.index()
                rounds.append(i if c in "ld" else 0 if c == "s" else idx // problem.J if c == "c" else idx)
            t = self._stamps(np.array(rounds + [i], dtype=np.int64))
            latest = float(t[-1])
            out = {key: float(tk) for key, tk in zip(keys, t)}
        for j in np.nonzero(problem.active)[0]:
            out[L(int(j))] = latest
        for j in np.nonzero(problem.latency_free)[0]:
            out[D(int(j))] = latest
        return out

    def _update(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, i: int, st: State,
                remove: list[int]) -> list[int]:
        """One solver update (removing the factors ``remove``); the solver's indices of the factors of ``g``."""
        if self.lag_s <= 0:
            result = self.isam.update(g, v, remove)
        else:
            # rounds leaving the window: keep their last estimate (they are marginalised in this update); the
            # first round that stays is read now too, as the marginalisation disturbs its neighbour's estimate
            t = self._stamps(slice(self.frozen, i + 1))  # (rounds before frozen have left already)
            first_kept = self.frozen + int(np.searchsorted(t, t[-1] - self.lag_s, side="left"))
            upto = min(first_kept + 1, i) if first_kept > self.frozen else self.frozen
            for m in range(self.frozen, upto):
                self.read_round(st, m)
            self.frozen = max(self.frozen, upto)
            self.isam.update(g, v, self._timestamps(v, i, one_round=True), remove)
            result = self.isam.getISAM2Result()
        self.relinearized += result.getVariablesRelinearized()
        return list(result.getNewFactorsIndices())

    # ------------------------------------------------------------------ reading the estimate
    def read_round(self, st: State, i: int) -> None:
        """Pose and emission offset of round ``i`` from the solver into ``st``."""
        pose = (self.isam.calculateEstimatePose2 if self.problem.d == 2 else self.isam.calculateEstimatePose3)(X(i))
        self._store(st, i, pose, self.isam.calculateEstimateDouble(B(i)))

    def _store(self, st: State, i: int, pose, bias_m: float) -> None:
        """Round ``i``'s pose (Pose2 / Pose3) and emission offset (m) into ``st``."""
        if self.problem.d == 2:
            st.position_m[i] = (pose.x(), pose.y())
            st.yaw_rad[i] = pose.theta()
        else:
            st.position_m[i] = pose.translation()
            st.yaw_rad[i] = pose.rotation().yaw()
        st.bias_m[i] = bias_m

    def _read_new(self, st: State, i: int, v: gtsam.Values) -> None:
        """Pose and emission offset of round ``i``, just added with the values ``v``, into ``st``.

        The same estimate as :meth:`read_round` (to rounding), from the round's
        marginals in the Bayes tree -- its cliques were just eliminated, at the
        top -- and its linearisation point ``v``. Reading any estimate makes
        iSAM2 back-substitute every clique changed since the last read, and
        every clique holds the speakers, whose change stops nothing: the whole
        window, 0.6 ms a round (iSAM2 does it anyway at each relinearisation
        check, every ``relinearize_skip`` updates, if any).
        """
        isam = self.isam if self.lag_s <= 0 else self.isam.getISAM2()
        try:
            # the mean of their joint marginal: one call instead of a marginalFactor each (this method 93 instead of
            # 105 us a round on the 10-minute recording)
            delta = isam.joint(X(i), B(i)).optimize()
            dx, db = delta.at(X(i)), float(delta.at(B(i))[0])
        except RuntimeError:  # a clique marginal that does not eliminate: iSAM2's own estimate
            self.read_round(st, i)
            return
        pose = (v.atPose2 if self.problem.d == 2 else v.atPose3)(X(i)).retract(dx)
        self._store(st, i, pose, v.atDouble(B(i)) + db)

    def current(self, st: State, n: int, window: gtsam.Values | None = None) -> gtsam.Values:
        """The estimate of rounds [0, n) and the globals: the solver's (or ``window``), plus the frozen rounds
        from ``st``."""
        problem = self.problem
        cur = self.isam.calculateEstimate() if window is None else gtsam.Values(window)
        gone = self.frozen
        while gone > 0 and cur.exists(X(gone - 1)):  # read ahead of its marginalisation, still in the window
            gone -= 1
        if gone:
            if problem.latency_free.any():  # the frozen rounds' C = B + D with the latest latencies
                st = st.copy()
                for j in np.nonzero(problem.latency_free)[0]:
                    st.latency_m[j] = cur.atDouble(D(int(j)))
            cur.insert(problem.values(st, 0, gone, False))
            if problem.start_delta is not None and not cur.exists(S(0)):
                cur.insert(S(0), problem.pose(st.position_m[0], st.yaw_rad[0]).compose(problem.start_delta))
        return cur

    def speaker(self, j: int) -> np.ndarray:
        """Current estimate of speaker ``j``, (d,) m."""
        get = self.isam.calculateEstimatePoint2 if self.problem.d == 2 else self.isam.calculateEstimatePoint3
        return np.asarray(get(self._rekey.get(L(int(j)), L(int(j)))))

    def speaker_sigmas(self) -> dict[int, np.ndarray]:
        """Marginal one-sigma per axis of every mapped speaker, (d,) m (speakers without one left out)."""
        out = {}
        for j in np.nonzero(self.problem.active)[0]:
            key = self._rekey.get(L(int(j)), L(int(j)))  # the current segment's: near the root, cheap
            try:
                out[int(j)] = np.sqrt(np.diag(self.isam.marginalCovariance(key)))
            except RuntimeError:
                pass
        return out

    def pose_sigmas(self) -> list[list[float]] | None:
        """Marginal position sigmas (d,) m of every round (full iSAM2 only; None with a lag)."""
        if self.lag_s > 0:
            return None
        at = self.isam.calculateEstimatePose3 if self.problem.d == 3 else self.isam.calculateEstimatePose2
        out: list = []
        for i in range(self.n_rounds):
            try:
                out.append(position_sigma_m(at(X(i)), self.isam.marginalCovariance(X(i))))
            except RuntimeError:  # not determined: no sigma rather than a crash
                out.append(None)
        return out

    def info(self) -> dict:
        """Solver figures for ``Estimate.info``."""
        return {"lag_s": self.lag_s, "marginalised_rounds": self.frozen if self.lag_s > 0 else 0,
                "speaker_segments": self.segment + 1,
                "bootstrap_rounds": self.bootstrap_rounds, "rebootstraps": self.rebootstraps,
                "noise_refit_passes": self.refit_passes, "final_resolves": self.final_resolves,
                "tracking_resolves": self.tracking_resolves, "relinearized_variables": self.relinearized,
                "final_huber_passes": self.final_huber_passes, "huber_detour_rejected": self.huber_detour_rejected,
                "final_iterations": self.final_iterations_run, "final_lm": self.final_lm,
                "polished_rounds": self.polished_rounds,
                "mirror_moves": self.mirror_moves, "mirror_resolves": self.mirror_resolves, **self.mirror_info,
                **update_stats(self.update_ms),
                "update_cpu_ms": update_stats(self.update_cpu_ms)["update_ms"],
                "predict_ms_median": float(np.median(self.predict_ms)) if self.predict_ms else 0.0}

    def _merge(self, st: State, values: gtsam.Values, n: int) -> State:
        """``st`` with rounds [0, n) and the globals from ``values``."""
        new = self.problem.state(values, n, st)
        out = grow(st.copy(), n)
        out.position_m[:n], out.yaw_rad[:n], out.bias_m[:n] = new.position_m, new.yaw_rad, new.bias_m
        out.speakers_m, out.latency_m = new.speakers_m, new.latency_m
        return out


def check_lag(acfg: Isam2Config, period_s: float, key: str = "[isam2] lag_s") -> None:
    """Refuse a lag (``acfg.lag_s``, from the setting ``key``) shorter than the factors reach (``ConfigError``);
    0 (full iSAM2) is fine."""
    # the clock and velocity factors reach two rounds back: those must still be in the window
    min_lag_s = MIN_LAG_PERIODS * period_s
    if 0 < acfg.lag_s < min_lag_s:
        raise ConfigError(f"{key} = {acfg.lag_s!r}, expected 0 (full iSAM2) or at least "
                          f"{MIN_LAG_PERIODS} emission periods ({min_lag_s:g} s)")


def refit_passes(problem: Problem) -> int:
    """Most model refits after a solve (:func:`refit_model`, passes ``0 .. n - 1``).

    The noise and ``LATE_PASSES`` more late-side fits, and without odometry first
    the within-round motion alone.
    """
    return LATE_PASSES + 1 + (not problem.has_odometry)


def refit_model(problem: Problem, st: State, n: int | None, p: int) -> bool:
    """Pass ``p`` of the model refit at the solution ``st``, as the batch and the tracker do it.

    Per-speaker noise from the residuals (first fitting pass), the late-side
    kernel's weights (every pass). Without odometry pass 0 only asks for the
    within-round motion from the solved track: before it, a round's motion came
    from the initial track (batch) or from the track as it was when the round
    came in (iSAM2; up to 28 mm off on 2d-5spk-noodo), and noise fitted at two
    solutions with differently stale motion differed between the solvers
    (docs/backend.md, "Convergence").

    Parameters
    ----------
    problem : Problem
        Its noise model (per-speaker sigmas, late-side weights) is changed in place.
    st : State
        The solution of rounds ``[0, n)`` (``n = None``: every round).
    p : int
        The pass, ``0 .. refit_passes(problem) - 1``.

    Returns
    -------
    bool
        True when the model changed: the caller then takes the within-round
        motion from ``st`` and solves again.
    """
    q = p - (not problem.has_odometry)
    if q < 0:
        return True
    changed = problem.refit_noise(st, n) if q == 0 else False
    return problem.fit_late_weights(st, n) or changed


def _value(v: gtsam.Values, key: int, d: int):
    c = chr(gtsam.Symbol(key).chr())
    if c in "xs":
        return v.atPose2(key) if d == 2 else v.atPose3(key)
    if c == "l":
        return v.atPoint2(key) if d == 2 else v.atPoint3(key)
    return v.atDouble(key)


def start_isam2(params: gtsam.ISAM2Params, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                fallback, make=None, timestamps: dict | None = None):
    """A new iSAM2 (or ``make()``, a fixed-lag smoother updated with ``timestamps``) holding ``graph``.

    When the system is indeterminate, weak priors (``fallback()``, added to ``graph``) make it determinate.
    """
    def start():
        isam = gtsam.ISAM2(params) if make is None else make()
        if timestamps is None:
            isam.update(graph, values)
        else:
            isam.update(graph, values, timestamps)
        return isam

    try:
        return start()
    except RuntimeError as exc:
        log.warning("iSAM2 bootstrap: %s; adding weak priors on every variable", _one_line(exc, 100))
    graph.push_back(fallback())
    try:
        return start()
    except RuntimeError as exc2:
        raise SolverError("iSAM2: the system is indeterminate even with weak priors "
                          f"({_one_line(exc2, 120)})") from None
