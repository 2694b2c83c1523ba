"""Particle filter: resampling, convergence on synthetic data with known maps, determinism, the backend entry."""

import json
from dataclasses import replace

import numpy as np
import pytest

from fgslam.backend.synthetic import SyntheticConfig, make_dataset
from fgslam.config import section_from_dict
from fgslam.errors import ConfigError, DatasetError, SolverError
from fgslam.estimate import Estimate
from fgslam.pf import PfConfig, build_maps, localize, problem_from_dataset, run_pf
from fgslam.pf import particles as pf
from fgslam.pf.slam import heading_from_poses, initial_particles, make_grid, odometry_sigmas
from fgslam.tools.dataset import Speaker
from fgslam.tools.results import compute_metrics

# tolerances, in physical units
PF_RMSE_TOL_M = 0.05        # PF trajectory RMSE with good maps (the target)
LOCALIZE_TOL_M = 0.05       # RMSE over the second half, PF started anywhere in the room, 3 known speakers
MAP_TOL_M = 0.01            # grid-map error with truth poses, 1 cm range noise
RESAMPLE_MEAN_TOL_M = 0.01  # weighted mean before vs. plain mean after resampling 20 000 particles
CLOCK_DRIFT_TOL_PPM = 3.0   # emitter clock drift tracked by the clock filter (true: 20 ppm)
PF_VS_POSES_TOL_M = 0.03    # PF on maps from the iSAM2 trajectory vs that trajectory
N_PARTICLES = 1000          # enough for these 2D cases, and quick


def synthetic(**kw):
    return make_dataset(SyntheticConfig(**kw))[0]


@pytest.fixture(scope="module")
def ds2():
    # 4 speakers, 1 known; arrival noise 10 us (3.4 mm), 0.1 s rounds, odometry in its own frame
    return synthetic(seed=11, dimension=2, n_speakers=4, known_speakers=1, duration_s=30.0)


def test_systematic_resample_preserves_weights_meaning():
    rng = np.random.default_rng(0)
    n = 20000
    w = rng.random(n) ** 4
    w /= w.sum()
    idx = pf.systematic_resample(w, rng)
    counts = np.bincount(idx, minlength=n)
    # every particle is drawn floor(N w) or ceil(N w) times
    assert np.all(counts >= np.floor(n * w) - 1e-9) and np.all(counts <= np.ceil(n * w) + 1e-9)
    x = rng.normal(0.0, 1.0, (n, 2))
    assert np.linalg.norm(x[idx].mean(0) - w @ x) < RESAMPLE_MEAN_TOL_M


def test_regularized_resampling_keeps_mean_and_resets_weights():
    rng = np.random.default_rng(1)
    n = 20000
    pos = rng.normal([1.0, 2.0], 0.3, (n, 2))
    w = np.exp(-0.5 * np.sum((pos - [1.2, 2.1]) ** 2, axis=1) / 0.2 ** 2)
    p = pf.Particles(position_m=pos, phi_rad=np.zeros(n), weight=w / w.sum())
    mean_before, _ = p.mean()
    spread_before = p.spread_m()
    pf.resample_regularized(p, rng, bandwidth=1.0)
    assert np.allclose(p.weight, 1.0 / n)
    assert np.linalg.norm(p.position_m.mean(0) - mean_before) < RESAMPLE_MEAN_TOL_M
    # the jitter widens the cloud only a little (Silverman bandwidth ~ 0.13 at N = 20000, d = 2)
    assert spread_before <= p.spread_m() < 1.05 * spread_before


def test_rotate_xy():
    out = pf.rotate_xy(np.array([np.pi / 2, np.pi]), np.array([1.0, 0.0, 0.5]))
    np.testing.assert_allclose(out, [[0.0, 1.0, 0.5], [-1.0, 0.0, 0.5]], atol=1e-12)


def test_pf_converges_with_known_maps(ds2):
    cfg = PfConfig(particles=N_PARTICLES, seed=3)
    prob = problem_from_dataset(ds2)
    truth = ds2.truth.trajectory
    maps = build_maps(prob, truth.t_s, truth.position_m, cfg)
    for j, m in maps.items():
        assert np.linalg.norm(m.peak_m - ds2.truth.speakers[prob.ids[j]]) < MAP_TOL_M
    rng = np.random.default_rng(cfg.seed)
    # started 0.28 m off, the odometry frame's heading known only within +-0.2 rad
    start = truth.position_m[0] + np.array([0.2, -0.2])
    heading = heading_from_poses(prob, truth.t_s, truth.position_m) + 0.2
    init = initial_particles(prob, cfg, rng, start, 0.3, heading, 0.2, maps[1].grid)
    track = localize(prob, maps, init, cfg, rng, odometry_sigmas(ds2, cfg), progress=False)
    est = Estimate(t_s=prob.rounds.t_s, position_m=track["position_m"])
    assert compute_metrics(ds2, est)["trajectory"]["rmse_m"] < PF_RMSE_TOL_M


def test_pf_localizes_from_anywhere_with_three_known_speakers():
    ds = synthetic(seed=12, dimension=2, n_speakers=3, known_speakers=3, duration_s=20.0, arrival_sigma_s=30e-6)
    ds.start = None
    cfg = PfConfig(particles=2000, seed=4)  # uniform start over the room and unknown heading
    est = run_pf(ds, cfg, progress=False)
    second_half = est.t_s > est.t_s[len(est.t_s) // 2]
    err = compute_metrics(ds, est, mask=second_half)["trajectory"]["rmse_m"]
    assert err < LOCALIZE_TOL_M


def test_fixed_seed_gives_identical_outputs(ds2):
    poses = Estimate(t_s=ds2.truth.trajectory.t_s, position_m=ds2.truth.trajectory.position_m)
    cfg = PfConfig(particles=300, seed=7)
    a = run_pf(ds2, cfg, poses=poses, progress=False)
    b = run_pf(ds2, cfg, poses=poses, progress=False)
    c = run_pf(ds2, replace(cfg, seed=8), poses=poses, progress=False)
    np.testing.assert_array_equal(a.position_m, b.position_m)
    np.testing.assert_array_equal(a.yaw_rad, b.yaw_rad)
    assert all(np.array_equal(a.speakers[s], b.speakers[s]) for s in a.speakers)
    assert not np.array_equal(a.position_m, c.position_m)


def test_run_pf_writes_maps_and_returns_an_estimate(ds2, tmp_path):
    poses = Estimate(t_s=ds2.truth.trajectory.t_s, position_m=ds2.truth.trajectory.position_m)
    est = run_pf(ds2, PfConfig(particles=300), poses=poses, out_dir=tmp_path, progress=False)
    assert est.position_m.shape == (len(est.t_s), 2) and set(est.speakers) == set(ds2.speaker_ids)
    np.testing.assert_array_equal(est.speakers["S0"], ds2.speakers[0].position)  # known speaker as given
    meta = json.loads((tmp_path / "maps" / "grid.json").read_text())
    for sid in ("S1", "S2", "S3"):
        arr = np.load(tmp_path / "maps" / f"{sid}.npy")
        assert list(arr.shape) == meta[sid]["shape"]
        assert (tmp_path / "maps" / f"{sid}.png").stat().st_size > 1000
        assert sid in est.info["centroid99"]
    assert "pf_minus_poses_rmse_m" in est.info and est.info["rounds_per_s"] > 0
    json.dumps(est.info)  # reports need it JSON-serialisable


def test_user_errors_are_one_line_fgslam_errors(ds2):
    no_known = replace(ds2, speakers=[Speaker(id=s.id) for s in ds2.speakers])
    with pytest.raises(SolverError, match="known position"):
        problem_from_dataset(no_known)
    with pytest.raises(DatasetError, match="arrivals"):
        problem_from_dataset(replace(ds2, arrivals=None))
    with pytest.raises(ConfigError, match="particles"):
        section_from_dict(PfConfig, {"particles": 1}, "run.toml: [pf]")
    with pytest.raises(SolverError, match="bounds_m"):
        make_grid(problem_from_dataset(ds2), PfConfig(bounds_m=[0.0, 1.0]), np.zeros((1, 2)))


def test_clock_filter_tracks_the_emitter_drift(ds2):
    truth = ds2.truth.trajectory
    poses = Estimate(t_s=truth.t_s, position_m=truth.position_m)
    est = run_pf(ds2, PfConfig(particles=N_PARTICLES, seed=5), poses=poses, progress=False)
    assert est.info["clock_model"]
    assert abs(est.info["clock_drift_ppm"] - SyntheticConfig().clock_drift_ppm) < CLOCK_DRIFT_TOL_PPM


def test_one_known_speaker_takes_the_isam2_trajectory(ds2):
    est = run_pf(ds2, PfConfig(particles=N_PARTICLES), progress=False)  # poses = "auto"
    assert est.info["poses_source"] == "isam2" and est.info["mode"] == "maps-from-poses"
    assert est.info["pf_minus_poses_rmse_m"] < PF_VS_POSES_TOL_M
