"""Particle-filter localization against speaker maps (vectorized over particles; pure numpy).

A particle is a receiver position in the map frame plus ``phi``, the heading
of the odometry frame in the map frame: odometry increments are rotated by
``phi`` before they move the particle, and ``phi`` random-walks, which models
both an unknown odometry frame and gyro drift.

Weights: in each round the particle's position fixes the round offset from the
known speakers' pseudo-ranges, hence a predicted ring radius to every speaker;
the ring, blurred by the range noise, is correlated with the speaker's map
(the map held as weighted points, :func:`fgslam.pf.gridmap.map_support`).

With a stable emitter clock the round offset is no longer free: it follows an
offset-and-drift model, tracked per particle by a Kalman filter (Rao-
Blackwellized: the model is linear, so every particle shares one covariance
and gain, and only the means differ). Its innovation then weighs the particle
too: with the clock known, even one known speaker gives an absolute range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fgslam.pf.rounds import round_offsets


@dataclass
class Particles:
    """N particles: ``position_m`` (N, d), ``phi_rad`` (N,), normalized ``weight`` (N,).

    ``clock_m`` (N, 2) are the per-particle Kalman means of the round offset
    (m) and its drift (m/s), ``clock_cov`` (2, 2) their shared covariance; both
    None when every round's offset is independent (``clock = "unknown"``).
    """

    position_m: np.ndarray
    phi_rad: np.ndarray
    weight: np.ndarray
    clock_m: np.ndarray | None = None
    clock_cov: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.weight)

    def mean(self) -> tuple[np.ndarray, float]:
        """Weighted mean position (d,) and circular mean heading offset, rad."""
        w = self.weight
        phi = math.atan2(float(w @ np.sin(self.phi_rad)), float(w @ np.cos(self.phi_rad)))
        return w @ self.position_m, phi

    def spread_m(self) -> float:
        """Weighted RMS distance of the particles from their mean, m."""
        mu, _ = self.mean()
        return float(np.sqrt(self.weight @ np.sum((self.position_m - mu) ** 2, axis=1)))


def rotate_xy(phi_rad: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rotate ``vec`` (d,) or (N, d) about z by ``phi_rad`` (N,); z (3D) unchanged. Returns (N, d)."""
    vec = np.broadcast_to(vec, (len(phi_rad), vec.shape[-1]))
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    out = vec.copy()
    out[:, 0] = c * vec[:, 0] - s * vec[:, 1]
    out[:, 1] = s * vec[:, 0] + c * vec[:, 1]
    return out


def effective_sample_size(weight: np.ndarray) -> float:
    """1 / sum(w^2) of normalized weights."""
    return float(1.0 / np.sum(weight ** 2))


def systematic_resample(weight: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (N,) drawn by systematic resampling: one uniform offset, N evenly spaced pointers.

    Particle i is drawn floor(N w_i) or ceil(N w_i) times, so the resampled
    (equally weighted) set represents the same distribution with least added variance.
    """
    n = len(weight)
    pointers = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weight)
    cumulative[-1] = 1.0  # guard against round-off leaving the last pointer unmatched
    return np.searchsorted(cumulative, pointers, side="right")


def move(p: Particles, delta_odom_m: np.ndarray, sigma_m: float, sigma_phi_rad: float,
         rng: np.random.Generator, dt_s: float = 0.0, clock_walk: tuple[float, float] = (0.0, 0.0)) -> None:
    """Motion update in place: odometry increment rotated by each particle's heading offset, plus noise.

    The clock filter (if any) predicts over ``dt_s`` of emission time with
    random walks ``clock_walk`` = (offset m, drift m/s) per sqrt(s).
    """
    n, d = p.position_m.shape
    p.phi_rad = p.phi_rad + sigma_phi_rad * rng.standard_normal(n)
    p.position_m = p.position_m + rotate_xy(p.phi_rad, delta_odom_m) + sigma_m * rng.standard_normal((n, d))
    if p.clock_m is not None:
        f = np.array([[1.0, dt_s], [0.0, 1.0]])
        p.clock_m = p.clock_m @ f.T
        p.clock_cov = f @ p.clock_cov @ f.T + np.diag(np.square(clock_walk)) * dt_s


def log_likelihood(p: Particles, pseudo_range_m: np.ndarray, arrival_offset_odom_m: np.ndarray,
                   known_m: np.ndarray, supports: list[tuple[np.ndarray, np.ndarray] | None],
                   sigma_m: float, z_max: float, clock_jitter_m: float = 0.0) -> np.ndarray:
    """Log-likelihood (N,) of one round's pseudo-ranges for every particle (and the clock filter's update).

    Parameters
    ----------
    pseudo_range_m : ndarray, (S,)
        The round's pseudo-ranges, NaN where missed.
    arrival_offset_odom_m : ndarray, (S, d)
        Odometry displacement from the round time to each arrival (odometry
        frame), so each range is predicted where the receiver was when it heard.
    known_m : ndarray, (S, d)
        Known speaker positions (NaN rows where unknown).
    supports : list of (points (P, d), weights (P,)) or None, length S
        Each unknown speaker's map; None skips the speaker.
    sigma_m : float
        Range noise of one ring, m.
    z_max : float
        Residuals beyond ``z_max`` sigma are treated as outliers (constant floor).
    clock_jitter_m : float
        White noise of the round offset about the clock model, m.
    """
    n, d = p.position_m.shape
    present = np.isfinite(pseudo_range_m)
    n_known = int(np.sum(present & np.isfinite(known_m[:, 0])))
    out = np.zeros(n)
    if n_known == 0:
        return out
    # receiver at each arrival, (N, S, d)
    pos = p.position_m[:, None, :] + np.stack(
        [rotate_xy(p.phi_rad, arrival_offset_odom_m[j]) for j in range(len(pseudo_range_m))], axis=1)
    round_offset = round_offsets(pseudo_range_m[None, :], pos, known_m)  # (N,)
    floor = math.exp(-0.5 * z_max * z_max)
    # the round's offset averages the known speakers' noise in: each predicted ring carries it too
    sigma_known = sigma_unknown = sigma_m * math.sqrt(1.0 + 1.0 / n_known)
    offset = round_offset
    if p.clock_m is not None:
        # clock filter: the round offset is a measurement of the modelled offset
        var = p.clock_cov[0, 0] + sigma_m ** 2 / n_known + clock_jitter_m ** 2
        nu = round_offset - p.clock_m[:, 0]
        zz = nu * nu / var
        out += np.log(np.exp(-0.5 * zz) + floor)
        gain = p.clock_cov[:, 0] / var
        inlier = zz <= z_max * z_max  # an outlying known arrival must not drag the clock
        p.clock_m = p.clock_m + (nu * inlier)[:, None] * gain[None, :]
        p.clock_cov = p.clock_cov - np.outer(gain, p.clock_cov[0, :])
        offset = p.clock_m[:, 0]
        sigma_unknown = math.sqrt(sigma_m ** 2 + p.clock_cov[0, 0] + clock_jitter_m ** 2)
    for j in np.nonzero(present)[0]:
        if np.isfinite(known_m[j, 0]):
            if n_known < 2:
                continue  # the only known speaker defines the round offset: no more information
            points, weights = known_m[j][None, :], np.ones(1)
            radius, sigma = pseudo_range_m[j] - round_offset, sigma_known
        elif supports[j] is None:
            continue
        else:
            points, weights = supports[j]
            radius, sigma = pseudo_range_m[j] - offset, sigma_unknown  # (N,) predicted ring radius
        dist = np.sqrt(np.sum((pos[:, j, None, :] - points[None, :, :]) ** 2, axis=-1))  # (N, P)
        z = (dist - radius[:, None]) / sigma
        out += np.log(np.exp(-0.5 * z * z) @ weights + floor)
    return out


def reweight(p: Particles, loglik: np.ndarray) -> None:
    """Multiply the weights by the likelihood and normalize (in the log domain, against underflow)."""
    logw = np.log(np.maximum(p.weight, 1e-300)) + loglik
    logw -= logw.max()
    w = np.exp(logw)
    p.weight = w / w.sum()


def resample_regularized(p: Particles, rng: np.random.Generator, bandwidth: float = 1.0,
                         min_jitter_m: float = 0.0) -> None:
    """Systematic resampling, then a Gaussian kernel jitter (regularized PF) against sample impoverishment.

    The kernel is the weighted per-axis spread times Silverman's optimal
    bandwidth ``(4 / (N (d + 2)))^(1 / (d + 4))``, scaled by ``bandwidth``.
    """
    n, d = p.position_m.shape
    mu = p.weight @ p.position_m
    std = np.sqrt(p.weight @ (p.position_m - mu) ** 2)
    phi_std = math.sqrt(max(0.0, -2.0 * math.log(max(1e-12, abs(p.weight @ np.exp(1j * p.phi_rad))))))
    h = bandwidth * (4.0 / (n * (d + 2))) ** (1.0 / (d + 4))
    idx = systematic_resample(p.weight, rng)
    p.position_m = p.position_m[idx] + np.maximum(h * std, min_jitter_m) * rng.standard_normal((n, d))
    p.phi_rad = p.phi_rad[idx] + h * phi_std * rng.standard_normal(n)
    if p.clock_m is not None:
        p.clock_m = p.clock_m[idx]
    p.weight = np.full(n, 1.0 / n)
