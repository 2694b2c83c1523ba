"""Grid maps of one speaker's position from range rings (2D pixels or 3D voxels).

Each round's absolute range r_k from a known receiver position x_k puts the
speaker on a ring (sphere in 3D) of radius r_k around x_k. Blurred by the
range uncertainty, its log-likelihood is accumulated over the rounds:

    L(s) = sum_k -0.5 * min(((|s - x_k| - r_k) / sigma)^2, z_max^2)

The truncation at ``z_max`` makes echo outliers cost a bounded amount, like a
Gaussian plus uniform mixture, at the price of one comparison. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: rings x cells per block when accumulating rings, and cells per chunk: sized for the CPU cache
_BLOCK_ELEMENTS = 262_144
_CELL_CHUNK = 16_384


@dataclass(frozen=True)
class Grid:
    """A regular grid; cell i along axis a has its centre at ``origin_m[a] + i * cell_m``.

    Attributes
    ----------
    origin_m : ndarray, (d,)
        Centre of the first cell, m.
    cell_m : float
        Cell (voxel) edge, m.
    shape : tuple of int, length d
    """

    origin_m: np.ndarray
    cell_m: float
    shape: tuple[int, ...]

    @property
    def dimension(self) -> int:
        return len(self.shape)

    def axes(self) -> list[np.ndarray]:
        """Cell-centre coordinates along each axis, m."""
        return [self.origin_m[a] + self.cell_m * np.arange(n) for a, n in enumerate(self.shape)]

    def centers(self) -> np.ndarray:
        """All cell centres, (prod(shape), d), m, C order."""
        mesh = np.meshgrid(*self.axes(), indexing="ij")
        return np.column_stack([m.ravel() for m in mesh])

    def index_to_point(self, index: np.ndarray) -> np.ndarray:
        """Cell indices (..., d) to points (..., d), m (fractional indices allowed)."""
        return self.origin_m + self.cell_m * np.asarray(index, dtype=float)

    def extent_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper cell edges, (d,) each, m."""
        lo = self.origin_m - self.cell_m / 2
        return lo, lo + self.cell_m * np.array(self.shape)


def grid_around(points_m: np.ndarray, margin_m: float | np.ndarray, cell_m: float) -> Grid:
    """The grid covering the bounding box of ``points_m`` (N, d), grown by ``margin_m`` (scalar or (d,)) per side."""
    lo = np.min(points_m, axis=0) - margin_m
    hi = np.max(points_m, axis=0) + margin_m
    shape = tuple(int(n) for n in np.maximum(1, np.ceil((hi - lo) / cell_m).astype(int)))
    return Grid(origin_m=lo + cell_m / 2, cell_m=float(cell_m), shape=shape)


def ring_loglik(points_m: np.ndarray, center_m: np.ndarray, range_m: np.ndarray, sigma_m: float,
                z_max: float = 3.0) -> np.ndarray:
    """Accumulated truncated-Gaussian ring log-likelihood at ``points_m``.

    Parameters
    ----------
    points_m : ndarray, (P, d)
        Where to evaluate (cell centres, or a fine local patch).
    center_m : ndarray, (K, d)
        Receiver position of each ring, m.
    range_m : ndarray, (K,)
        Ring radius, m.
    sigma_m : float
        Radial blur (range uncertainty), m.
    z_max : float
        Residuals beyond ``z_max`` sigma cost no more than at ``z_max``.

    Returns
    -------
    ndarray, (P,) float64
        Sum over rings of ``-0.5 min(z^2, z_max^2)``; 0 is the best possible per ring.
    """
    points = np.ascontiguousarray(np.asarray(points_m, dtype=np.float32).T)  # (d, P): one row per axis
    centers = np.asarray(center_m, dtype=np.float32)
    radii = np.asarray(range_m, dtype=np.float32)
    n = points.shape[1]
    out = np.zeros(n, dtype=np.float64)
    if n == 0 or len(centers) == 0:
        return out
    # blocks of (rounds x cells) small enough to stay in cache, worked on in place in two buffers
    cells = min(n, _CELL_CHUNK)
    block = max(1, min(len(centers), _BLOCK_ELEMENTS // cells))
    res = np.empty((block, cells), dtype=np.float32)
    tmp = np.empty((block, cells), dtype=np.float32)
    cap = np.float32((z_max * sigma_m) ** 2)
    for p0 in range(0, n, cells):
        pts = points[:, p0:p0 + cells]
        m = pts.shape[1]
        acc = np.zeros(m, dtype=np.float64)
        for k0 in range(0, len(centers), block):
            c = centers[k0:k0 + block]
            r, t = res[:len(c), :m], tmp[:len(c), :m]
            np.subtract(pts[0][None, :], c[:, 0, None], out=r)
            np.multiply(r, r, out=r)
            for a in range(1, pts.shape[0]):
                np.subtract(pts[a][None, :], c[:, a, None], out=t)
                np.multiply(t, t, out=t)
                np.add(r, t, out=r)
            np.sqrt(r, out=r)
            np.subtract(r, radii[k0:k0 + len(c), None], out=r)  # radial residual, m
            np.multiply(r, r, out=r)
            np.minimum(r, cap, out=r)
            acc += r.sum(axis=0, dtype=np.float64)
        out[p0:p0 + m] = -0.5 / sigma_m ** 2 * acc
    return out


def grid_loglik(grid: Grid, center_m: np.ndarray, range_m: np.ndarray, sigma_m: float,
                z_max: float = 3.0) -> np.ndarray:
    """:func:`ring_loglik` on every cell of ``grid``, shaped ``grid.shape``.

    The blur is widened to at least half a cell, so that a thin ring cannot
    fall between cell centres.
    """
    sigma_eff = float(np.hypot(sigma_m, grid.cell_m / 2))
    return ring_loglik(grid.centers(), center_m, range_m, sigma_eff, z_max).reshape(grid.shape)


def centroid_99(grid: Grid, loglik: np.ndarray, fraction: float = 0.99) -> np.ndarray:
    """The original's estimate: centroid of the cells within ``fraction`` of the map's maximum.

    The accumulated log-likelihood is scaled to 0..1 (min to max) first, as the
    original scaled its map, then the cells at or above ``fraction`` are averaged.

    Returns
    -------
    ndarray, (d,), m
    """
    lo, hi = float(loglik.min()), float(loglik.max())
    scaled = (loglik - lo) / (hi - lo) if hi > lo else np.ones_like(loglik)
    idx = np.argwhere(scaled >= fraction)
    return grid.index_to_point(idx.mean(axis=0))


def refine_peak(grid: Grid, loglik: np.ndarray, center_m: np.ndarray, range_m: np.ndarray, sigma_m: float,
                z_max: float = 3.0, zoom: int = 8, levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The map's peak, refined below one cell.

    Starting at the best cell, the exact ring log-likelihood (with the true
    ``sigma_m``, not the widened map blur) is evaluated on a local patch of
    +-1.5 cells at ``cell / zoom`` spacing, ``levels`` times zooming in on the
    best patch point; a parabola through the last patch's best point and its
    neighbours gives the sub-sample peak.

    Returns
    -------
    peak_m : ndarray, (d,)
        Refined speaker position, m.
    sigma_m : ndarray, (d,)
        Per-axis one-sigma width of the likelihood at the peak (from the
        parabola curvature), m; optimistic, since rings are treated as independent.
    """
    d = grid.dimension
    best = grid.index_to_point(np.array(np.unravel_index(int(np.argmax(loglik)), loglik.shape)))
    step = grid.cell_m
    half = int(np.ceil(1.5 * zoom))
    offsets = np.arange(-half, half + 1)
    mesh = np.meshgrid(*([offsets] * d), indexing="ij")
    patch_idx = np.column_stack([m.ravel() for m in mesh])
    for _ in range(levels):
        step = step / zoom
        for _climb in range(20):
            values = ring_loglik(best + step * patch_idx, center_m, range_m, sigma_m, z_max)
            values = values.reshape((len(offsets),) * d)
            arg = np.array(np.unravel_index(int(np.argmax(values)), values.shape))
            best = best + step * (arg - half)
            # a best point on the patch border: the peak lies further out (the coarse cell
            # was off, e.g. along a poorly observed axis), so climb on from there
            if np.all((arg > 0) & (arg < 2 * half)):
                break
    # parabola per axis through the best point and its two neighbours
    peak = best.copy()
    sigma = np.full(d, step)
    for a in range(d):
        if 0 < arg[a] < len(offsets) - 1:
            lo_i, hi_i = arg.copy(), arg.copy()
            lo_i[a] -= 1
            hi_i[a] += 1
            f0, fm, fp = values[tuple(arg)], values[tuple(lo_i)], values[tuple(hi_i)]
            curv = fm - 2 * f0 + fp
            if curv < 0:
                peak[a] += step * 0.5 * (fm - fp) / curv
                sigma[a] = step / np.sqrt(-curv)
    return peak, sigma


def map_support(grid: Grid, loglik: np.ndarray, shift_m: np.ndarray | None = None, min_ratio: float = 1e-3,
                max_points: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """The map as weighted points: the cells whose likelihood is at least ``min_ratio`` of the peak.

    Parameters
    ----------
    shift_m : ndarray, (d,), optional
        Moves every point, e.g. by the sub-cell offset of the refined peak from
        the best cell centre, so the points' mode sits on the refined peak.
    max_points : int
        At most this many of the best cells are kept.

    Returns
    -------
    points_m : ndarray, (P, d)
    weights : ndarray, (P,), summing to 1
    """
    flat = loglik.ravel()
    order = np.argsort(flat)[::-1][:max_points]
    rel = np.exp(flat[order] - flat[order[0]])
    keep = order[rel >= min_ratio]
    w = np.exp(flat[keep] - flat[keep[0]])
    points = grid.index_to_point(np.column_stack(np.unravel_index(keep, loglik.shape)))
    if shift_m is not None:
        points = points + shift_m
    return points, w / w.sum()


@dataclass
class SpeakerMap:
    """One speaker's grid map and the estimates read from it.

    Attributes
    ----------
    grid : Grid
    loglik : ndarray, grid.shape
        Accumulated ring log-likelihood (0 = every ring passes through the cell).
    peak_m, peak_sigma_m : ndarray, (d,)
        Refined peak and its per-axis likelihood width, m (:func:`refine_peak`).
    centroid_m : ndarray, (d,)
        The original's centroid of the cells within 99 % of the maximum, m.
    support_m, support_weight : ndarray, (P, d) and (P,)
        The map as weighted points for the particle filter (:func:`map_support`).
    n_rings : int
        Number of rounds that drew a ring.
    """

    grid: Grid
    loglik: np.ndarray
    peak_m: np.ndarray
    peak_sigma_m: np.ndarray
    centroid_m: np.ndarray
    support_m: np.ndarray
    support_weight: np.ndarray
    n_rings: int

    @property
    def on_border(self) -> bool:
        """The best cell touches the grid's border (the speaker may lie outside the grid)."""
        idx = np.unravel_index(int(np.argmax(self.loglik)), self.loglik.shape)
        return any(i == 0 or i == n - 1 for i, n in zip(idx, self.loglik.shape))


def speaker_map(grid: Grid, center_m: np.ndarray, range_m: np.ndarray, sigma_m: float, z_max: float = 3.0,
                min_ratio: float = 1e-3, max_points: int = 256) -> SpeakerMap:
    """Build one speaker's map from rings (K,) and read its estimates.

    Parameters
    ----------
    center_m : ndarray, (K, d)
        Receiver positions, m.
    range_m : ndarray, (K,)
        Absolute ranges to the speaker, m.
    sigma_m : float
        Range noise, m.
    """
    loglik = grid_loglik(grid, center_m, range_m, sigma_m, z_max)
    peak, peak_sigma = refine_peak(grid, loglik, center_m, range_m, sigma_m, z_max)
    best = grid.index_to_point(np.array(np.unravel_index(int(np.argmax(loglik)), loglik.shape)))
    points, weights = map_support(grid, loglik, shift_m=peak - best, min_ratio=min_ratio, max_points=max_points)
    return SpeakerMap(grid=grid, loglik=loglik, peak_m=peak, peak_sigma_m=peak_sigma,
                      centroid_m=centroid_99(grid, loglik), support_m=points, support_weight=weights,
                      n_rings=len(range_m))
