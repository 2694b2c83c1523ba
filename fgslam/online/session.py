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
4. after that, every round goes to the :class:`~fgslam.backend.isam2.Isam2Tracker`
   of ``solve_isam2``: predicted from the latest estimate, added with one
   update; an update that fails re-bootstraps from a batch solve of everything
   so far. By default iSAM2 runs as a fixed-lag smoother (``[online] lag_s``):
   rounds older than the lag are marginalised and keep their last estimate, so
   an update costs the same at any length of recording; and each round is
   linearised once, at its prediction (``[online] relinearize_skip``: no
   relinearisation check while streaming; the final iterations and the batch
   re-solves still relinearise);
5. at the end, the batch solve of :func:`~fgslam.backend.solve.solve_batch`
   (:func:`~fgslam.backend.solve.batch_refine`: LM, with echoes through the Huber
   optimum, noise refit, LM) started from iSAM2's last estimate
   (``[online] final_polish``) gives the batch solution;
   without it the result is iSAM2's own estimate after its final refinement
   (:meth:`~fgslam.backend.isam2.Isam2Tracker.finish`).

The model decisions of :class:`~fgslam.backend.graph.Problem` (mapped
speakers, reference speaker) are taken once, on the bootstrap window.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from fgslam.backend.graph import GraphConfig, Problem
from fgslam.backend.init import InitConfig
from fgslam.backend.isam2 import Isam2Config, Isam2Tracker, bootstrap_window, check_lag, check_relinearize_skip
from fgslam.backend.measurements import Columns, Rounds, build_rounds
from fgslam.backend.solve import batch_refine, estimate_from_state, marginals, round_ordering
from fgslam.config import check_ranges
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
    block_size: int = 512
    #: the tracker's fixed lag, s (0: full iSAM2), in place of ``[isam2] lag_s`` (the lag of ``fgslam run
    #: --backend isam2``, whose result is iSAM2's own): every update gathers each speaker's factors in the
    #: window, so a shorter lag is a cheaper update; with ``final_polish`` the written result is the batch
    #: polish's at any lag (docs/online.md, "Relinearisation and lag")
    lag_s: float = 15.0
    #: the tracker's relinearisation check every this many updates, in place of ``[isam2] relinearize_skip``;
    #: 0: none while streaming with a fixed lag (the final iterations and the batch re-solves -- stale
    #: linearisation, mirror checks, re-bootstraps -- still relinearise), ``[isam2] relinearize_skip`` in full
    #: iSAM2, which has no stale-linearisation re-solve. With a fixed lag a check, every fifth update, was
    #: half the update time; without it the live poses moved by under 1 mm in the median on the two 2D
    #: recordings (8 mm on the 3D hall, whose p95 and max were nearer) and were nearer on echo runs
    #: (docs/online.md, "Relinearisation while streaming")
    relinearize_skip: int = 0
    #: the status line is redrawn at most this often, s
    status_interval_s: float = 0.25
    #: the status line's speaker sigmas (iSAM2 marginals) are refreshed at most this often, s
    sigma_interval_s: float = 2.0
    #: after the stream, refine the last iSAM2 estimate with batch Levenberg-Marquardt over the whole graph
    #: (from a start that is already close, so a few iterations): the written results are then those of
    #: the batch solver; iSAM2 alone ends some millimetres away (relinearisation thresholds, robust weights)
    final_polish: bool = True

    def __post_init__(self) -> None:
        if self.block_size < 64:
            raise ConfigError(f"[online] block_size = {self.block_size}, expected at least 64 samples")
        if not self.lag_s >= 0:  # (NaN too)
            raise ConfigError(f"[online] lag_s = {self.lag_s!r}, expected 0 (full iSAM2) or a lag in seconds")
        check_relinearize_skip(self.relinearize_skip, "[online]")
        check_ranges("online", self, positive=("status_interval_s", "sigma_interval_s"))


class PoseUpdate(NamedTuple):
    """The estimate right after one round: round number, pose time (s), position (d,) m, yaw rad."""

    round: int
    t_s: float
    position_m: np.ndarray
    yaw_rad: float


def concat_rounds(a: Rounds, b: Rounds) -> Rounds:
    """Rounds ``a`` followed by rounds ``b`` (both built by :func:`build_rounds`, ``b`` later)."""
    cat = lambda x, y: None if x is None or y is None else np.concatenate([x, y])  # noqa: E731
    return Rounds(k=cat(a.k, b.k), t_s=cat(a.t_s, b.t_s), round_idx=cat(a.round_idx, b.round_idx + len(a)),
                  speaker=cat(a.speaker, b.speaker), range_m=cat(a.range_m, b.range_m), dt_s=cat(a.dt_s, b.dt_s),
                  odo_position_m=cat(a.odo_position_m, b.odo_position_m),
                  odo_yaw_rad=cat(a.odo_yaw_rad, b.odo_yaw_rad),
                  sensor_offset_m=cat(a.sensor_offset_m, b.sensor_offset_m), n_speakers=a.n_speakers,
                  dimension=a.dimension, snr_db=cat(a.snr_db, b.snr_db))


class GrowingProblem(Problem):
    """A :class:`Problem` whose rounds grow; the model decisions stay those of the first rounds."""

    def __init__(self, ds: Dataset, rounds: Rounds, cfg: GraphConfig):
        super().__init__(ds, rounds, cfg)
        self._columns = Columns()

    def extend(self, more: Rounds) -> None:
        """Append later rounds (their arrivals of unmapped speakers are not used, as in the batch)."""
        col, r = self._columns.append, self.rounds
        n_old, K_old = len(r.range_m), len(r)
        # the rounds, appended in place of concatenated copies: each round costs the same, however many before

        def grow(name: str, x: np.ndarray | None) -> np.ndarray | None:
            return None if x is None or getattr(r, name) is None else col(name, getattr(r, name), x)

        self.rounds = Rounds(k=grow("k", more.k), t_s=grow("t_s", more.t_s),
                             round_idx=grow("round_idx", more.round_idx + K_old),
                             speaker=grow("speaker", more.speaker),
                             range_m=grow("range_m", more.range_m), dt_s=grow("dt_s", more.dt_s),
                             odo_position_m=grow("odo_position_m", more.odo_position_m),
                             odo_yaw_rad=grow("odo_yaw_rad", more.odo_yaw_rad),
                             sensor_offset_m=grow("sensor_offset_m", more.sensor_offset_m), n_speakers=r.n_speakers,
                             dimension=r.dimension, snr_db=grow("snr_db", more.snr_db))
        # the new arrivals' SNR factors (those of the old ones are in their factors already); without SNR
        # weighting all 1, as _snr_scale gives, without its pass over every arrival so far
        scale = self._snr_scale()[n_old:] if self.cfg.snr_weighting else np.ones(len(more.range_m))
        self.arrival_scale = col("arrival_scale", self.arrival_scale, scale)
        # the new arrivals' marks and rounds' slices, appended: the old ones stay (``active`` is fixed), and
        # recomputing them all (a search over every round) made each round cost more than the one before
        mark = self.active[more.speaker]
        self.mark = col("mark", self.mark, mark)
        self.m_idx = col("m_idx", self.m_idx, n_old + np.nonzero(mark)[0])
        self.m_start = col("m_start", self.m_start,
                           n_old + np.searchsorted(more.round_idx, np.arange(1, len(more) + 1)))


class OnlineSession:
    """Incremental map and track: :meth:`add_round` per completed round, :meth:`estimate` at any time.

    Parameters
    ----------
    ds : Dataset
        Speakers, ``[emission]``, ``[start]``, odometry noise; its arrivals and
        odometry are not read (they come from the stream).
    sections : dict
        Typed config sections ``"graph"``, ``"init"``, ``"isam2"``, ``"online"`` (missing ones default; the
        tracker's lag is ``[online] lag_s``, not ``[isam2] lag_s``).
    odometry : OdometryStream, optional
        The platform's odometry, read only up to the stream time.
    """

    def __init__(self, ds: Dataset, sections: dict[str, Any], odometry: OdometryStream | None = None):
        self.gcfg: GraphConfig = sections.get("graph") or GraphConfig()
        self.icfg: InitConfig = sections.get("init") or InitConfig()
        ocfg: OnlineConfig = sections.get("online") or OnlineConfig()
        # the solver is [isam2]'s with the lag of [online] (fixed lag by default: bounded update cost on a
        # stream of any length)
        acfg = sections.get("isam2") or Isam2Config()
        if acfg.lag_s != Isam2Config.lag_s:
            log.warning("[isam2] lag_s = %g is the lag of fgslam run --backend isam2; the online tracker's is "
                        "[online] lag_s = %g", acfg.lag_s, ocfg.lag_s)
        # relinearisation: [online] relinearize_skip; 0: none with a fixed lag, [isam2]'s in full iSAM2 (which has
        # no stale-linearisation re-solve)
        skip = ocfg.relinearize_skip or (0 if ocfg.lag_s > 0 else acfg.relinearize_skip)
        if skip != acfg.relinearize_skip and acfg.relinearize_skip != Isam2Config.relinearize_skip:
            log.warning("[isam2] relinearize_skip = %d is fgslam run --backend isam2's; the online tracker's is "
                        "[online] relinearize_skip = %d%s", acfg.relinearize_skip, ocfg.relinearize_skip,
                        " (none while streaming)" if skip == 0 else "")
        self.acfg: Isam2Config = dataclasses.replace(acfg, lag_s=ocfg.lag_s, relinearize_skip=skip)
        check_lag(self.acfg, ds.emission.period_s, "[online] lag_s")  # before the stream opens, not at the bootstrap
        self.ds = replace(ds, arrivals=None, odometry=None)
        self.odometry = odometry if self.gcfg.use_odometry else None
        self.pending: Rounds | None = None  # rounds collected before the bootstrap
        self.problem: GrowingProblem | None = None
        self.tracker: Isam2Tracker | None = None
        self.found: list[Arrival] = []
        self.last_k: int | None = None
        self.dropped_rounds = 0
        self.bootstrap_s = 0.0
        self.bootstrap_round: int | None = None
        self.lag_s = self.acfg.lag_s
        self.final_polish = ocfg.final_polish

    # ------------------------------------------------------------------ state
    @property
    def n_rounds(self) -> int:
        """Rounds received (with at least one arrival)."""
        src = self.problem.rounds if self.problem is not None else self.pending
        return 0 if src is None else len(src)

    @property
    def tracking(self) -> bool:
        """True once bootstrapped: every new round gives a pose."""
        return self.tracker is not None

    @property
    def rebootstraps(self) -> int:
        """iSAM2 updates that failed and were replaced by a batch solve of everything so far."""
        return 0 if self.tracker is None else self.tracker.rebootstraps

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
            self.tracker.add_round(i)
        st = self.tracker.st
        return PoseUpdate(k, float(self.problem.rounds.t_s[i]), st.position_m[i].copy(), float(st.yaw_rad[i]))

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
        # the initial window of solve_isam2, on the rounds received so far
        st, n = bootstrap_window(problem, icfg, acfg)
        K = len(problem.rounds)
        # the batch bootstrap of solve_isam2, on the rounds received so far, then iSAM2
        self.problem, self.pending = problem, None
        self.tracker = Isam2Tracker(problem, gcfg, icfg, acfg)
        self.tracker.bootstrap(st, n)
        self.bootstrap_round = int(problem.rounds.k[n - 1])
        # rounds past the window (a stream that ended early bootstraps on fewer): one update each
        for i in range(n, K):
            self.tracker.add_round(i)
        self.bootstrap_s = time.perf_counter() - t0
        log.info("bootstrap: %d rounds solved in batch in %.2f s, tracking from round %d", n, self.bootstrap_s,
                 self.bootstrap_round)

    # ------------------------------------------------------------------ output
    def speakers(self, sigma: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Current speaker estimates: id -> (position (d,) m, one-sigma per axis (d,) m or None)."""
        if self.tracker is None:
            return {}
        sig = self.tracker.speaker_sigmas() if sigma else {}
        return {self.ds.speakers[j].id: (self.tracker.speaker(int(j)), sig.get(int(j)))
                for j in np.nonzero(self.problem.active)[0]}

    def estimate(self) -> Estimate:
        """The estimate of every round so far: the final batch polish (or iSAM2's final refinement), marginals.

        Before the bootstrap window is complete, bootstraps on what was received.

        Raises
        ------
        SolverError
            Too little data to estimate anything.
        """
        if self.tracker is None:
            self.bootstrap(float("inf"))
        problem, tracker = self.problem, self.tracker
        K = len(problem.rounds)
        # with the final polish, the batch solve is the final refinement: iSAM2's own (Isam2Tracker.finish: noise
        # refit, batch re-solves) would be replaced by it, and would leave it a refitted noise model to start
        # from instead of the bootstrap window's, where solve_batch starts; the refitted model depends on the
        # solution it is fitted at, so the polish then ended in another optimum (up to 1.2 cm from the batch's,
        # 1.4 mm in the median on the 10-minute replay, against 9.7 / 0.06 mm) and took 8 s longer
        result = tracker.current(tracker.st, tracker.n_rounds) if self.final_polish else tracker.finish()
        isam2 = problem.state(result, K, tracker.st)
        polish: dict = {}
        final = isam2
        if self.final_polish:
            # the batch solve of solve_batch (noise refit included), started from iSAM2's estimate; its
            # marginals too, so that everything written is the batch solver's
            t0 = time.perf_counter()
            start = problem.values(isam2, 0, K, True)
            ordering = round_ordering(problem, start)
            graph, values, final, lm = batch_refine(problem, tracker.frame, start, self.gcfg, ordering)
            marg = marginals(problem, graph, values, K, ordering)
            moved = np.linalg.norm(final.position_m - isam2.position_m, axis=1)
            polish = {"s": time.perf_counter() - t0, "iterations": lm.get("iterations"),
                      "huber_detour": lm.get("huber_detour", False),
                      "moved_max_m": float(moved.max()), "moved_median_m": float(np.median(moved)),
                      "speakers_moved_max_m": float(np.nanmax(np.linalg.norm(final.speakers_m - isam2.speakers_m,
                                                                             axis=1)))}
        info = {"backend": "online-isam2" if self.lag_s <= 0 else "online-fixed-lag", **tracker.info(),
                "bootstrap_s": self.bootstrap_s, "dropped_rounds": self.dropped_rounds,
                "error_final": lm["error_final"] if polish else tracker.graph_all.error(result),
                "final_polish": polish}
        if polish:  # the polish's mirror check decides what is written
            info["mirror_ambiguous"] = lm.get("mirror_ambiguous", [])
        if not polish:
            marg = tracker.speaker_sigmas()
            if self.gcfg.pose_covariance and self.lag_s <= 0:
                info["pose_sigma_m"] = tracker.pose_sigmas()
        return estimate_from_state(problem, final, marg, info)
