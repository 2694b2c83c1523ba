"""Microphone path and odometry: pure maths, no acoustics.

The path is a smooth closed curve (a random sum of low harmonics) scaled into the
room and walked at constant speed. Odometry integrates the path's body-frame
increments with a distance scale error, a heading drift and a heading random
walk, starting at the origin of its own frame: it is what wheel encoders or
visual odometry would report.
"""

from __future__ import annotations

import numpy as np


def smooth_loop(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, n: int = 4096,
                harmonics: int = 3) -> np.ndarray:
    """A random smooth closed curve filling the box [lo, hi], sampled at ``n`` points, (n, len(lo))."""
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.zeros((n, len(lo)))
    for axis in range(len(lo)):
        for h in range(1, harmonics + 1):
            amp = rng.normal() / h ** 1.5
            pts[:, axis] += amp * np.sin(h * u + rng.uniform(0, 2 * np.pi)) * (1 if axis < 2 or h > 1 else 0.5)
        span = pts[:, axis].max() - pts[:, axis].min()
        pts[:, axis] = lo[axis] + (pts[:, axis] - pts[:, axis].min()) / max(span, 1e-9) * (hi[axis] - lo[axis])
    return pts


def walk(curve: np.ndarray, speed_mps: float, t_s: np.ndarray) -> np.ndarray:
    """Positions at times ``t_s`` when walking the closed ``curve`` at constant speed, (len(t_s), d)."""
    closed = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    dist = np.mod(speed_mps * t_s, s[-1])
    return np.column_stack([np.interp(dist, s, closed[:, i]) for i in range(curve.shape[1])])


def heading(position_m: np.ndarray) -> np.ndarray:
    """Direction of travel (yaw, rad) of a densely sampled path, (N,)."""
    d = np.gradient(position_m[:, :2], axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def odometry(rng: np.random.Generator, position_m: np.ndarray, scale_error: float,
             heading_rw_rad_per_sqrt_m: float, heading_bias_rad_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Dead-reckoned positions and yaw in the odometry frame (starts at 0 with yaw 0).

    Parameters
    ----------
    position_m : ndarray, (N, d)
        True path sampled at the odometry rate, m.
    scale_error : float
        Fractional distance error (0.02 = distances 2 % long).
    heading_rw_rad_per_sqrt_m, heading_bias_rad_per_m : float
        Heading random walk (rad / sqrt(m)) and constant heading drift (rad / m).

    Returns
    -------
    odo_m : ndarray, (N, d)
    yaw_rad : ndarray, (N,)
    """
    yaw = heading(position_m)
    step = np.diff(position_m, axis=0)
    dist_xy = np.linalg.norm(step[:, :2], axis=1)
    dyaw = np.diff(yaw)
    noise = rng.normal(size=len(dist_xy)) * heading_rw_rad_per_sqrt_m * np.sqrt(dist_xy)
    dyaw_odo = dyaw + noise + heading_bias_rad_per_m * dist_xy
    yaw_odo = np.concatenate([[0.0], np.cumsum(dyaw_odo)])
    mid = yaw_odo[:-1] + 0.5 * dyaw_odo
    out = np.zeros_like(position_m)
    fwd = dist_xy * (1 + scale_error)
    out[1:, 0] = np.cumsum(fwd * np.cos(mid))
    out[1:, 1] = np.cumsum(fwd * np.sin(mid))
    if position_m.shape[1] == 3:
        out[1:, 2] = np.cumsum(step[:, 2] * (1 + scale_error))
    return out, yaw_odo
