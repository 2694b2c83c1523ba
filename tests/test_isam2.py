"""The iSAM2 tracker: speaker segments, the fixed-lag smoother, and one loop for offline and online.

Synthetic arrivals (10 us timing noise, odometry), so the batch optimum is known
to be unique and close to the truth. Tolerances (physical units):

* speaker segments change the cost, not the accuracy: with and without them
  the final estimate within ``VS_BATCH_M`` = 1 cm of batch LM on every pose and
  speaker (the issue's target), and the speakers' marginal sigmas within
  ``SIGMA_UM`` = 100 um of each other;
* a 20 s fixed lag (old rounds keep the estimate they had when they left the
  window) also within ``VS_BATCH_M`` of batch on a 40 s run;
* without odometry (the within-round motion of each round recomputed from
  both neighbours once the next round is in, its arrival factors replaced) and
  after a forced re-bootstrap: within ``VS_BATCH_M`` of batch;
* the noise refit at the end (per-speaker sigmas and late-side weights from the
  residuals, as the batch does; arrival factors still in the solver replaced),
  with 1 cm timing noise and 30 % late picks: within ``REFIT_VS_BATCH_M`` = 5 mm of
  batch (without the refit 5.7 mm full, 11 mm with the 30 s lag);
* the refit with estimated latencies (per-arrival offsets C tied to B + D by
  1e-5 m links; 6 speakers, 1.7 cm timing noise, 20 % late picks): the
  exchange succeeds without a re-bootstrap and ends within ``VS_BATCH_M`` of
  batch (without re-adding the links, iSAM2 ordered B and D first and
  Cholesky failed: "indeterminate ... near c...", two re-bootstraps);
* without odometry the model refit (shared by both solvers) takes the
  within-round motion from the solution first and fits the noise only in the
  next pass (from a 10 cm start, the fitted sigma is then below
  ``NOISE_FIT_MAX_M`` = 2 cm; the simulated timing noise is 1 cm, and the
  residuals of 4 speakers fixing x, y and the offset of a round are smaller);
* with 10 % echo outliers and a 10 s lag the finish goes through the Huber
  optimum as the batch does and ends within ``VS_BATCH_M`` of it (measured
  0.5 mm; without that pass the two ended in different optima, 24 cm apart);
* without odometry, with estimated latencies and 10 % echo outliers, both
  solvers take the within-round motion from their solution before the Huber
  detour: on this one seed (5) within ``VS_BATCH_M`` of batch, measured
  0.29 mm, 17.4 mm when the detour used each round's motion as it was when the
  round came in (iSAM2) or from the initial track (batch); a check of that
  mechanism, not of 1 cm agreement without odometry in general (other seeds:
  docs/backend.md, "Three seeds per case");
* the finish completes iSAM2's Gauss-Newton iterations with LM of every
  factor (seed 2, latencies, 10 % echoes, no odometry): it ends at an optimum of
  its factors, LM from there moves nothing by more than ``FINISH_STEP_M`` = 1 mm
  (measured 0.14 mm; 22.6 mm when the iterations stopped on steps below 1 mm,
  short of the optimum), with the speakers within ``VS_BATCH_M`` of batch
  (0.3 mm) and every pose within ``NO_ODOMETRY_TRUTH_M`` = 3 cm of the truth
  (measured 1.9 cm; 20 us timing noise, no odometry). Before the per-round
  polish two rounds of this run ended in another optimum of nearly the same
  cost, 23 mm from batch; with it every pose is within 1 cm (tests/test_polish.py);
* the online session and ``solve_isam2`` run the same tracker: on the same
  arrivals every pose within ``SAME_LOOP_M`` = 5 mm (the session reads odometry
  only up to the stream time and builds each round's measurements alone, so
  the interpolated odometry differs by well under a millimetre).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from fgslam.backend import isam2
from fgslam.backend.graph import GraphConfig
from fgslam.backend.isam2 import Isam2Config
from fgslam.backend.optimize import largest_change
from fgslam.backend.solve import solve_batch, solve_isam2
from fgslam.backend.synthetic import SyntheticConfig, make_dataset
from fgslam.errors import ConfigError
from fgslam.online.session import OnlineConfig, OnlineSession
from fgslam.online.source import OdometryStream
from frontend.stream import Arrival

SIGMA_UM = 100.0
VS_BATCH_M = 0.01
SAME_LOOP_M = 0.005
REFIT_VS_BATCH_M = 0.005
NOISE_FIT_MAX_M = 0.02
FINISH_STEP_M = 1e-3
NO_ODOMETRY_TRUTH_M = 0.03
QUIET = Isam2Config(progress=False)


def _largest_difference(a, b) -> float:
    return max(float(np.linalg.norm(a.position_m - b.position_m, axis=1).max()),
               max(float(np.linalg.norm(a.speakers[s] - b.speakers[s])) for s in a.speakers))


def _synthetic(duration_s: float):
    return make_dataset(SyntheticConfig(seed=11, duration_s=duration_s, arrival_sigma_s=10e-6))[0]


def test_fixed_lag_finish_with_echoes_ends_at_the_batch_optimum():
    ds, _ = make_dataset(SyntheticConfig(seed=3, outlier_rate=0.1, duration_s=40.0))
    batch = solve_batch(ds, {})
    est = solve_isam2(ds, {"isam2": dataclasses.replace(QUIET, lag_s=10.0)})
    assert batch.info["huber_detour"] and est.info["final_huber_passes"] == 1
    assert _largest_difference(batch, est) < VS_BATCH_M


def _no_odometry_echoes(seed: int):
    """Batch and iSAM2 on 30 s of synthetic arrivals without odometry: latencies, 10 % echoes, 3 known speakers."""
    ds, _ = make_dataset(SyntheticConfig(seed=seed, duration_s=30.0, odometry=False, known_speakers=3, latency_ms=0.3,
                                         outlier_rate=0.1, arrival_sigma_s=20e-6))
    cfg = {"graph": GraphConfig(estimate_latency=True), "isam2": QUIET}
    return solve_batch(ds, cfg), solve_isam2(ds, cfg), ds


def test_no_odometry_detour_takes_the_motion_from_the_solution_first():
    batch, est, _ = _no_odometry_echoes(5)
    assert batch.info["huber_detour"] and est.info["final_huber_passes"] == 1
    assert _largest_difference(batch, est) < VS_BATCH_M


def test_finish_completes_the_iterations_with_lm(monkeypatch):
    ended = []
    finish = isam2.Isam2Tracker.finish

    def keep(self):
        result = finish(self)
        ended.append((self, result))
        return result

    monkeypatch.setattr(isam2.Isam2Tracker, "finish", keep)
    batch, est, ds = _no_odometry_echoes(2)
    # LM of every factor moved the estimate: the completion's, or the one after the polish (tests/test_polish.py)
    assert est.info["final_lm"] + est.info["polished_rounds"] >= 1
    tracker, result = ended[0]
    again = tracker._solve_all(gtsam.Values(result), tracker.n_rounds, "test")
    assert largest_change(result, again) < FINISH_STEP_M
    # and where it ends: the batch's map, every pose near the truth
    assert max(np.linalg.norm(est.speakers[s] - batch.speakers[s]) for s in batch.speakers) < VS_BATCH_M
    tr = ds.truth.trajectory
    truth = np.column_stack([np.interp(est.t_s, tr.t_s, tr.position_m[:, a]) for a in range(2)])
    assert np.linalg.norm(est.position_m - truth, axis=1).max() < NO_ODOMETRY_TRUTH_M


def test_speaker_segments_change_only_the_cost():
    ds = _synthetic(25.0)
    batch = solve_batch(ds, {})
    full = dataclasses.replace(QUIET, lag_s=0.0)
    seg = solve_isam2(ds, {"isam2": dataclasses.replace(full, segment_rounds=50)})
    one = solve_isam2(ds, {"isam2": dataclasses.replace(full, segment_rounds=0)})
    assert seg.info["speaker_segments"] >= 3 and one.info["speaker_segments"] == 1
    assert _largest_difference(seg, batch) < VS_BATCH_M and _largest_difference(one, batch) < VS_BATCH_M
    for sid, s in seg.speaker_sigma_m.items():  # marginals of the newest segment's variables
        assert np.all(np.abs(s - one.speaker_sigma_m[sid]) < SIGMA_UM * 1e-6), sid


@pytest.fixture(scope="module")
def ds40():
    return _synthetic(40.0)


def test_fixed_lag_marginalises_and_ends_within_1cm_of_batch(ds40):
    batch = solve_batch(ds40, {})
    est = solve_isam2(ds40, {"isam2": dataclasses.replace(QUIET, lag_s=20.0)})
    assert est.info["lag_s"] == 20.0 and est.info["marginalised_rounds"] > 150
    assert _largest_difference(est, batch) < VS_BATCH_M


@pytest.mark.parametrize("lag_s", [0.0, 5.0])
def test_without_odometry_and_after_a_failed_update(monkeypatch, lag_s):
    ds, _ = make_dataset(SyntheticConfig(seed=7, odometry=False, known_speakers=3, n_speakers=4, duration_s=20.0,
                                         arrival_sigma_s=10e-6))
    batch = solve_batch(ds, {})
    update = isam2.Isam2Tracker._update
    failed = []

    def fail_once(self, g, v, i, st, remove):
        if i == self.bootstrap_rounds + 40 and not failed:
            failed.append(i)
            raise RuntimeError("Indeterminant linear system (test)")
        return update(self, g, v, i, st, remove)

    monkeypatch.setattr(isam2.Isam2Tracker, "_update", fail_once)
    est = solve_isam2(ds, {"isam2": dataclasses.replace(QUIET, lag_s=lag_s, segment_rounds=50)})
    assert failed and est.info["rebootstraps"] == 1
    assert _largest_difference(est, batch) < VS_BATCH_M


def _stream(ds, online: OnlineConfig, acfg: Isam2Config = QUIET) -> OnlineSession:
    """``ds``'s arrivals fed to an online session round by round."""
    session = OnlineSession(ds, {"isam2": acfg, "online": online}, OdometryStream(ds.odometry))
    arr = ds.arrivals
    order = np.lexsort((arr.speaker, arr.round))
    rounds = arr.round[order]
    for r in np.unique(rounds):
        m = order[rounds == r]
        session.add_round([Arrival(int(arr.round[k]), int(arr.speaker[k]), float(arr.t_s[k]), 20.0, 1.0, 0.0)
                           for k in m], float(arr.t_s[m].max()) + 0.2)
    return session


def test_online_session_runs_the_loop_of_solve_isam2(ds40):
    # the same settings as solve_isam2's (the online tracker has its own lag and relinearisation)
    acfg = dataclasses.replace(QUIET, lag_s=10.0)
    online = _stream(ds40, OnlineConfig(final_polish=False, lag_s=10.0, relinearize_skip=acfg.relinearize_skip),
                     acfg).estimate()
    offline = solve_isam2(ds40, {"isam2": acfg})
    assert online.info["backend"] == "online-fixed-lag" and online.info["final_polish"] == {}
    assert len(online.t_s) == len(offline.t_s)
    assert np.linalg.norm(online.position_m - offline.position_m, axis=1).max() < SAME_LOOP_M


def test_online_tracker_does_not_relinearise_while_streaming_with_a_fixed_lag(ds40):
    # [online] relinearize_skip = 0: no relinearisation check in the per-round updates (only the final
    # iterations relinearise); a positive value checks every that many updates, as [isam2]'s does
    quiet = _stream(ds40, OnlineConfig(final_polish=False))
    assert quiet.tracking and quiet.tracker.relinearized == 0 and not quiet.tracker.params.enableRelinearization
    checked = _stream(ds40, OnlineConfig(final_polish=False, relinearize_skip=5))
    assert checked.tracker.relinearized > 0 and checked.tracker.params.relinearizeSkip == 5
    # full iSAM2 has no stale-linearisation re-solve: there [isam2] relinearize_skip applies (and no warning)
    full = OnlineSession(ds40, {"isam2": dataclasses.replace(QUIET, relinearize_skip=3),
                                "online": OnlineConfig(lag_s=0.0)})
    assert full.acfg.relinearize_skip == 3


def test_relinearize_skip_out_of_range_or_unused_is_told(ds40, caplog):
    for bad in (-1, 2 ** 31, 2.5, True):
        with pytest.raises(ConfigError, match=r"\[online\] relinearize_skip = "):
            OnlineConfig(relinearize_skip=bad)
        with pytest.raises(ConfigError, match=r"\[isam2\] relinearize_skip = "):
            Isam2Config(relinearize_skip=bad)
    with caplog.at_level("WARNING", logger="fgslam.online.session"):
        OnlineSession(ds40, {"isam2": dataclasses.replace(QUIET, relinearize_skip=3), "online": OnlineConfig()})
    assert "[isam2] relinearize_skip = 3" in caplog.text and "(none while streaming)" in caplog.text


def test_bad_isam2_config_gets_a_clear_error():
    with pytest.raises(ConfigError, match="lag_s"):
        Isam2Config(lag_s=-1.0)
    for section in (Isam2Config, OnlineConfig):  # a NaN built in code (the config files refuse it earlier)
        with pytest.raises(ConfigError, match="lag_s = nan"):
            section(lag_s=float("nan"))
    with pytest.raises(ConfigError, match="marginalize_every_s = nan"):
        Isam2Config(marginalize_every_s=float("nan"))
    with pytest.raises(ConfigError, match="segment_rounds"):
        Isam2Config(segment_rounds=-5)
    with pytest.raises(ConfigError, match="wildfire_threshold"):
        Isam2Config(wildfire_threshold=0.0)
    with pytest.raises(ConfigError, match=r"\[isam2\] final_relinearizations = -1"):
        Isam2Config(final_relinearizations=-1)


def test_a_lag_shorter_than_three_rounds_is_refused(ds40):
    # the clock and velocity factors span three rounds: a shorter window would re-bootstrap every round
    with pytest.raises(ConfigError, match=r"\[isam2\] lag_s = 0.15, expected 0 \(full iSAM2\) or at least 3"):
        solve_isam2(ds40, {"isam2": dataclasses.replace(QUIET, lag_s=0.15)})


def _late_picks(seed: int, duration_s: float):
    """1 cm timing noise, 30 % of the arrivals late by an exponential delay (mean 3 cm): one-sided tails."""
    ds, _ = make_dataset(SyntheticConfig(seed=seed, duration_s=duration_s, arrival_sigma_s=30e-6, known_speakers=2,
                                         start_prior_sigma_m=0.005))
    a, rng = ds.arrivals, np.random.default_rng(seed)
    a.t_s = a.t_s + (rng.random(len(a.t_s)) < 0.3) * rng.exponential(0.03 / ds.speed_of_sound_mps, len(a.t_s))
    return ds


@pytest.mark.parametrize("lag_s", [0.0, 30.0])
def test_noise_refit_at_finish_ends_within_5mm_of_batch(lag_s):
    # the batch refits the per-speaker noise and the late-side weights on its solution; the tracker does the
    # same at finish, replacing the arrival factors still in the solver (with segments: rekeyed ones)
    ds = _late_picks(6, 20.0)
    batch = solve_batch(ds, {})
    est = solve_isam2(ds, {"isam2": dataclasses.replace(QUIET, lag_s=lag_s, segment_rounds=50)})
    assert est.info["noise_refit_passes"] >= 1 and est.info["rebootstraps"] == 0
    assert _largest_difference(est, batch) < REFIT_VS_BATCH_M


@pytest.fixture(scope="module")
def latency_late_picks():
    """Estimated latencies (0.3 ms) on 6 speakers, 50 us timing noise, 20 % late picks, 30 s."""
    ds, _ = make_dataset(SyntheticConfig(seed=3, n_speakers=6, duration_s=30.0, arrival_sigma_s=50e-6, latency_ms=0.3))
    a, rng = ds.arrivals, np.random.default_rng(3)
    a.t_s = a.t_s + (rng.random(len(a.t_s)) < 0.2) * rng.exponential(0.03 / ds.speed_of_sound_mps, len(a.t_s))
    return ds, {"graph": GraphConfig(estimate_latency=True), "isam2": dataclasses.replace(QUIET, lag_s=30.0)}


def test_noise_refit_with_latency_links_needs_no_rebootstrap(latency_late_picks):
    # the refit replaces the arrival factors on C(i*J+j); the links C = B + D go out and back in with them, so
    # iSAM2 orders the keys freely instead of eliminating B and D first through the stiff links
    ds, cfg = latency_late_picks
    batch = solve_batch(ds, cfg)
    est = solve_isam2(ds, cfg)
    assert est.info["noise_refit_passes"] >= 1 and est.info["rebootstraps"] == 0
    assert est.info["final_resolves"] == 0  # nothing marginalised: the exchange alone
    assert _largest_difference(est, batch) < VS_BATCH_M


def test_without_relinking_the_latency_refit_fails_and_rebootstraps(latency_late_picks, monkeypatch):
    # the cause: exchanging only the arrival factors leaves B and D unobserved in the update, iSAM2 orders
    # them first, and Cholesky through the 1e-5 m links fails ("indeterminate ... near c...")
    ds, cfg = latency_late_picks
    monkeypatch.setattr(isam2.Isam2Tracker, "_latency_links", lambda self: ([], gtsam.NonlinearFactorGraph()))
    est = solve_isam2(ds, cfg)
    assert est.info["rebootstraps"] >= 1


def test_without_odometry_the_refit_takes_the_motion_first_then_the_noise():
    # the within-round motion of a round came from the initial track (batch) or from the track as it was when
    # the round came in (iSAM2): noise fitted at such a solution differed between the solvers
    from fgslam.backend.graph import LATE_PASSES
    from fgslam.backend.init import InitConfig, initialize_window, propagate
    from fgslam.backend.solve import batch_refine, make_problem, round_ordering

    ds, _ = make_dataset(SyntheticConfig(seed=7, odometry=False, known_speakers=3, n_speakers=4, duration_s=15.0,
                                         arrival_sigma_s=1e-2 / 343.0))  # 1 cm
    problem = make_problem(ds, GraphConfig(late_robust_k=0.0))
    st, n = initialize_window(problem, InitConfig())
    st = propagate(problem, st, n, InitConfig())
    values = problem.values(st, 0, len(problem.rounds), True)
    _, _, final, _ = batch_refine(problem, st, values, problem.cfg, round_ordering(problem, values))
    assert isam2.refit_passes(problem) == LATE_PASSES + 2
    wrong = problem.cfg.max_range_sigma_m  # 10 cm: far from the simulated 1 cm
    problem.speaker_sigma_m[:] = wrong
    assert isam2.refit_model(problem, final, None, 0)  # the motion only: solve again
    assert np.all(problem.speaker_sigma_m == wrong)
    assert isam2.refit_model(problem, final, None, 1)  # now the noise
    assert np.all(problem.speaker_sigma_m[problem.active] < NOISE_FIT_MAX_M), problem.speaker_sigma_m
