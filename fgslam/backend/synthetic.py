"""Synthetic arrival-time datasets with known geometry, for tests and benchmarks (no audio).

A microphone walks a smooth closed path (:mod:`fgslam.sim.motion`) in a room
with speakers; every ``period_s`` all speakers emit together on an emitter clock
with an offset and a drift (``clock = "stable"``) or an independent random
offset per round (``"unknown"``). Each arrival time solves
``t = emit_k + latency_j + |x(t) - s_j| / c`` for the moving microphone, then
gets Gaussian timing noise, optional late echo outliers and dropouts.
Odometry is dead reckoning in its own frame (starts at the origin with yaw 0,
so the odometry frame is rotated and translated against the map frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgslam.sim import motion
from fgslam.tools.dataset import (Arrivals, Dataset, Emission, GroundTruth, OdometryNoise, Speaker,
                                  StartPrior, Track)


@dataclass
class SyntheticConfig:
    """Geometry, clock and noise of one synthetic arrivals dataset (SI units)."""

    seed: int = 0
    dimension: int = 2
    room_m: tuple[float, float, float] = (8.0, 6.0, 3.0)
    n_speakers: int = 4
    known_speakers: int = 1
    speaker_margin_m: float = 0.3
    path_margin_m: float = 1.0
    height_m: float = 1.2
    duration_s: float = 60.0
    period_s: float = 0.1
    first_s: float = 0.1
    speed_mps: float = 0.5
    c_mps: float = 343.0
    clock: str = "stable"
    clock_offset_s: float = 0.011
    clock_drift_ppm: float = 20.0
    latency_ms: float = 0.0
    arrival_sigma_s: float = 10e-6
    outlier_rate: float = 0.0
    outlier_max_s: float = 0.004
    drop_rate: float = 0.0
    odometry: bool = True
    odometry_rate_hz: float = 50.0
    odo_scale_error: float = 0.02
    odo_heading_rw_rad_per_sqrt_m: float = 0.01
    odo_heading_bias_rad_per_m: float = 0.005
    start_prior_sigma_m: float = 0.05
    truth_rate_hz: float = 100.0
    speaker_positions: list[list[float]] = field(default_factory=list)


def _place_speakers(rng: np.random.Generator, cfg: SyntheticConfig) -> np.ndarray:
    """Random speaker positions near the walls, at least 1.5 m apart, (J, d)."""
    room = np.array(cfg.room_m[:cfg.dimension], dtype=float)
    m = cfg.speaker_margin_m
    out: list[np.ndarray] = []
    for _ in range(10000):
        p = rng.uniform(m, room - m)
        if cfg.dimension == 2:
            # push to a random wall so the speakers surround the path
            axis = rng.integers(2)
            p[axis] = m if rng.random() < 0.5 else room[axis] - m
        else:
            p[2] = rng.uniform(0.4, room[2] - 0.4)
            axis = rng.integers(2)
            p[axis] = m if rng.random() < 0.5 else room[axis] - m
        if all(np.linalg.norm(p - q) > 1.5 for q in out):
            out.append(p)
        if len(out) == cfg.n_speakers:
            return np.array(out)
    raise ValueError("cannot place the speakers; room too small")


def make_dataset(cfg: SyntheticConfig) -> tuple[Dataset, dict[str, np.ndarray]]:
    """A dataset with ``arrivals.csv``-style arrivals, odometry and ground truth (no audio).

    Returns
    -------
    ds : Dataset
        ``truth`` holds the trajectory (at ``truth_rate_hz``), speaker positions and
        true arrivals. It can be written with :func:`fgslam.tools.dataset.save_dataset`.
    hidden : dict
        Truth the format has no place for: ``clock_offset_s`` (R,) true emission
        offset per round, s; ``latency_s`` (J,) true output latency per speaker, s.
    """
    rng = np.random.default_rng(cfg.seed)
    d = cfg.dimension
    room = np.array(cfg.room_m, dtype=float)
    speakers = (np.array(cfg.speaker_positions, dtype=float)[:, :d] if cfg.speaker_positions
                else _place_speakers(rng, cfg))
    # path: a smooth loop inside the room, walked at constant speed
    lo = np.full(d, cfg.path_margin_m)
    hi = room[:d] - cfg.path_margin_m
    if d == 3:
        lo[2], hi[2] = 0.8, min(1.8, room[2] - 0.4)
    curve = motion.smooth_loop(rng, lo, hi)
    t_truth = np.arange(0.0, cfg.duration_s, 1.0 / cfg.truth_rate_hz)
    truth = motion.walk(curve, cfg.speed_mps, t_truth)

    def at(t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t, t_truth, truth[:, i]) for i in range(d)])

    # emission schedule on the recording clock
    n_rounds = int(np.floor((cfg.duration_s - cfg.first_s - 0.1) / cfg.period_s))
    nominal = cfg.first_s + cfg.period_s * np.arange(n_rounds)
    if cfg.clock == "stable":
        offset = cfg.clock_offset_s + cfg.clock_drift_ppm * 1e-6 * nominal
    else:
        offset = rng.uniform(-cfg.period_s / 4, cfg.period_s / 4, n_rounds)
    emit = nominal + offset
    latency = rng.uniform(0.0, cfg.latency_ms * 1e-3, len(speakers))
    # arrival of the direct path at the moving microphone (fixed point of t = emit + lat + |x(t)-s|/c)
    t_arr = np.repeat((emit)[:, None], len(speakers), axis=1) + latency[None, :]
    t0 = t_arr.copy()
    for _ in range(4):
        pos = at(t_arr.ravel()).reshape(n_rounds, len(speakers), d)
        t_arr = t0 + np.linalg.norm(pos - speakers[None], axis=2) / cfg.c_mps
    true_arr = t_arr.copy()
    meas = t_arr + rng.normal(0.0, cfg.arrival_sigma_s, t_arr.shape)
    outlier = rng.random(t_arr.shape) < cfg.outlier_rate
    meas[outlier] += rng.uniform(0.3e-3, cfg.outlier_max_s, int(outlier.sum()))
    keep = rng.random(t_arr.shape) >= cfg.drop_rate
    keep &= meas < cfg.duration_s
    rr, jj = np.nonzero(keep)
    arrivals = Arrivals(round=rr.astype(np.int64), speaker=jj.astype(np.int64), t_s=meas[rr, jj])
    rr_t, jj_t = np.nonzero(np.ones_like(keep))
    true_arrivals = Arrivals(round=rr_t.astype(np.int64), speaker=jj_t.astype(np.int64),
                             t_s=true_arr[rr_t, jj_t])

    ids = [f"S{j}" for j in range(len(speakers))]
    spk = [Speaker(id=ids[j], position=speakers[j].copy() if j < cfg.known_speakers else None)
           for j in range(len(speakers))]
    ds = Dataset(name=f"synthetic-{d}d-seed{cfg.seed}", dimension=d, speakers=spk,
                 speed_of_sound_mps=cfg.c_mps,
                 emission=Emission(period_s=cfg.period_s, first_s=cfg.first_s, clock=cfg.clock),
                 arrivals=arrivals,
                 truth=GroundTruth(trajectory=Track(t_s=t_truth, position_m=truth),
                                   speakers={ids[j]: speakers[j].copy() for j in range(len(speakers))},
                                   arrivals=true_arrivals))
    if cfg.start_prior_sigma_m > 0:
        ds.start = StartPrior(position=truth[0] + rng.normal(0, cfg.start_prior_sigma_m / 3, d),
                              sigma_m=cfg.start_prior_sigma_m)
    if cfg.odometry:
        t_odo = np.arange(0.0, cfg.duration_s, 1.0 / cfg.odometry_rate_hz)
        odo_m, yaw = motion.odometry(rng, at(t_odo), cfg.odo_scale_error, cfg.odo_heading_rw_rad_per_sqrt_m,
                                     cfg.odo_heading_bias_rad_per_m)
        ds.odometry = Track(t_s=t_odo, position_m=odo_m, yaw_rad=yaw)
        ds.odometry_noise = OdometryNoise(sigma_per_m=max(cfg.odo_scale_error * 1.5, 0.005),
                                          sigma_yaw_per_m=max(cfg.odo_heading_bias_rad_per_m * 2
                                                              + cfg.odo_heading_rw_rad_per_sqrt_m, 0.002))
    return ds, {"clock_offset_s": offset, "latency_s": latency}
