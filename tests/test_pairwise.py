"""Pairwise range-difference (TDOA) solver on synthetic flights with known truth.

Tolerances (physical units):
- Hermite (WNOA) interpolation of a cubic: exact to 1e-9 m.
- Stacked factor Jacobians against central differences: 1e-5 (relative to the entry scale).
- 3D flight among 8 speakers, sigma 0.05 m, 5 % outliers up to +-3 m, no start prior:
  track RMSE <= 0.08 m (batch and iSAM2).
- Mapping with 4 of 8 speakers unknown: speaker error <= 0.15 m, track RMSE <= 0.10 m.
- One pair with a +0.25 m bias, estimated with ``bias = "pair"``: within 0.06 m.
- Height factor Jacobians against central differences: 1e-5.
- Range differences with sigma 0.3 m plus a downward range (sigma 0.01 m, offset 0.12 m unknown to the
  solver): height RMSE <= 0.03 m (measured 0.01 m; the TDOA alone measured 0.09 m) and the offset within 0.03 m.
- An unknown speaker 1.3 m above the known ones: mapped within 0.15 m without the soft speaker box,
  held at the box's top (known speakers' box + margin) to 0.05 m with it (soft bound; measured 0.035 m).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, H, L, V, X

from fgslam.backend.pairwise import PairwiseConfig, solve_pairwise
from fgslam.backend.tdoa_factor import IntervalMeasurements, height_factor, hermite_coefficients, interval_factor
from fgslam.core.metrics import interpolate_track
from fgslam.errors import ConfigError, SolverError
from fgslam.tools.csvtable import write_table
from fgslam.tools.dataset import Dataset, GroundTruth, Speaker, Tdoa, Track, replace, save_dataset

SIGMA_M = 0.05
RMSE_TOL_M = 0.08
MAP_SPEAKER_TOL_M = 0.15
MAP_RMSE_TOL_M = 0.10
BIAS_TOL_M = 0.06
HEIGHT_SIGMA_M = 0.01
HEIGHT_OFFSET_M = 0.12
HEIGHT_RMSE_TOL_M = 0.03
HEIGHT_OFFSET_TOL_M = 0.03
BOX_TOL_M = 0.05  # the bound is soft (sigma 0.01 m per excursion)

ANCHORS_M = np.array([[-3.0, -4.0, 0.2], [-3.2, 3.8, 2.9], [3.7, 3.7, 0.2], [4.1, -4.3, 3.2],
                      [-3.0, -4.4, 3.0], [3.9, -3.8, 0.2], [4.1, 3.9, 3.1], [-3.2, 3.3, 0.2]])


def _truth(t_s: np.ndarray) -> np.ndarray:
    """A figure-eight at 0.5-2 m height, ~1 m/s."""
    return np.column_stack([2.0 * np.sin(0.5 * t_s), 1.5 * np.sin(1.0 * t_s), 1.2 + 0.6 * np.sin(0.3 * t_s)])


def _flight(seed: int = 0, duration_s: float = 20.0, rate_hz: float = 200.0, outliers: float = 0.05,
            pair_bias: dict | None = None, unknown: tuple[int, ...] = (), anchors_m: np.ndarray = ANCHORS_M) -> Dataset:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, duration_s, int(duration_s * rate_hz)))
    a = rng.integers(0, 8, len(t))
    b = (a + rng.integers(1, 8, len(t))) % 8
    p = _truth(t)
    m = np.linalg.norm(p - anchors_m[b], axis=1) - np.linalg.norm(p - anchors_m[a], axis=1)
    m += rng.normal(0, SIGMA_M, len(t))
    bad = rng.random(len(t)) < outliers
    m[bad] += rng.uniform(-3, 3, bad.sum())
    for (pa, pb), bias in (pair_bias or {}).items():
        m[(a == pa) & (b == pb)] += bias
        m[(a == pb) & (b == pa)] -= bias
    speakers = [Speaker(id=f"A{i}", position=None if i in unknown else anchors_m[i].copy()) for i in range(8)]
    tt = np.arange(0, duration_s, 0.01)
    return Dataset(name="synthetic-flight", dimension=3, speakers=speakers,
                   tdoa=Tdoa(t_s=t, speaker_a=a, speaker_b=b, range_diff_m=m),
                   truth=GroundTruth(trajectory=Track(t_s=tt, position_m=_truth(tt)),
                                     speakers={f"A{i}": anchors_m[i] for i in range(8)}))


def _rmse(ds: Dataset, est) -> float:
    inner = (est.t_s > 0.5) & (est.t_s < est.t_s[-1] - 0.5)
    truth = interpolate_track(est.t_s[inner], ds.truth.trajectory.t_s, ds.truth.trajectory.position_m)
    return float(np.sqrt(np.mean(np.sum((est.position_m[inner] - truth) ** 2, axis=1))))


def test_hermite_interpolates_a_cubic_exactly():
    dt = 0.1
    coef = np.array([0.3, -1.2, 0.7, 2.0])  # x(t) = c0 + c1 t + c2 t^2 + c3 t^3

    def x(t):
        return coef[0] + coef[1] * t + coef[2] * t ** 2 + coef[3] * t ** 3

    def v(t):
        return coef[1] + 2 * coef[2] * t + 3 * coef[3] * t ** 2

    tau = np.linspace(0, dt, 7)
    w = hermite_coefficients(tau, dt)
    np.testing.assert_allclose(w @ np.array([x(0), v(0), x(dt), v(dt)]), x(tau), atol=1e-9)


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_stacked_factor_jacobians_match_numerical(loss):
    rng = np.random.default_rng(1)
    n = 12
    meas = IntervalMeasurements(
        k=0, coef=hermite_coefficients(rng.uniform(0, 0.1, n), 0.1), a=rng.integers(0, 4, n),
        b=rng.integers(4, 8, n), m=rng.normal(0, 2, n), inv_sigma=np.full(n, 1 / 0.1),
        bias=np.column_stack([rng.integers(0, 3, n), np.full(n, -1)]),
        bias_sign=np.column_stack([rng.choice([-1.0, 1.0], n), np.zeros(n)]))
    unknown = np.zeros(8, bool)
    unknown[[2, 5]] = True
    factor = interval_factor(meas, ANCHORS_M, unknown, loss, 1.5,
                             box=(np.full(3, -1.0), np.full(3, 1.2), 0.01))  # y of X(0) outside
    values = gtsam.Values()
    for key, val in [(X(0), [0.5, 1.4, 1.0]), (V(0), [0.3, -0.2, 0.1]), (X(1), [0.55, 1.35, 1.02]),
                     (V(1), [0.2, -0.1, 0.2]), (L(2), ANCHORS_M[2] + 0.1), (L(5), ANCHORS_M[5] - 0.1)]:
        values.insert(key, np.array(val, dtype=float))
    for p in range(3):
        values.insert(B(p), 0.05 * p)
    lin = factor.linearize(values)
    jac_analytic, _ = lin.jacobian()
    jac_numeric = _numeric_jacobian(factor, values, ("b",))
    scale = max(1.0, np.abs(jac_numeric).max())
    np.testing.assert_allclose(jac_analytic, jac_numeric, atol=1e-5 * scale)


@pytest.mark.parametrize("solver", ["batch", "isam2"])
def test_tracks_synthetic_flight_with_outliers_without_start(solver):
    ds = _flight(seed=2)
    est = solve_pairwise(ds, PairwiseConfig(sigma_m=SIGMA_M), solver=solver)
    assert est.position_m.shape == (len(est.t_s), 3)
    assert _rmse(ds, est) <= RMSE_TOL_M
    assert est.info["solver"] == solver and est.info["solve_time_s"] > 0
    assert set(est.speakers) == {f"A{i}" for i in range(8)}


def test_maps_four_unknown_speakers():
    unknown = (4, 5, 6, 7)
    ds = _flight(seed=3, unknown=unknown)
    est = solve_pairwise(ds, PairwiseConfig(sigma_m=SIGMA_M))
    for i in unknown:
        assert np.linalg.norm(est.speakers[f"A{i}"] - ANCHORS_M[i]) <= MAP_SPEAKER_TOL_M
        assert est.speaker_sigma_m[f"A{i}"].shape == (3,)
        assert np.all(est.speaker_sigma_m[f"A{i}"] < 0.1)
    assert _rmse(ds, est) <= MAP_RMSE_TOL_M
    # known speakers are returned as given
    np.testing.assert_array_equal(est.speakers["A0"], ANCHORS_M[0])


@pytest.mark.parametrize("solver", ["batch", "isam2"])
def test_estimates_a_pair_bias(solver):
    ds = _flight(seed=4, pair_bias={(1, 2): 0.25}, outliers=0.0)
    est = solve_pairwise(ds, PairwiseConfig(sigma_m=SIGMA_M, bias="pair", bias_sigma_m=0.3), solver=solver)
    assert abs(est.info["bias_m"]["A1-A2"] - 0.25) <= BIAS_TOL_M
    assert abs(est.info["bias_m"]["A3-A4"]) <= BIAS_TOL_M


def test_refuses_unsolvable_input():
    ds = _flight(seed=5, duration_s=3.0)
    with pytest.raises(SolverError, match="tdoa"):
        solve_pairwise(replace(ds, tdoa=None))
    few = replace(ds, speakers=[Speaker(id=s.id, position=s.position if i < 3 else None)
                                for i, s in enumerate(ds.speakers)])
    with pytest.raises(SolverError, match="known position"):
        solve_pairwise(few)
    with pytest.raises(SolverError, match="solver"):
        solve_pairwise(ds, solver="ekf")


def _numeric_jacobian(factor, values: gtsam.Values, scalar: tuple[str, ...], eps: float = 1e-6) -> np.ndarray:
    dims = {k: 1 if chr(gtsam.Symbol(k).chr()) in scalar else 3 for k in factor.keys()}
    cols = []
    for key in factor.keys():
        for i in range(dims[key]):
            delta = gtsam.VectorValues()
            for k2, d2 in dims.items():
                vec = np.zeros(d2)
                if k2 == key:
                    vec[i] = eps
                delta.insert(k2, vec)
            plus = factor.whitenedError(values.retract(delta))
            minus = factor.whitenedError(values.retract(delta.scale(-1.0)))
            cols.append((plus - minus) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("loss", ["none", "cauchy"])
def test_height_factor_jacobians_match_numerical(loss):
    rng = np.random.default_rng(6)
    n = 9
    factor = height_factor(0, hermite_coefficients(rng.uniform(0, 0.25, n), 0.25), rng.uniform(1.0, 1.6, n),
                           1 / 0.02, H(0), loss, 1.5)
    values = gtsam.Values()
    for key, val in [(X(0), [0.5, 1.4, 1.5]), (V(0), [0.3, -0.2, 0.4]), (X(1), [0.55, 1.35, 1.6]),
                     (V(1), [0.2, -0.1, -0.3])]:
        values.insert(key, np.array(val, dtype=float))
    values.insert(H(0), 0.1)
    jac_analytic, _ = factor.linearize(values).jacobian()
    np.testing.assert_allclose(jac_analytic, _numeric_jacobian(factor, values, ("h",)), atol=1e-5 * 50)


def _with_heights(ds: Dataset, folder, seed: int = 0) -> Dataset:
    """The dataset saved to ``folder`` with a downward range file: z - offset + noise at 25 Hz."""
    rng = np.random.default_rng(seed)
    save_dataset(ds, folder)
    t = np.arange(0.0, ds.tdoa.t_s.max(), 0.04)
    z = _truth(t)[:, 2]
    write_table(folder / "heights.csv", {"t_s": t, "range_m": z - HEIGHT_OFFSET_M + rng.normal(0, HEIGHT_SIGMA_M,
                                                                                                len(t))})
    return replace(ds, root=folder)


def _height_rmse(ds: Dataset, est) -> float:
    inner = (est.t_s > 0.5) & (est.t_s < est.t_s[-1] - 0.5)
    truth = interpolate_track(est.t_s[inner], ds.truth.trajectory.t_s, ds.truth.trajectory.position_m)
    return float(np.sqrt(np.mean((est.position_m[inner, 2] - truth[:, 2]) ** 2)))


def test_downward_range_fixes_the_height(tmp_path):
    noisy = 0.3
    ds = _flight(seed=7, outliers=0.0)
    ds = replace(ds, tdoa=replace(ds.tdoa, range_diff_m=ds.tdoa.range_diff_m
                                  + np.random.default_rng(8).normal(0, noisy, len(ds.tdoa))))
    ds = _with_heights(ds, tmp_path / "ds")
    without = solve_pairwise(ds, PairwiseConfig(sigma_m=noisy, vertical_psd_m2ps3=-1))
    est = solve_pairwise(ds, PairwiseConfig(sigma_m=noisy, vertical_psd_m2ps3=-1, height_file="heights.csv",
                                            height_sigma_m=HEIGHT_SIGMA_M))
    assert _height_rmse(ds, est) <= HEIGHT_RMSE_TOL_M < _height_rmse(ds, without)
    assert abs(est.info["height_offset_m"] - HEIGHT_OFFSET_M) <= HEIGHT_OFFSET_TOL_M
    isam = solve_pairwise(ds, PairwiseConfig(sigma_m=noisy, vertical_psd_m2ps3=-1, height_file="heights.csv",
                                             height_sigma_m=HEIGHT_SIGMA_M), solver="isam2")
    assert _height_rmse(ds, isam) <= HEIGHT_RMSE_TOL_M
    with pytest.raises(SolverError, match="not found"):
        solve_pairwise(ds, PairwiseConfig(height_file="missing.csv"))


def test_speaker_box_keeps_unknown_speakers_in_the_installation():
    # speaker 6 hangs 1.3 m above the known speakers (z 4.5 m against at most 3.2 m)
    anchors = ANCHORS_M.copy()
    anchors[6, 2] = 4.5
    ds = _flight(seed=9, unknown=(6,), duration_s=10.0, anchors_m=anchors)
    free = solve_pairwise(ds, PairwiseConfig(sigma_m=SIGMA_M, marginals=False))
    assert np.linalg.norm(free.speakers["A6"] - anchors[6]) <= MAP_SPEAKER_TOL_M
    margin = 0.3
    boxed = solve_pairwise(ds, PairwiseConfig(sigma_m=SIGMA_M, speaker_box_margin_m=margin, marginals=False))
    top = ANCHORS_M[[0, 1, 2, 3, 4, 5, 7], 2].max() + margin
    assert abs(boxed.speakers["A6"][2] - top) <= BOX_TOL_M


@pytest.mark.parametrize("key, value", [("sigma_m", 0.0), ("height_sigma_m", -0.1), ("knot_rate_hz", float("nan")),
                                        ("start_inlier_fraction", 1.5), ("max_iterations", 0)])
def test_bad_config_names_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"\[pairwise\] {key} = "):
        PairwiseConfig(**{key: value})
