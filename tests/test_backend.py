"""Round-model factor-graph backend (batch LM and iSAM2) on synthetic arrivals with known truth.

Tolerances (physical units):
- factor Jacobians match central differences to 1e-6 (relative to the entry size, unitless);
- noise-free arrivals, exact odometry: speakers and trajectory recovered to < 1 mm (2D and 3D), iSAM2 too;
- latency: per-speaker latency (vs the reference speaker) to < 15 us and clock drift to < 0.5 ppm
  with 2 us timing noise;
- unknown (per-round independent) clock: speakers to < 2 cm with 10 us timing noise;
- 5 % late echo outliers: speakers to < 2 cm (robust kernel);
- no odometry, 10 % late echoes: every pose within 2 cm (measured 1.5 cm; a span of 44 rounds 0.1-7.5 m off when each
  round's initial fit was the annealed Huber one alone);
- no odometry, half the arrivals of two of the three known speakers 0.3-2 m late in the first 4 s: speakers and
  trajectory to < 2 cm; per-speaker noise fitted from residuals to within 30 % of the simulated sigma;
- clock line by consensus with 35 % clustered wrong offsets: offset to < 1 mm, drift to < 0.05 mm/round;
- robust ring search and refinement with 20 % echoes (0.5-2.5 m late): speaker to < 30 cm / 2 cm;
- constant-velocity factor: error equal to the analytic second difference to 1e-9 (m/s);
- SNR weighting: per-arrival sigma factor equal to the amplitude ratio 10^(dB/20) (exact), solve < 2 cm;
- LM to convergence (``converged_m`` = 1 mm; 20 % late picks, robust kernel): every pose and speaker within
  ``CONVERGED_TOL_M`` = 1.5 mm of the optimum (LM run 2000 iterations with no tolerance), where GTSAM's
  relative-decrease test alone (1e-3) stops further than that short (measured 3.5 mm on both cases; 1-6 cm from
  audio). Seeds 3 and 5: with each round started at the better of its fit and its prediction under the graph's
  kernel the former seed 6 starts closer (1.5 mm short instead of 2.9 mm) and no longer shows the difference.
- a 0.25 s emission period without odometry, 10 % echoes: trajectory RMSE < ``LONG_PERIOD_RMSE_M`` = 3 cm
  (measured 1.87 cm; 6.04 cm when the rounds after the window were propagated in blocks of 20 rounds = 5 s);
- a 100 s recording without odometry: every initial round within ``INIT_TRACK_M`` = 0.6 m of the truth
  (measured 0.47 m; 100 m with blocks of 2 s);
- a Huber detour that ends at a worse optimum is not kept: the result equals the solve without the detour exactly.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np
import pytest

import fgslam.backend.graph as graph_module
from fgslam.backend.graph import GraphConfig, Problem, State, position_sigma_m
from fgslam.backend.init import align_yaw, line_ransac, refine_ring, ring_search
from fgslam.backend.measurements import build_rounds
from fgslam.backend.solve import Isam2Config, solve_batch, solve_isam2
from fgslam.backend.synthetic import SyntheticConfig, make_dataset
from fgslam.cli.main import main
from fgslam.config import section_from_dict
from fgslam.errors import ConfigError, SolverError
from fgslam.runner import load_run_config
from fgslam.tools.dataset import save_dataset
from fgslam.tools.results import compute_metrics

EXACT_M = 1e-3
LATENCY_TOL_S = 15e-6
DRIFT_TOL_PPM = 0.5
ROBUST_TOL_M = 0.02
LONG_PERIOD_RMSE_M = 0.03
INIT_TRACK_M = 0.6
CONVERGED_TOL_M = 1.5e-3

NOISE_FREE = dict(arrival_sigma_s=0.0, odo_scale_error=0.0, odo_heading_rw_rad_per_sqrt_m=0.0,
                  odo_heading_bias_rad_per_m=0.0, start_prior_sigma_m=1e-4, duration_s=25.0,
                  truth_rate_hz=1000.0, odometry_rate_hz=500.0)  # linear interpolation exact to ~1 um
QUIET = {"isam2": Isam2Config(progress=False)}


def _errors(ds, est) -> tuple[float, float]:
    """Max speaker error and trajectory RMSE, m."""
    m = compute_metrics(ds, est)
    return max(m["speakers"].values()), m["trajectory"]["rmse_m"]


# --------------------------------------------------------------------------- factors
def test_factor_jacobians_match_numerical_derivatives():
    ds, _ = make_dataset(SyntheticConfig(seed=3, duration_s=3.0, latency_ms=0.5))
    cfg = GraphConfig(robust="none", estimate_latency=True)
    problem = Problem(ds, build_rounds(ds), cfg)
    rng = np.random.default_rng(1)
    K = len(problem.rounds)
    st = State(rng.uniform(1, 5, (K, 2)), rng.uniform(-3, 3, K), rng.uniform(0, 6, (4, 2)),
               rng.uniform(-1, 1, K), rng.uniform(-0.1, 0.1, 4))
    graph = problem.round_factors(0, K)
    values = problem.values(st, 0, K, True)
    kinds = set()
    eps = 1e-6

    def dim(key: int) -> int:
        return {ord("x"): 3, ord("l"): 2}.get(gtsam.Symbol(key).chr(), 1)

    for f_idx in range(graph.size()):
        f = graph.at(f_idx)
        kinds.add(type(f).__name__)
        a, _ = gtsam.JacobianFactor(f.linearize(values)).jacobian()
        col = 0
        for key in f.keys():
            for k in range(dim(key)):
                num = []
                for sign in (1, -1):
                    delta = gtsam.VectorValues()
                    for other in f.keys():
                        vec = np.zeros(dim(other))
                        if other == key:
                            vec[k] = sign * eps
                        delta.insert(other, vec)
                    # whitened error = -b of the linearisation
                    num.append(-gtsam.JacobianFactor(f.linearize(values.retract(delta))).jacobian()[1])
                numerical = (num[0] - num[1]) / (2 * eps)
                np.testing.assert_allclose(a[:, col + k], numerical, rtol=1e-5, atol=1e-6 * max(1, np.abs(a).max()))
            col += dim(key)
    assert {"RangeFactorWithTransformBias2D", "LinearContainerFactor", "BetweenFactorPose2"} <= kinds


# --------------------------------------------------------------------------- exact recovery
@pytest.mark.parametrize("dimension", [2, 3])
def test_noise_free_arrivals_recovered_exactly(dimension):
    n = 4 if dimension == 2 else 6
    ds, _ = make_dataset(SyntheticConfig(seed=1, dimension=dimension, n_speakers=n, known_speakers=2, **NOISE_FREE))
    est = solve_batch(ds, {"graph": GraphConfig(range_sigma_m=1e-3)})
    spk, traj = _errors(ds, est)
    assert spk < EXACT_M and traj < EXACT_M
    assert abs(est.info["clock_drift_ppm"] - 20.0) < 0.01
    if dimension == 2:
        est_i = solve_isam2(ds, {"graph": GraphConfig(range_sigma_m=1e-3), **QUIET})
        spk_i, traj_i = _errors(ds, est_i)
        assert spk_i < EXACT_M and traj_i < EXACT_M
        assert est_i.info["update_ms"]["n"] > 0


def test_exact_recovery_with_one_known_speaker_and_rotated_odometry_frame():
    """The odometry frame is rotated ~ arbitrarily against the map: the heading comes from speaker + start."""
    ds, _ = make_dataset(SyntheticConfig(seed=5, known_speakers=1, **NOISE_FREE))
    est = solve_batch(ds, {"graph": GraphConfig(range_sigma_m=1e-3)})
    spk, traj = _errors(ds, est)
    assert spk < 3 * EXACT_M and traj < 3 * EXACT_M


# --------------------------------------------------------------------------- latency, drift, clock
def test_latency_and_drift_recovered():
    ds, hidden = make_dataset(SyntheticConfig(seed=2, known_speakers=2, latency_ms=0.5, arrival_sigma_s=2e-6,
                                              clock_drift_ppm=35.0, duration_s=40.0))
    est = solve_batch(ds, {"graph": GraphConfig(estimate_latency=True, range_sigma_m=1e-3)})
    true = hidden["latency_s"] - hidden["latency_s"][0]  # reference speaker S0 (first known)
    for j, sid in enumerate(ds.speaker_ids[1:], start=1):
        assert abs(est.info["latency_s"][sid] - true[j]) < LATENCY_TOL_S
    assert abs(est.info["clock_drift_ppm"] - 35.0) < DRIFT_TOL_PPM
    assert max(compute_metrics(ds, est)["speakers"].values()) < 0.005


def test_unknown_clock_independent_offsets():
    ds, _ = make_dataset(SyntheticConfig(seed=4, clock="unknown", known_speakers=2))
    est = solve_batch(ds, {})
    assert est.info["clock"] == "unknown"
    assert _errors(ds, est)[0] < ROBUST_TOL_M


def test_echo_outliers_and_dropouts():
    ds, _ = make_dataset(SyntheticConfig(seed=6, outlier_rate=0.05, drop_rate=0.1, start_prior_sigma_m=0.005))
    for solver in (solve_batch, solve_isam2):
        est = solver(ds, QUIET)
        spk, traj = _errors(ds, est)
        assert spk < ROBUST_TOL_M and traj < ROBUST_TOL_M
        assert est.info["outlier_fraction"] > 0.03
        if solver is solve_batch:  # echoes: the batch passes through the Huber optimum
            assert est.info["huber_detour"]


def test_long_period_without_odometry():
    """Rounds after the init window are propagated in blocks of at most ``[init] block_s`` (2 s), not 20 rounds:
    with a 0.25 s period 20 rounds of constant-velocity prediction left stretches of the track off."""
    ds, _ = make_dataset(SyntheticConfig(seed=3, duration_s=75.0, period_s=0.25, odometry=False, n_speakers=5,
                                         known_speakers=3, room_m=(6.0, 4.5, 3.0), arrival_sigma_s=30e-6,
                                         outlier_rate=0.1))
    est = solve_batch(ds, {})
    assert compute_metrics(ds, est)["trajectory"]["rmse_m"] < LONG_PERIOD_RMSE_M


def test_long_recording_without_odometry_initial_track():
    """Without odometry the propagated blocks span at most ``[init] cv_block_s`` (0.5 s): with 2 s, round 799
    of this 100 s recording took the other solution of its range differences (1.7 m off) and the
    constant-velocity prediction carried the rest of the initial track away (100 m; the batch then ended 2 m
    RMSE). Now every initial round lies within ``INIT_TRACK_M`` of the truth (measured 0.47 m)."""
    from fgslam.backend.init import InitConfig, initialize_window, propagate
    from fgslam.backend.solve import make_problem

    ds, _ = make_dataset(SyntheticConfig(seed=2, duration_s=100.0, odometry=False, known_speakers=3,
                                         latency_ms=0.3, outlier_rate=0.1, arrival_sigma_s=20e-6))
    problem = make_problem(ds, GraphConfig(estimate_latency=True))
    st, n = initialize_window(problem, InitConfig())
    st = propagate(problem, st, n, InitConfig())
    truth = np.array([np.interp(problem.rounds.t_s, ds.truth.trajectory.t_s, ds.truth.trajectory.position_m[:, a])
                      for a in range(2)]).T
    assert np.linalg.norm(st.position_m - truth, axis=1).max() < INIT_TRACK_M


@pytest.mark.parametrize("solver", [solve_batch, solve_isam2])
def test_huber_detour_ran_off_is_not_kept(solver, monkeypatch):
    """A detour whose end costs more under the configured kernel than the start is dropped: here every detour
    counts as a rise (negative limit), so the result must equal the run that never takes it."""
    ds, _ = make_dataset(SyntheticConfig(seed=6, outlier_rate=0.05, duration_s=20.0, start_prior_sigma_m=0.005))
    monkeypatch.setattr(graph_module, "DETOUR_MAX_COST_RISE", -1.0)
    rejected = solver(ds, QUIET)
    assert rejected.info["huber_detour_rejected"]
    monkeypatch.setattr(Problem, "huber_detour", lambda self, st, n=None: False)
    plain = solver(ds, QUIET)
    assert not plain.info.get("huber_detour") and not plain.info["huber_detour_rejected"]
    np.testing.assert_array_equal(rejected.position_m, plain.position_m)
    for s in plain.speakers:
        np.testing.assert_array_equal(rejected.speakers[s], plain.speakers[s])


@pytest.mark.parametrize("sigma_s", [10e-6, 30e-6])
def test_no_huber_detour_on_gaussian_timing_noise(sigma_s):
    """Gaussian noise up to 3x ``range_sigma_m`` (30 us = 10 mm) has no arrival 5 robust sigmas out."""
    ds, _ = make_dataset(SyntheticConfig(seed=6, start_prior_sigma_m=0.005, duration_s=20.0, arrival_sigma_s=sigma_s))
    assert not solve_batch(ds, {}).info["huber_detour"]


def test_without_odometry_from_known_speakers():
    ds, _ = make_dataset(SyntheticConfig(seed=7, odometry=False, known_speakers=3, n_speakers=4, duration_s=20.0))
    est = solve_batch(ds, {})
    spk, traj = _errors(ds, est)
    assert spk < ROBUST_TOL_M and traj < ROBUST_TOL_M


def test_without_odometry_echoes_do_not_start_rounds_in_another_basin():
    # with one of four arrivals late, three can fit a wrong pose exactly; a round started there (and the rounds
    # predicted from it) stays there under the Cauchy kernel
    ds, _ = make_dataset(SyntheticConfig(seed=1, outlier_rate=0.1, duration_s=40.0, odometry=False, known_speakers=3))
    est = solve_batch(ds, {})
    tr = ds.truth.trajectory
    truth = np.column_stack([np.interp(est.t_s, tr.t_s, tr.position_m[:, a]) for a in range(2)])
    assert np.linalg.norm(est.position_m - truth, axis=1).max() < ROBUST_TOL_M


# --------------------------------------------------------------------------- robustness
def test_unsolvable_input_says_why():
    ds, _ = make_dataset(SyntheticConfig(seed=8, odometry=False, known_speakers=1, duration_s=5.0))
    with pytest.raises(SolverError, match="without odometry"):
        solve_batch(ds, {})


def test_indeterminate_speaker_is_reported_not_crashing(caplog):
    ds, _ = make_dataset(SyntheticConfig(seed=9, duration_s=15.0))
    a = ds.arrivals
    keep = (a.speaker != 3) | (a.round < 1)  # S3 heard once: its position is not fixed
    a.round, a.speaker, a.t_s = a.round[keep], a.speaker[keep], a.t_s[keep]
    cfg = {"graph": GraphConfig(min_speaker_arrivals=1), **QUIET}
    with caplog.at_level(logging.WARNING):
        for solver in (solve_batch, solve_isam2):
            est = solver(ds, cfg)
            assert "S3" not in est.speakers and "S3" in est.info["unmapped_speakers"]
            assert set(est.speakers) == {"S0", "S1", "S2"}
    assert "not determined" in caplog.text


def test_bad_config_gets_a_clear_error():
    with pytest.raises(ConfigError, match="range_sigma_m"):
        section_from_dict(GraphConfig, {"range_sigma_m": -1.0}, "[graph]")
    with pytest.raises(ConfigError, match="robust"):
        load_run_config({"graph": {"robust": "tukey"}})
    with pytest.raises(ConfigError, match="unknown key 'window'"):
        load_run_config({"init": {"window": 10}})


# --------------------------------------------------------------------------- pieces
def test_ring_search_finds_speaker_with_offset_and_drift():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 80)
    p = np.column_stack([3 + np.cos(t), 2 + 0.7 * np.sin(2 * t)])
    s = np.array([0.4, 4.1])
    k = np.arange(80.0)
    z = np.linalg.norm(p - s, axis=1) + 12.3 + 0.004 * k + rng.normal(0, 0.002, 80)
    basis = np.column_stack([np.ones(80), k / 80])
    best = ring_search(p, z, basis, np.array([-2.0, -2.0]), np.array([7.0, 7.0]), 0.1)[0]
    assert np.linalg.norm(best - s) < 0.15


def test_align_yaw_recovers_rotation_and_translation():
    src = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.5], [-1.0, 3.0, 1.0]])
    yaw = 2.5
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    dst = src @ rot.T + np.array([4.0, -1.0, 0.2])
    y, t = align_yaw(src, dst)
    assert abs(y - yaw) < 1e-9 and np.allclose(t, [4.0, -1.0, 0.2])


# --------------------------------------------------------------------------- command
def test_fgslam_run_writes_results(tmp_path, capsys):
    ds, _ = make_dataset(SyntheticConfig(seed=10, duration_s=15.0))
    save_dataset(ds, tmp_path / "ds")
    out = tmp_path / "out"
    assert main(["-q", "run", str(tmp_path / "ds"), "--backend", "isam2", "--out", str(out), "--no-progress",
                 "--set", "graph.range_sigma_m=0.004"]) == 0
    text = capsys.readouterr().out
    assert "trajectory RMSE" in text and "iSAM2 update" in text
    for name in ("trajectory.tum", "speakers.csv", "metrics.json", "config.toml"):
        assert (out / name).is_file()
    assert "range_sigma_m = 0.004" in (out / "config.toml").read_text()
    assert "sigma_x_m" in (out / "speakers.csv").read_text().splitlines()[0]
    # a bad override: one line, exit 2
    assert main(["-q", "run", str(tmp_path / "ds"), "--out", str(out), "--set", "graph.range_sigma_m=-2"]) == 2
    err = capsys.readouterr().err
    assert "range_sigma_m" in err and len(err.strip().splitlines()) == 1


def test_odometry_that_does_not_cover_the_rounds_is_refused():
    """Odometry clamped at its last row would stop the receiver: refuse it with the way out."""
    ds, _ = make_dataset(SyntheticConfig(seed=4, duration_s=12.0))
    odo = ds.odometry
    short = type(odo)(t_s=odo.t_s[:3], position_m=odo.position_m[:3],
                      yaw_rad=None if odo.yaw_rad is None else odo.yaw_rad[:3])
    ds.odometry = short
    with pytest.raises(SolverError, match=r"odometry.csv: covers .* graph.use_odometry=false"):
        build_rounds(ds)
    assert build_rounds(ds, use_odometry=False).odo_position_m is None


def _late_echoes(ds, speakers, rounds, rng) -> None:
    """Make half the arrivals of ``speakers`` in the first ``rounds`` 0.3-2 m late (echoes picked)."""
    a = ds.arrivals
    sel = np.isin(a.speaker, speakers) & (a.round < rounds) & (rng.random(len(a)) < 0.5)
    a.t_s = a.t_s + sel * rng.uniform(0.3, 2.0, len(a)) / ds.speed_of_sound_mps


def test_without_odometry_survives_echoes_on_known_speakers_at_the_start():
    # the multilateration from the known speakers sees mirror solutions and echo-corrupted rounds
    # clustered at the start: the clock line must come from consensus, not a re-weighted fit
    ds, _ = make_dataset(SyntheticConfig(seed=12, odometry=False, known_speakers=3, n_speakers=5,
                                         duration_s=20.0, arrival_sigma_s=20e-6))
    _late_echoes(ds, [1, 2], 40, np.random.default_rng(3))
    est = solve_batch(ds, {})
    spk, traj = _errors(ds, est)
    assert spk < ROBUST_TOL_M and traj < ROBUST_TOL_M


def test_per_speaker_noise_from_residuals():
    sigma_s = np.array([10e-6, 10e-6, 60e-6, 10e-6])  # speaker S2 six times noisier
    ds, _ = make_dataset(SyntheticConfig(seed=13, duration_s=30.0, arrival_sigma_s=0.0))
    a = ds.arrivals
    a.t_s = a.t_s + np.random.default_rng(4).normal(0.0, sigma_s[a.speaker])
    est = solve_batch(ds, {})
    spk, traj = _errors(ds, est)
    assert spk < ROBUST_TOL_M and traj < ROBUST_TOL_M
    # the fit at the solution: offsets re-estimated as each round's median residual
    problem = Problem(ds, build_rounds(ds), GraphConfig())
    K = len(problem.rounds)
    st = State(est.position_m, est.yaw_rad, np.array([est.speakers[s.id] for s in ds.speakers]), np.zeros(K),
               np.zeros(4))
    res = problem.residuals(st)
    i = problem.rounds.round_idx[problem.m_idx]
    st.bias_m = -np.array([np.median(res[i == k]) for k in range(K)])
    assert problem.refit_noise(st)
    true_m = np.maximum(sigma_s * ds.speed_of_sound_mps, GraphConfig().range_sigma_m)
    assert np.all(np.abs(problem.speaker_sigma_m / true_m - 1) < 0.3)


def test_line_ransac_ignores_clustered_wrong_offsets():
    rng = np.random.default_rng(5)
    k = np.arange(150.0)
    b = -1.66 + 0.0007 * k + rng.normal(0, 0.01, 150)
    b[:50:2] += rng.uniform(-5.0, -0.5, 25)  # mirror solutions, all early and all on one side
    b[60:140:4] += rng.uniform(0.3, 1.0, 20)  # echo-corrupted rounds
    c0, c1 = line_ransac(k, b, 0.05)
    assert abs(c1 + 1.66) < 0.01 and abs(c0 - 0.0007) < 5e-5


def test_robust_ring_search_and_refinement_with_echoes():
    # a speaker near a wall, seen from one side: the offset and the range trade off (ill-conditioned)
    rng = np.random.default_rng(6)
    t = np.linspace(0, np.pi, 100)
    p = np.column_stack([3 + 2 * np.cos(t), 2.5 + 1.2 * np.sin(t)])
    s = np.array([0.3, 2.37])
    z = np.linalg.norm(p - s, axis=1) + 1.7 + rng.normal(0, 0.01, 100)
    echo = rng.random(100) < 0.2
    z[echo] += rng.uniform(0.5, 2.5, echo.sum())
    basis = np.ones((100, 1))
    lo, hi = np.array([-2.0, -2.0]), np.array([8.0, 7.0])
    cells = ring_search(p, z, basis, lo, hi, 0.1, truncate_m=0.11)
    assert np.linalg.norm(cells[0] - s) < 0.3  # the grid cell; the refinement does the rest
    est, coef, _ = refine_ring(p, z, basis, cells[0], 0.11, lo, hi)
    assert np.linalg.norm(est - s) < ROBUST_TOL_M and abs(coef[0] - 1.7) < ROBUST_TOL_M


def test_constant_velocity_factor_is_the_second_difference():
    ds, _ = make_dataset(SyntheticConfig(seed=14, odometry=False, known_speakers=3, duration_s=3.0))
    problem = Problem(ds, build_rounds(ds, use_odometry=False), GraphConfig())
    assert problem.constant_velocity
    f = problem.velocity_factor(2)
    t = problem.rounds.t_s
    x = np.array([[0.1, 0.2], [0.15, 0.22], [0.21, 0.23]])
    v = gtsam.Values()
    for i in range(3):
        v.insert(gtsam.symbol_shorthand.X(i), gtsam.Pose2(x[i, 0], x[i, 1], 0.0))
    dv = (x[2] - x[1]) / (t[2] - t[1]) - (x[1] - x[0]) / (t[1] - t[0])
    sigma = np.sqrt(GraphConfig().motion_accel_psd_m2ps3 * (t[2] - t[0]) / 3)  # WNOA: q (dt1 + dt2) / 3
    assert abs(f.error(v) - 0.5 * (dv ** 2).sum() / sigma ** 2) < 1e-9


def test_snr_weighting_scales_sigma_by_amplitude_ratio():
    ds, _ = make_dataset(SyntheticConfig(seed=15, duration_s=20.0, arrival_sigma_s=5e-6, known_speakers=2))
    a = ds.arrivals
    rng = np.random.default_rng(7)
    low = rng.random(len(a)) < 0.25  # a quarter of the arrivals 12 dB weaker, and 4x noisier
    a.snr_db = np.where(low, 8.0, 20.0)
    a.t_s = a.t_s + low * rng.normal(0.0, 4 * 20e-6, len(a))
    cfg = GraphConfig(snr_weighting=True)
    problem = Problem(ds, build_rounds(ds), cfg)
    expected = np.where(low, 10 ** (12 / 20), 1.0)  # median SNR 20 dB is the reference
    assert np.allclose(problem.arrival_scale, expected)
    spk, traj = _errors(ds, solve_batch(ds, {"graph": cfg}))
    assert spk < ROBUST_TOL_M and traj < ROBUST_TOL_M


def _late_weights_at_solution(ds):
    """The problem and its late-side weights fitted at the batch solution (offsets: each round's median residual)."""
    est = solve_batch(ds, {})
    problem = Problem(ds, build_rounds(ds), GraphConfig())
    K = len(problem.rounds)
    st = State(est.position_m, est.yaw_rad, np.array([est.speakers[s.id] for s in ds.speakers]), np.zeros(K),
               np.zeros(len(ds.speakers)))
    res = problem.residuals(st)
    i = problem.rounds.round_idx[problem.m_idx]
    st.bias_m = -np.array([np.median(res[i == k]) for k in range(K)])
    problem.refit_noise(st)
    return est, problem, st, problem.fit_late_weights(st)


def test_late_side_kernel_only_on_one_sided_tails():
    # symmetric (Gaussian) noise: the late side keeps the configured kernel
    ds, _ = make_dataset(SyntheticConfig(seed=6, duration_s=20.0, arrival_sigma_s=30e-6, known_speakers=2,
                                         start_prior_sigma_m=0.005))
    clean = ds.arrivals.t_s.copy()
    _, problem, _, changed = _late_weights_at_solution(ds)
    assert not changed and np.all(problem.late_scale == 1.0)
    # 30 % of the arrivals late by an exponential delay (mean 3 cm, 3 sigma): late arrivals get the narrower
    # kernel, a sigma factor in [1, robust_k / late_robust_k]; early ones none
    rng = np.random.default_rng(6)
    ds.arrivals.t_s = clean + (rng.random(len(clean)) < 0.3) * rng.exponential(0.03 / ds.speed_of_sound_mps,
                                                                                len(clean))
    est, problem, st, changed = _late_weights_at_solution(ds)
    assert changed
    res, scale = problem.residuals(st), problem.late_scale[problem.m_idx]
    sigma = problem.speaker_sigma_m[problem.rounds.speaker[problem.m_idx]]
    cfg = GraphConfig()
    assert np.all(scale[res >= 0] == 1.0) and np.all(scale >= 1.0)
    assert scale.max() <= cfg.robust_k / cfg.late_robust_k + 1e-12
    assert np.all(scale[res < -3 * sigma] > 1.8)  # 3 sigma late: Cauchy weight ratio (1 + 36) / (1 + 9)
    spk, traj = _errors(ds, est)
    assert spk < 1.5 * ROBUST_TOL_M and traj < ROBUST_TOL_M


def test_pose_sigmas_are_per_map_axis():
    # body-frame covariance (x 1 cm, y 2 cm) of a pose facing +y: in the map frame x and y swap
    cov2 = np.diag([1e-4, 4e-4, 1e-6])
    np.testing.assert_allclose(position_sigma_m(gtsam.Pose2(1.0, 2.0, np.pi / 2), cov2), [0.02, 0.01], atol=1e-12)
    cov3 = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 4e-4, 9e-4])
    pose3 = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 2), gtsam.Point3(0.0, 0.0, 1.0))
    np.testing.assert_allclose(position_sigma_m(pose3, cov3), [0.02, 0.01, 0.03], atol=1e-12)


def test_max_range_sigma_below_range_sigma_is_refused():
    with pytest.raises(ConfigError, match=r"max_range_sigma_m = 0.001, expected >= range_sigma_m"):
        GraphConfig(range_sigma_m=0.003, max_range_sigma_m=0.001)


@pytest.mark.parametrize("seed, kw", [
    (3, dict(n_speakers=6, duration_s=30.0, arrival_sigma_s=50e-6, latency_ms=0.3)),
    (5, dict(duration_s=20.0, arrival_sigma_s=30e-6, known_speakers=2, start_prior_sigma_m=0.005)),
])
def test_lm_iterates_to_the_optimum_not_to_a_small_relative_decrease(seed, kw):
    # robust kernels make Gauss-Newton converge linearly: the relative-decrease test stops while the
    # estimate is still moving along weakly determined directions; the distance-left test does not
    from fgslam.backend.init import InitConfig, initialize_window, propagate
    from fgslam.backend.optimize import levenberg_marquardt
    from fgslam.backend.solve import CONVERGED_M, make_problem, round_ordering

    ds, _ = make_dataset(SyntheticConfig(seed=seed, **kw))
    rng = np.random.default_rng(seed)
    late = rng.random(len(ds.arrivals.t_s)) < 0.2
    ds.arrivals.t_s = ds.arrivals.t_s + late * rng.exponential(0.03 / ds.speed_of_sound_mps, len(late))
    problem = make_problem(ds, GraphConfig(estimate_latency="latency_ms" in kw))
    st, n = initialize_window(problem, InitConfig())
    st = propagate(problem, st, n, InitConfig())
    K = len(problem.rounds)
    values = problem.values(st, 0, K, True)
    ordering = round_ordering(problem, values)
    graph = problem.round_factors(0, K)
    graph.push_back(problem.frame_factors("map", st))
    optimum = problem.state(levenberg_marquardt(graph, values, 2000, 0.0, ordering=ordering)[0], K, st)

    def distance(converged_m):
        res = problem.state(levenberg_marquardt(graph, values, 100, 1e-3, ordering=ordering,
                                                converged_m=converged_m)[0], K, st)
        return max(np.linalg.norm(res.position_m - optimum.position_m, axis=1).max(),
                   np.nanmax(np.linalg.norm(res.speakers_m - optimum.speakers_m, axis=1)))

    assert distance(CONVERGED_M) < CONVERGED_TOL_M
    assert distance(None) > CONVERGED_TOL_M


def test_latencies_with_unknown_clock_and_no_odometry_warn(caplog):
    """That combination leaves the latencies to the motion prior alone (docs/backend.md, "Emitter clock")."""
    from fgslam.backend.solve import make_problem

    ds, _ = make_dataset(SyntheticConfig(seed=1, duration_s=5.0, odometry=False, known_speakers=3, clock="unknown"))
    with caplog.at_level(logging.WARNING, logger="fgslam.backend.graph"):
        make_problem(ds, GraphConfig(estimate_latency=True))
    assert "latencies estimated with an unknown clock and no odometry are nearly undetermined" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fgslam.backend.graph"):
        make_problem(ds, GraphConfig(estimate_latency=False))
    assert "nearly undetermined" not in caplog.text
