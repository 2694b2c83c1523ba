"""Mirror check: a speaker started on the wrong side of the microphone's path is moved across.

Synthetic 3D arrivals (6 speakers, 2 known, 10 us timing noise, odometry; seed 3, whose unknown speaker
S3 the least-squares solve cannot bring back from its mirror image by itself). Tolerances (physical units):
- a solved speaker reflected through the plane of the first 20 s of path (where LM alone stays) is moved
  back to within ``BACK_TOL_M`` = 2 cm of where it was; a speaker on the right side is not moved;
- a path at one height (z = 0.8 m): batch and iSAM2 name every unknown speaker ambiguous, and each is within
  ``FLAT_TOL_M`` = 10 cm of the truth or of its mirror image (measured 6-7 cm: from a flat path heights are
  weakly determined, a speaker 0.7 m off the plane 4 m away changes its range by 0.2 mm per mm of height);
  and when the last round's update already ran a (filtered) check, the finish still checks every candidate;
- batch on seed 6, whose initialisation leaves S3 mirrored: S3 is moved, every speaker within
  ``SPEAKER_TOL_M``;
- iSAM2 (30 s and 5 s lag) bootstrapped with S3 mirrored (its batch bootstrap stays there, 15 s of path)
  has every unknown speaker within ``SPEAKER_TOL_M`` = 5 cm of the truth after the first check, 10 s later
  (without the check: metres off), and none reported ambiguous at the finish;
- the same path with ``[graph] speaker_side`` = "above" / "below": nothing ambiguous, each unknown speaker
  within ``SIDE_TOL_M`` = 20 cm of the truth or its image, whichever is on that side (measured up to 16 cm:
  with every speaker below, S3's height settles 15 cm lower; the sides are 1.4-3.6 m apart);
- latencies estimated: a candidate start shifts the per-round combined offsets with the latency (graph
  error within 100x of the optimum's, not the 1e8 of exact links broken).
  The full batch solve brings this one back by itself; the 3D hall of ``experiments/bench/backend.py`` is
  the end-to-end case where it does not (3.4 m -> 0.23 m).
"""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import D, L

from fgslam.backend import isam2 as isam2_mod
from fgslam.backend import solve
from fgslam.backend.graph import GraphConfig
from fgslam.backend.init import InitConfig, sensor_positions
from fgslam.backend.isam2 import Isam2Config, Isam2Tracker, bootstrap_window
from fgslam.backend.mirror import _with_speaker, reflect, resolve_mirrors
from fgslam.backend.optimize import levenberg_marquardt
from fgslam.backend.synthetic import SyntheticConfig, make_dataset

BACK_TOL_M = 0.02
SPEAKER_TOL_M = 0.05
FLAT_TOL_M = 0.10
SIDE_TOL_M = 0.20
MIRRORED = 3  # S3, unknown


@pytest.fixture(scope="module")
def dataset():
    ds, _ = make_dataset(SyntheticConfig(seed=3, dimension=3, n_speakers=6, known_speakers=2, duration_s=40.0))
    return ds


def _mirrored(problem, st, n):
    """``st`` with speaker ``MIRRORED`` reflected through the plane of the path of rounds [0, n)."""
    m = problem.m_idx[problem.rounds.round_idx[problem.m_idx] < n]
    out = st.copy()
    out.speakers_m[MIRRORED] = reflect(st.speakers_m[MIRRORED], sensor_positions(problem, st, m))
    return out


def _flat_path_dataset():
    """A microphone at z = 0.8 m throughout (the room's height caps the path); S2, S4 above, S3 below it."""
    spk = [[0.3, 1.0, 2.5], [7.7, 2.0, 0.5], [4.0, 5.7, 2.2], [0.3, 4.5, 0.1], [7.7, 5.0, 2.6]]
    ds, _ = make_dataset(SyntheticConfig(seed=1, dimension=3, room_m=(8.0, 6.0, 1.2), speaker_positions=spk,
                                         known_speakers=2, duration_s=40.0))
    return ds


def test_reflect_mirrors_through_the_best_fitting_plane():
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(0, 5, 200), rng.uniform(0, 4, 200), 1.5 + rng.normal(0, 1e-3, 200)])
    s = np.array([1.0, 2.0, 2.7])
    assert np.allclose(reflect(s, p), [1.0, 2.0, 0.3], atol=0.01)
    assert np.allclose(reflect(reflect(s, p), p), s)


def test_mirrored_speaker_is_moved_back_and_a_right_one_is_not(dataset):
    problem = solve.make_problem(dataset, GraphConfig())
    K = len(problem.rounds)
    st, n = solve.initialize_window(problem, InitConfig())
    st = solve.propagate(problem, st, n, InitConfig())
    values = problem.values(st, 0, K, True)
    graph, result, solved, _ = solve.batch_refine(problem, st, values, GraphConfig(),
                                                  solve.round_ordering(problem, values))
    assert np.linalg.norm(solved.speakers_m[MIRRORED] - dataset.truth.speakers["S3"]) < SPEAKER_TOL_M

    def lm(v, g=graph):
        return levenberg_marquardt(g, v, 100, 1e-5, converged_m=1e-3)[0]

    same, moved, ambiguous = resolve_mirrors(problem, solved.copy(), K, result, lm, graph.error)
    assert same is result and moved == [] and ambiguous == []
    # the first 20 s: their path is flat enough that LM from the mirror side stays there
    n = 200
    window = problem.round_factors(0, n)
    window.push_back(problem.frame_factors("map", solved))
    wrong = _mirrored(problem, solved, n)
    start = lm(problem.values(wrong, 0, n, True), window)
    at = problem.state(start, n, wrong)
    assert np.linalg.norm(at.speakers_m[MIRRORED] - solved.speakers_m[MIRRORED]) > 1.0
    back, moved, ambiguous = resolve_mirrors(problem, at, n, start, lambda v: lm(v, window), window.error)
    assert moved == [MIRRORED] and ambiguous == []
    assert np.linalg.norm(problem.state(back, n, at).speakers_m[MIRRORED] - solved.speakers_m[MIRRORED]) < BACK_TOL_M


def test_a_flat_path_leaves_the_side_undecided_and_says_so(caplog):
    """Microphone at one height (a ground robot): every unknown speaker's mirror image fits as well."""
    ds = _flat_path_dataset()
    assert np.ptp(ds.truth.trajectory.position_m[:, 2]) < 1e-9
    for est in (solve.solve_batch(ds, {}), solve.solve_isam2(ds, {"isam2": Isam2Config(progress=False)})):
        assert sorted(est.info["mirror_ambiguous"]) == ["S2", "S3", "S4"]
        assert est.info["mirror_moves"] == 0 and est.info.get("mirror_resolves", 0) == 0  # no restart either
        for sid in ("S2", "S3", "S4"):  # the truth or its mirror image through the path's plane, z = 0.8 m
            truth = ds.truth.speakers[sid]
            image = truth * [1, 1, -1] + [0, 0, 1.6]
            assert min(np.linalg.norm(est.speakers[sid] - truth), np.linalg.norm(est.speakers[sid] - image)) \
                < FLAT_TOL_M
    assert "its side of that plane is a guess" in caplog.text


def test_the_finish_checks_every_candidate_after_a_filtered_check_of_the_same_rounds(monkeypatch):
    """The last round's update ran the tracking check (here filtering every candidate out); the finish does not
    reuse it."""
    monkeypatch.setattr(isam2_mod, "TRACKING_PATH_GAIN", -1e9)
    ds = _flat_path_dataset()
    gcfg, icfg, acfg = GraphConfig(), InitConfig(), Isam2Config(progress=False)
    problem = solve.make_problem(ds, gcfg)
    st, n = bootstrap_window(problem, icfg, acfg)
    tracker = Isam2Tracker(problem, gcfg, icfg, acfg)
    tracker.bootstrap(st, n)
    i = n
    while tracker._mirror_n[0] != i:  # up to the round whose update checks
        tracker.add_round(i)
        i += 1
    assert tracker._mirror_ambiguous == []  # filtered
    tracker.finish()
    assert sorted(problem.ds.speakers[j].id for j in tracker._mirror_ambiguous) == ["S2", "S3", "S4"]


@pytest.mark.parametrize("side", ["above", "below"])
def test_a_flat_path_puts_undecided_speakers_on_the_configured_side(side):
    """``[graph] speaker_side``: the ambiguous speakers go above (below) the path's plane, z = 0.8 m."""
    ds = _flat_path_dataset()
    cfg = {"graph": GraphConfig(speaker_side=side), "isam2": Isam2Config(progress=False)}
    for est in (solve.solve_batch(ds, cfg), solve.solve_isam2(ds, cfg)):
        assert est.info["mirror_ambiguous"] == []
        for sid in ("S2", "S3", "S4"):
            truth = ds.truth.speakers[sid]
            want = truth if (truth[2] > 0.8) == (side == "above") else truth * [1, 1, -1] + [0, 0, 1.6]
            assert np.linalg.norm(est.speakers[sid] - want) < SIDE_TOL_M


def test_batch_moves_a_speaker_its_initialisation_left_mirrored(monkeypatch):
    """Seed 6: the ring search puts S3 at z = 0.2 m (truth 1.78 m), the first LM keeps it there (1.6 m off).

    S4 is moved too since each round starts at the better of its fit and its prediction under the graph's kernel
    (its first solution had it at z = 0.67 m, the truth is 1.14 m; it ends 4.4 cm off, as before)."""
    moved = []

    def record(*args, **kwargs):
        out = resolve_mirrors(*args, **kwargs)
        moved.extend(out[1])
        return out

    monkeypatch.setattr(solve, "resolve_mirrors", record)
    ds, _ = make_dataset(SyntheticConfig(seed=6, dimension=3, n_speakers=6, known_speakers=2, duration_s=40.0))
    est = solve.solve_batch(ds, {})
    for sid, truth in ds.truth.speakers.items():
        assert np.linalg.norm(est.speakers[sid] - truth) < SPEAKER_TOL_M
    assert [s.id for s in ds.speakers].index("S3") in moved and est.info["mirror_ambiguous"] == []


@pytest.mark.parametrize("lag_s", [30.0, 5.0])
def test_isam2_started_mirrored_moves_the_speaker_while_tracking(dataset, lag_s):
    gcfg, icfg, acfg = GraphConfig(), InitConfig(), Isam2Config(progress=False, lag_s=lag_s)
    problem = solve.make_problem(dataset, gcfg)
    st, n = bootstrap_window(problem, icfg, acfg)
    tracker = Isam2Tracker(problem, gcfg, icfg, acfg)
    tracker.bootstrap(_mirrored(problem, st, n), n)
    assert np.linalg.norm(tracker.speaker(MIRRORED) - dataset.truth.speakers["S3"]) > 1.0  # LM stayed there
    t_check = problem.rounds.t_s[n - 1] + isam2_mod.MIRROR_CHECK_S
    for i in range(n, len(problem.rounds)):
        tracker.add_round(i)
        if problem.rounds.t_s[i] >= t_check:
            break
    # at the first check, before the end of the recording; this seed's S5 starts mirrored too
    assert tracker.mirror_moves >= 1 and tracker.mirror_resolves == 1
    for j in (2, 3, 4, 5):
        assert np.linalg.norm(tracker.speaker(j) - dataset.truth.speakers[f"S{j}"]) < SPEAKER_TOL_M
    for i in range(i + 1, len(problem.rounds)):
        tracker.add_round(i)
    tracker.finish()
    assert tracker.info()["mirror_ambiguous"] == []  # decided, not a guess


def test_mirror_candidate_keeps_the_latency_links(dataset):
    """With latencies estimated, the candidate start moves the per-round combined offsets with the latency."""
    problem = solve.make_problem(dataset, GraphConfig(estimate_latency=True))
    K = len(problem.rounds)
    st, n = solve.initialize_window(problem, InitConfig())
    st = solve.propagate(problem, st, n, InitConfig())
    graph = problem.round_factors(0, K)
    graph.push_back(problem.frame_factors("map", st))
    values = levenberg_marquardt(graph, problem.values(st, 0, K, True), 100, 1e-5, converged_m=1e-3)[0]
    lat_m = values.atDouble(D(MIRRORED)) + 0.05
    start = _with_speaker(values, problem, MIRRORED, np.asarray(values.atPoint3(L(MIRRORED))), lat_m)
    assert start.atDouble(D(MIRRORED)) == pytest.approx(lat_m)
    # 5 cm more latency on one speaker costs about its residuals' worth, not the exact links' (1e8 before)
    assert graph.error(start) < 100 * graph.error(values)


def test_a_path_far_from_any_plane_skips_the_check_before_reading_the_estimate(monkeypatch):
    """2D loop path: the tracking checks (at doubling times) and the finish's find the path far from a line on
    the tracker's own state, and stop before reading the whole estimate (58 ms at 4000 rounds) and the candidate
    search; a flat path still gets there (the tests above)."""
    def forbidden(*args, **kwargs):
        raise AssertionError("the mirror check read the estimate of a path far from any plane")

    monkeypatch.setattr(isam2_mod, "resolve_mirrors", forbidden)
    ds, _ = make_dataset(SyntheticConfig(seed=3, duration_s=40.0))  # spread 0.63 of its largest at the check
    gcfg, icfg, acfg = GraphConfig(), InitConfig(), Isam2Config(progress=False)
    problem = solve.make_problem(ds, gcfg)
    st, n = bootstrap_window(problem, icfg, acfg)
    tracker = Isam2Tracker(problem, gcfg, icfg, acfg)
    tracker.bootstrap(st, n)
    checked = set()
    for i in range(n, len(problem.rounds)):
        tracker.add_round(i)
        checked.add(tracker._mirror_n[0])
    assert len(checked - {0}) >= 1  # a check was due while tracking
    assert tracker._check_mirrors(len(problem.rounds), final=True) == []
