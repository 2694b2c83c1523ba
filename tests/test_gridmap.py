"""Grid maps from range rings: ring geometry, peak and centroid estimates, ranges from pseudo-ranges."""

import numpy as np
import pytest

from fgslam.pf.gridmap import (Grid, centroid_99, grid_around, grid_loglik, map_support, refine_peak,
                               ring_loglik, speaker_map)
from fgslam.pf.rounds import (Rounds, absolute_ranges, clock_offsets, positions_at_arrivals,
                              rounds_from_arrivals)

# tolerances, in physical units
RING_TOL_M = 1e-4           # a cell's ring residual, recomputed independently (float32 maths)
PEAK_TOL_M = 0.005          # refined peak vs true speaker, 1 cm range noise, 400 rings
PEAK_TOL_OUTLIERS_M = 0.01  # the same with 10 % late (echo) arrivals
CLOCK_TOL_M = 0.001         # stable-clock offset trend through 3 mm noise and 20 % outliers: median error
CLOCK_MAX_TOL_M = 0.005     # ... and worst round
CELL_M = 0.05
SIGMA_M = 0.01


def _rings(rng, speaker, n, dim, sigma=SIGMA_M, outliers=0.0):
    """Receiver positions scattered in a 4 m box around the origin, noisy ranges to ``speaker``."""
    centers = rng.uniform(-2.0, 2.0, (n, dim))
    ranges = np.linalg.norm(centers - speaker, axis=1) + sigma * rng.standard_normal(n)
    late = rng.random(n) < outliers
    ranges[late] += rng.uniform(0.2, 1.5, late.sum())
    return centers, ranges


@pytest.mark.parametrize("dim", [2, 3])
def test_ring_cells_at_the_right_distance(dim):
    grid = grid_around(np.zeros((1, dim)), 2.0, CELL_M if dim == 2 else 0.1)
    center, radius = np.full(dim, 0.13), 1.2
    ll = grid_loglik(grid, center[None], np.array([radius]), SIGMA_M)
    sigma_eff = np.hypot(SIGMA_M, grid.cell_m / 2)
    dist = np.linalg.norm(grid.centers() - center, axis=1).reshape(grid.shape)
    # every cell carries the blurred ring's value for its own distance from the centre
    expected = -0.5 * np.minimum(((dist - radius) / sigma_eff) ** 2, 9.0)
    # d(ll)/d(dist) <= z_max / sigma_eff, so a distance error of RING_TOL_M bounds the value error
    assert np.max(np.abs(ll - expected)) < 3.0 * RING_TOL_M / sigma_eff
    # the cells on the ring (within one blur sigma) are exactly those at distance radius +- sigma_eff
    on_ring = ll >= -0.5
    assert on_ring.sum() > 0
    assert np.all(np.abs(dist[on_ring] - radius) <= sigma_eff + RING_TOL_M)
    assert np.all(np.abs(dist[~on_ring] - radius) >= sigma_eff - RING_TOL_M)


def test_grid_covers_points_and_indexes_consistently():
    pts = np.array([[0.0, 0.0], [3.0, 1.0]])
    grid = grid_around(pts, 0.5, 0.1)
    lo, hi = grid.extent_m()
    assert np.all(lo <= pts.min(0) - 0.5 + 1e-9) and np.all(hi >= pts.max(0) + 0.5 - 1e-9)
    centers = grid.centers()
    assert centers.shape == (int(np.prod(grid.shape)), 2)
    np.testing.assert_allclose(centers[0], grid.origin_m)
    np.testing.assert_allclose(centers[-1], grid.index_to_point(np.array(grid.shape) - 1))


@pytest.mark.parametrize("dim", [2, 3])
def test_map_peak_at_known_speaker(dim):
    rng = np.random.default_rng(3)
    speaker = np.array([0.71, -0.43, 0.37][:dim])
    centers, ranges = _rings(rng, speaker, 400, dim)
    cell = CELL_M if dim == 2 else 0.1
    grid = grid_around(np.vstack([centers, speaker]), 0.5, cell)
    m = speaker_map(grid, centers, ranges, SIGMA_M)
    assert np.linalg.norm(m.peak_m - speaker) < PEAK_TOL_M
    # the original's centroid is cell-limited: within one cell of the truth
    assert np.linalg.norm(m.centroid_m - speaker) < cell * np.sqrt(dim)
    # the likelihood width at the peak is small and positive
    assert np.all(m.peak_sigma_m > 0) and np.all(m.peak_sigma_m < 0.01)
    assert not m.on_border


def test_peak_robust_to_echo_outliers():
    rng = np.random.default_rng(4)
    speaker = np.array([-1.1, 0.6])
    centers, ranges = _rings(rng, speaker, 400, 2, outliers=0.10)
    grid = grid_around(np.vstack([centers, speaker]), 0.5, CELL_M)
    m = speaker_map(grid, centers, ranges, SIGMA_M)
    assert np.linalg.norm(m.peak_m - speaker) < PEAK_TOL_OUTLIERS_M


def test_centroid_99_is_the_mean_of_the_top_cells():
    grid = Grid(origin_m=np.zeros(2), cell_m=1.0, shape=(4, 4))
    ll = np.full((4, 4), -100.0)
    ll[1, 2] = ll[2, 2] = 0.0  # two equal maxima: the centroid lies between them
    np.testing.assert_allclose(centroid_99(grid, ll), [1.5, 2.0])


def test_map_support_normalized_and_shifted_to_the_refined_peak():
    rng = np.random.default_rng(5)
    speaker = np.array([0.33, 0.21])
    centers, ranges = _rings(rng, speaker, 50, 2, sigma=0.05)
    grid = grid_around(np.vstack([centers, speaker]), 0.5, CELL_M)
    ll = grid_loglik(grid, centers, ranges, 0.05)
    peak, _ = refine_peak(grid, ll, centers, ranges, 0.05)
    best = grid.index_to_point(np.array(np.unravel_index(np.argmax(ll), ll.shape)))
    pts, w = map_support(grid, ll, shift_m=peak - best)
    assert len(pts) > 1 and abs(w.sum() - 1) < 1e-12 and np.all(w > 0)
    np.testing.assert_allclose(pts[np.argmax(w)], peak, atol=1e-12)


def test_ring_loglik_chunks_match_one_block():
    rng = np.random.default_rng(6)
    pts = rng.uniform(-1, 1, (3000, 2))
    centers, ranges = _rings(rng, np.zeros(2), 3000, 2)  # 9e6 elements: several blocks
    full = ring_loglik(pts, centers, ranges, 0.05)
    parts = ring_loglik(pts, centers[:1500], ranges[:1500], 0.05) + ring_loglik(pts, centers[1500:],
                                                                               ranges[1500:], 0.05)
    np.testing.assert_allclose(full, parts, rtol=1e-5)


def test_absolute_ranges_from_pseudo_ranges_and_a_known_speaker():
    rng = np.random.default_rng(7)
    c, period = 343.0, 0.25
    speakers = np.array([[0.0, 0.0], [4.0, 1.0], [1.0, 3.0]])
    n = 30
    t_track = np.linspace(0, 10, 1001)
    track = np.column_stack([1 + 0.1 * t_track, 1 + 0.05 * t_track])
    rows = []
    for k in range(n):
        b_s = rng.uniform(-0.01, 0.01)  # unknown round offset
        for j, s in enumerate(speakers):
            t = 0.1 + k * period + b_s
            for _ in range(4):
                p = np.array([np.interp(t, t_track, track[:, a]) for a in range(2)])
                t = 0.1 + k * period + b_s + np.linalg.norm(p - s) / c
            rows.append((k, j, t))
    r = np.array(rows)
    rounds = rounds_from_arrivals(r[:, 0].astype(int), r[:, 1].astype(int), r[:, 2], 3, period, c, 0.1)
    known = np.full((3, 2), np.nan)
    known[0] = speakers[0]
    pos = positions_at_arrivals(rounds, t_track, track)
    ranges = absolute_ranges(rounds, pos, known)
    true = np.linalg.norm(pos - speakers[None], axis=2)
    np.testing.assert_allclose(ranges, true, atol=1e-6)


def test_save_maps_3d_writes_npy_png_and_grid(tmp_path):
    import json

    from fgslam.pf.plots import save_maps

    rng = np.random.default_rng(8)
    speaker = np.array([0.4, -0.3, 0.5])
    centers, ranges = _rings(rng, speaker, 100, 3)
    grid = grid_around(np.vstack([centers, speaker]), 0.3, 0.1)
    m = speaker_map(grid, centers, ranges, SIGMA_M)
    written = save_maps(tmp_path, {"S7": m}, truth={"S7": speaker}, trajectory_m=centers)
    assert {p.name for p in written} == {"S7.npy", "S7.png", "grid.json"}
    arr = np.load(tmp_path / "maps" / "S7.npy")
    meta = json.loads((tmp_path / "maps" / "grid.json").read_text())["S7"]
    assert arr.shape == grid.shape and meta["shape"] == list(grid.shape)
    # the saved map peaks in the cell holding the refined peak
    best = grid.index_to_point(np.array(np.unravel_index(np.argmax(arr), arr.shape)))
    assert np.all(np.abs(best - m.peak_m) <= grid.cell_m)


def test_clock_offsets_follow_the_trend_through_outliers():
    rng = np.random.default_rng(9)
    k = np.arange(600)
    true_m = 3.7 + 0.0069 * 0.1 * k + 0.002 * np.sin(k / 100.0)  # 20 ppm drift and a slow wander
    offset = true_m + 0.003 * rng.standard_normal(len(k))
    late = rng.random(len(k)) < 0.2
    offset[late] += rng.uniform(0.05, 1.0, late.sum())
    offset[::37] = np.nan  # rounds without a known speaker
    rounds = Rounds(round=k, t_s=0.1 * k, arrival_t_s=np.zeros((len(k), 1)), pseudo_range_m=np.zeros((len(k), 1)))
    model = clock_offsets(rounds, offset, 0.1)
    assert np.all(np.isfinite(model))
    assert np.median(np.abs(model - true_m)) < CLOCK_TOL_M and np.max(np.abs(model - true_m)) < CLOCK_MAX_TOL_M
