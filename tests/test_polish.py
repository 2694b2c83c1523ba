"""The per-round multi-start polish at the end of both solvers (no odometry).

Synthetic arrivals without odometry (30 s, 3 known speakers, 0.3 ms latencies
estimated, 10 % echoes, 20 us timing noise; seed 2). Tolerances (physical units):

* with the polish (before each noise fit and at the end, in both solvers), batch
  LM and iSAM2 (30 s lag) end with every pose and speaker within ``VS_BATCH_M``
  = 1 cm of each other (the issue's target; measured 0.27 mm). Without it two
  neighbouring rounds of this run end in another optimum of nearly the same
  cost in one solver, 23.4 mm apart (the test then fails; polish_rounds
  monkeypatched to return its input in both solver modules);
* the polish never raises the cost of the graph it is given (``graph.error``),
  and a round pushed ``PUSH_M`` = 3 cm off the batch optimum is brought back to
  within ``BACK_M`` = 1 mm of it, the whole graph's cost falling.

Not every seed agrees this closely: seeds 1-6 of this setting end 0.1 / 0.3 /
9.8 / 7.2 / 9.0 / 0.2 mm apart (without the polish 10.4 / 23.4 / 13.2 / 0.8 /
5.3 / 8.2 mm); the rest is where the two solvers fitted different late-side
weights (docs/backend.md, "Per-round multi-start polish").
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

import fgslam.backend.solve as solve
from fgslam.backend.graph import GraphConfig
from fgslam.backend.isam2 import Isam2Config
from fgslam.backend.polish import POLISH_MARGIN, polish_rounds
from fgslam.backend.synthetic import SyntheticConfig, make_dataset

VS_BATCH_M = 0.01
PUSH_M = 0.03
BACK_M = 1e-3


def _largest_difference(a, b) -> float:
    return max(float(np.linalg.norm(a.position_m - b.position_m, axis=1).max()),
               max(float(np.linalg.norm(a.speakers[s] - b.speakers[s])) for s in a.speakers))


@pytest.fixture(scope="module")
def no_odometry():
    ds, _ = make_dataset(SyntheticConfig(seed=2, duration_s=30.0, odometry=False, known_speakers=3, latency_ms=0.3,
                                         outlier_rate=0.1, arrival_sigma_s=20e-6))
    return ds, {"graph": GraphConfig(estimate_latency=True), "isam2": Isam2Config(progress=False)}


def test_batch_and_isam2_end_within_1cm_without_odometry(no_odometry):
    ds, cfg = no_odometry
    batch, est = solve.solve_batch(ds, cfg), solve.solve_isam2(ds, cfg)
    assert _largest_difference(batch, est) < VS_BATCH_M
    assert batch.info["polished_rounds"] > 0 and est.info["polished_rounds"] > 0


def test_polish_lowers_the_cost_and_finds_a_pushed_round_again(no_odometry, monkeypatch):
    ds, cfg = no_odometry
    kept = []
    refine = solve.batch_refine

    def keep(problem, *args, **kwargs):
        graph, result, final, info = refine(problem, *args, **kwargs)
        kept.append((problem, graph, result))
        return graph, result, final, info

    monkeypatch.setattr(solve, "batch_refine", keep)
    solve.solve_batch(ds, cfg)
    problem, graph, result = kept[0]
    n = len(problem.rounds)
    # at the batch's final optimum: nothing gets worse
    polished, _ = polish_rounds(problem, graph, result, n)
    assert graph.error(polished) <= graph.error(result) + 1e-9
    # one round pushed off its optimum comes back, and the whole graph's cost falls
    i = n // 2
    pushed = gtsam.Values(result)
    p = result.atPose2(X(i))
    pushed.update(X(i), gtsam.Pose2(p.x() + PUSH_M, p.y(), p.theta()))
    back, moved = polish_rounds(problem, graph, pushed, n)
    assert i in moved
    assert graph.error(back) < graph.error(pushed) - POLISH_MARGIN
    q = back.atPose2(X(i))
    assert np.hypot(q.x() - p.x(), q.y() - p.y()) < BACK_M



def test_unknown_clock_with_dropped_arrivals_solves():
    """Rounds left with one arrival and no clock factor on their offset: the polish skips them instead of
    solving an undetermined start (found in review: a LinAlgError traceback from ``fgslam run``)."""
    ds, _ = make_dataset(SyntheticConfig(seed=1, duration_s=15.0, odometry=False, known_speakers=3, latency_ms=0.3,
                                         outlier_rate=0.1, drop_rate=0.3, arrival_sigma_s=20e-6, clock="unknown"))
    cfg = {"isam2": Isam2Config(progress=False)}  # as ``fgslam run`` solves it (the dataset's clock)
    for est in (solve.solve_batch(ds, cfg), solve.solve_isam2(ds, cfg)):
        truth = np.array([np.interp(est.t_s, ds.truth.trajectory.t_s, ds.truth.trajectory.position_m[:, a])
                          for a in range(2)]).T
        assert np.sqrt(np.mean(np.sum((est.position_m - truth) ** 2, axis=1))) < 0.10  # measured 5.0 cm (4.97 without the polish)
