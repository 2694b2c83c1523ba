"""The online estimator's per-round shortcuts give what the general code gives (synthetic arrivals, known truth).

Tolerances (physical units):

* the pose read from the new round's marginals (:meth:`Isam2Tracker._read_new`)
  equals iSAM2's own estimate of it within ``READ_M`` = 1 um (the same numbers
  computed another way: rounding only, measured 10 nm);
* the one-round prediction (:func:`predict_round`) is that of
  :func:`propagate` with one-round blocks within ``PREDICT_M`` = 1 mm (its
  annealing starts later; a millimetre is below iSAM2's relinearisation threshold),
  and, in the median, within ``PREDICT_ESTIMATE_M`` = 3 cm of iSAM2's estimate of
  that round (one round's four ranges against the whole graph; measured 0.5-1.7 cm);
* with 10 % late echoes and one known speaker, every pose as streamed stays within
  ``LIVE_ECHO_M`` = 10 cm of the batch solution (measured 4.2 cm at the default
  15 s lag, 2.5 cm at 30 s; 3.2 m at 30 s when the prediction was the annealed
  Huber fit alone);
* on another seed of that run at a 30 s lag, where the map moves on by
  centimetres after the first rounds left the window, the poses as streamed stay
  within ``LIVE_STALE_M`` = 5 cm of the batch solution in the median and
  ``LIVE_STALE_MAX_M`` = 50 cm at most (measured 1.9 cm and 0.24 m; 14 cm and
  0.88 m without the re-solve when a speaker is more than 3 cm from its fixed
  linearisation point; at the default 15 s lag 3.0 cm and 0.49 m);
* the rounds of a :class:`GrowingProblem` fed one round at a time equal those
  built in one go, exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import B, X

from fgslam.backend.graph import GraphConfig
from fgslam.backend.init import InitConfig, predict_round, propagate
from fgslam.backend.isam2 import Isam2Config
from fgslam.backend.measurements import build_rounds
from fgslam.backend.solve import solve_batch
from fgslam.backend.synthetic import SyntheticConfig, make_dataset
from fgslam.online.session import GrowingProblem, OnlineConfig, OnlineSession, concat_rounds
from fgslam.online.source import OdometryStream
from fgslam.tools.dataset import Arrivals, replace
from frontend.stream import Arrival

READ_M = 1e-6
PREDICT_M = 1e-3
PREDICT_ESTIMATE_M = 0.03
LIVE_ECHO_M = 0.10
LIVE_STALE_M = 0.05
LIVE_STALE_MAX_M = 0.50


def _dataset(dimension: int, odometry: bool, seed: int = 3):
    cfg = SyntheticConfig(seed=seed, dimension=dimension, duration_s=25.0, known_speakers=4 if not odometry else 2)
    ds, truth = make_dataset(cfg)
    return (ds if odometry else replace(ds, odometry=None)), truth


def _groups(ds):
    arr = ds.arrivals
    bounds = np.searchsorted(arr.round, np.unique(arr.round))
    for a, b in zip(bounds, list(bounds[1:]) + [len(arr)]):
        yield ([Arrival(int(arr.round[m]), int(arr.speaker[m]), float(arr.t_s[m]), 20.0, 1.0, 0.0)
                for m in range(a, b)], float(arr.t_s[a:b].max()) + 0.02)


def _session(ds, lag_s: float = 30.0):
    sections = {"graph": GraphConfig(), "init": InitConfig(window_rounds=60),
                "isam2": Isam2Config(progress=False), "online": OnlineConfig(lag_s=lag_s)}
    return OnlineSession(ds, sections, OdometryStream(ds.odometry) if ds.odometry is not None else None)


# the 25 s recordings are shorter than a 30 s lag: the 1 s lags marginalise rounds as they go
@pytest.mark.parametrize("dimension, odometry, lag_s", [(2, True, 30.0), (2, True, 0.0), (3, True, 30.0),
                                                        (2, False, 30.0), (2, True, 1.0), (3, True, 0.0),
                                                        (2, False, 1.0)])
def test_new_pose_read_from_its_marginals_is_isam2s_estimate(dimension, odometry, lag_s):
    ds, _ = _dataset(dimension, odometry)
    session = _session(ds, lag_s)
    checked = 0
    for group, now_s in _groups(ds):
        tracking = session.tracking
        pose = session.add_round(group, now_s)
        if not tracking or pose is None:
            continue
        tracker, i = session.tracker, len(session.problem.rounds) - 1
        key = tracker._rekey.get(X(i), X(i))
        p = (tracker.isam.calculateEstimatePose2(key) if dimension == 2 else tracker.isam.calculateEstimatePose3(key))
        want = np.array([p.x(), p.y()]) if dimension == 2 else np.asarray(p.translation())
        assert np.abs(pose.position_m - want).max() < READ_M
        assert abs(tracker.st.bias_m[i] - tracker.isam.calculateEstimateDouble(B(i))) < READ_M
        checked += 1
    assert checked > 100


def _streamed_vs_batch(seed: int, lag_s: float = OnlineConfig.lag_s):
    """Distance of every pose as streamed from the batch solution (m), and the tracker: one known speaker, 10 %
    of the arrivals late by 0.3-4 ms, 40 s, odometry."""
    ds, _ = make_dataset(SyntheticConfig(seed=seed, outlier_rate=0.1, duration_s=40.0))
    session = OnlineSession(ds, {"isam2": Isam2Config(progress=False), "online": OnlineConfig(lag_s=lag_s)},
                            OdometryStream(ds.odometry))
    streamed = {}
    for group, now_s in _groups(ds):
        tracking = session.tracking
        pose = session.add_round(group, now_s)
        if tracking and pose is not None:
            streamed[len(session.problem.rounds) - 1] = pose.position_m
    batch = solve_batch(ds, {})
    assert len(streamed) > 200
    return np.array([np.linalg.norm(p - batch.position_m[i]) for i, p in streamed.items()]), session.tracker


def test_streamed_poses_with_echoes_stay_near_the_batch_solution():
    # four arrivals a round leave three that can fit a wrong pose exactly where their geometry is degenerate;
    # the prediction must not hand iSAM2 that pose
    err, _ = _streamed_vs_batch(4)
    assert err.max() < LIVE_ECHO_M


def test_streamed_poses_stay_near_the_batch_solution_after_rounds_leave_the_window():
    # the speakers' linearisation point is fixed once rounds are marginalised; the map moving on from it (the
    # scenario measured at a 30 s lag)
    err, tracker = _streamed_vs_batch(3, lag_s=30.0)
    assert tracker.tracking_resolves >= 1
    assert np.median(err) < LIVE_STALE_M and err.max() < LIVE_STALE_MAX_M

@pytest.mark.parametrize("dimension, odometry", [(2, True), (3, True), (2, False)])
def test_one_round_prediction_is_propagates(dimension, odometry):
    ds, _ = _dataset(dimension, odometry)
    session = _session(ds)
    groups = list(_groups(ds))
    for group, now_s in groups[:80]:
        session.add_round(group, now_s)
    problem, st0 = session.problem, session.tracker.st
    dist = []
    for i in range(20, len(problem.rounds)):  # each round predicted from the estimate of the one before
        st = st0.copy()
        want = propagate(problem, st, i, InitConfig(block_rounds=1), i + 1)
        predict_round(problem, st, i)
        assert np.abs(st.position_m[i] - want.position_m[i]).max() < PREDICT_M
        assert abs(st.bias_m[i] - want.bias_m[i]) < PREDICT_M
        assert abs(st.yaw_rad[i] - want.yaw_rad[i]) < 1e-9
        # and near iSAM2's estimate of the round (the solved graph: ranges, odometry, clock)
        dist.append(float(np.linalg.norm(st.position_m[i] - st0.position_m[i])))
    assert np.median(dist) < PREDICT_ESTIMATE_M


def test_growing_problem_rounds_equal_the_rounds_built_at_once():
    ds, _ = _dataset(2, True)
    arr = ds.arrivals
    cut = np.searchsorted(arr.round, np.unique(arr.round))

    def one(a: int, b: int):
        return build_rounds(replace(ds, arrivals=Arrivals(arr.round[a:b], arr.speaker[a:b], arr.t_s[a:b])))

    ends = list(cut[1:]) + [len(arr)]
    first = one(0, ends[29])
    problem = GrowingProblem(ds, first, GraphConfig())
    ref = first
    for a, b in zip(cut[30:], ends[30:]):
        more = one(a, b)
        problem.extend(more)
        ref = concat_rounds(ref, more)
    got = problem.rounds
    for name in ("k", "t_s", "round_idx", "speaker", "range_m", "dt_s", "odo_position_m", "odo_yaw_rad",
                 "sensor_offset_m"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    whole = GrowingProblem(ds, ref, GraphConfig())
    for name in ("mark", "m_idx", "m_start", "arrival_scale"):
        np.testing.assert_array_equal(getattr(problem, name), getattr(whole, name), err_msg=name)
    # the backend writes sensor offsets in place (into problem.rounds): the writes must survive the buffers
    # growing (reallocated when full) as more rounds come
    problem.rounds.sensor_offset_m[-1] = 1.25
    marked = len(problem.rounds.range_m) - 1
    for _ in range(3 * len(ends)):  # enough rounds to double every buffer at least once more
        problem.extend(one(cut[-1], ends[-1]))
    assert problem.rounds.sensor_offset_m[marked, 0] == 1.25
    assert len(problem.rounds.range_m) > 2 * len(ref.range_m)
