"""The grid-map / particle-filter backend: mapping with known poses, PF localization, and their SLAM loops.

Paths (see ``docs/pf.md``):

* poses given (e.g. the factor graph's smoothed trajectory): grid maps from
  those poses, then a PF initialised from them, localizing against the maps
  and reporting how far it strays from the poses;
* no poses: alternate PF localization (first pass against the known speakers
  only) and grid mapping from the PF trajectory, ``slam_iterations`` times.

Truth is never read here; the benchmark and tests build truth-pose maps
themselves through :func:`build_maps`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from fgslam.core.metrics import interpolate_track, rigid_align
from fgslam.config import check_ranges
from fgslam.errors import ConfigError, DatasetError, SolverError
from fgslam.estimate import Estimate
from fgslam.pf import particles as pf
from fgslam.pf.gridmap import Grid, SpeakerMap, grid_around, speaker_map
from fgslam.pf.rounds import (Rounds, clock_offsets, positions_at_arrivals, round_offsets,
                              rounds_from_arrivals)
from fgslam.tools.dataset import Dataset

log = logging.getLogger(__name__)


@dataclass
class PfConfig:
    """Section ``[pf]``: grid maps and particle filter. Lengths in m, angles in rad."""

    cell_m: float = 0.05                 # 2D map cell edge
    voxel_m: float = 0.10                # 3D map voxel edge
    margin_m: float = 3.0                # grid = bounding box of poses and known speakers, grown by this
    margin_z_m: float = 1.5              # ... and by this in z (3D)
    bounds_m: list[float] | None = None  # explicit grid box [xmin, xmax, ymin, ymax(, zmin, zmax)] instead
    range_sigma_m: float = 0.02          # range noise of one arrival (ring blur)
    z_max: float = 3.0                   # residuals beyond z_max sigma count as outliers
    particles: int = 2000
    seed: int = 0
    init_sigma_m: float = 0.10           # initial particle spread around the start (or first pose)
    heading_rad: float = 0.0             # odometry-frame heading in the map frame, prior mean (no poses)
    heading_sigma_rad: float = 3.1416    # its spread (>= pi: unknown); with poses it is aligned from them
    odometry_sigma_per_m: float | None = None      # default: the dataset's [odometry], else 0.05
    odometry_sigma_yaw_per_m: float | None = None  # default: the dataset's [odometry], else 0.02
    motion_floor_m: float = 0.01         # extra position noise per round
    heading_walk_rad: float = 0.002      # extra heading noise per round
    random_walk_mps: float = 0.5         # motion noise per second without odometry
    resample_ess: float = 0.5            # resample when ESS < this fraction of the particles
    jitter: float = 0.5                  # regularization kernel, times Silverman's bandwidth
    map_min_ratio: float = 1e-3          # map points kept down to this likelihood ratio to the peak
    map_max_points: int = 256            # at most this many map points per speaker
    poses: Literal["auto", "none", "batch", "isam2"] = "auto"  # trajectory the maps are built from when
                                         # run_pf gets none: the factor graph's (batch, isam2), or none
                                         # (alternate PF and mapping); auto: none when the known speakers
                                         # alone localize (>= dimension + 1 of them), else isam2
    slam_iterations: int = 3             # map / localize alternations without poses
    clock: Literal["auto", "round"] = "auto"  # auto: track offset + drift when the dataset's clock is
                                              # "stable"; round: every round's offset independent
    clock_walk_m: float = 0.001          # random walk of the round offset, m per sqrt(s)
    clock_drift_walk_mps: float = 1e-5   # random walk of its drift, m/s per sqrt(s)
    clock_drift_sigma_mps: float = 0.05  # prior on the drift (0.05 m/s = 150 ppm)
    clock_jitter_m: float = 0.003        # white round-to-round offset noise about the model, m
    clock_window_rounds: int = 51        # mapping: running-median window of the offset about its trend

    def __post_init__(self) -> None:
        check_ranges("pf", self, positive=("cell_m", "voxel_m", "range_sigma_m", "z_max", "init_sigma_m", "jitter"),
                     non_negative=("margin_m", "margin_z_m", "heading_sigma_rad", "motion_floor_m", "heading_walk_rad",
                                   "random_walk_mps", "map_min_ratio", "clock_walk_m", "clock_drift_walk_mps",
                                   "clock_drift_sigma_mps", "clock_jitter_m", "odometry_sigma_per_m",
                                   "odometry_sigma_yaw_per_m"))
        for name, low in (("seed", 0), ("map_max_points", 1), ("clock_window_rounds", 1)):
            if getattr(self, name) < low:
                raise ConfigError(f"[pf] {name} = {getattr(self, name)!r}, expected an integer >= {low}")
        if self.particles < 10:
            raise ConfigError(f"[pf] particles = {self.particles}, expected at least 10")
        if not 0 < self.resample_ess <= 1:
            raise ConfigError(f"[pf] resample_ess = {self.resample_ess}, expected a fraction in (0, 1]")
        if self.slam_iterations < 1:
            raise ConfigError(f"[pf] slam_iterations = {self.slam_iterations}, expected at least 1")


@dataclass
class Problem:
    """A dataset reduced to what the PF reads: rounds, known speakers, odometry at the rounds."""

    rounds: Rounds
    ids: list[str]
    known_m: np.ndarray              # (S, d), NaN rows for unknown speakers
    odom_m: np.ndarray | None        # (K, d) odometry position at round times
    arrival_offset_m: np.ndarray     # (K, S, d) odometry displacement from round time to each arrival
    odom_yaw_rad: np.ndarray | None  # (K,) odometry heading at round times
    period_s: float = 0.0            # emission period
    clock_stable: bool = False       # the dataset's emitters share a slowly drifting clock

    @property
    def dimension(self) -> int:
        return self.known_m.shape[1]

    @property
    def unknown(self) -> list[int]:
        return [j for j in range(len(self.ids)) if not np.isfinite(self.known_m[j, 0])]


#: heading spread of the odometry frame when aligned from given poses, rad
POSE_HEADING_SIGMA_RAD = 0.05

#: config sections of the pf backend: name -> dataclass
SECTIONS = {"pf": PfConfig}


def problem_from_dataset(ds: Dataset) -> Problem:
    """Rounds, known speakers and odometry of ``ds``; refuses datasets the PF cannot use."""
    if ds.arrivals is None or len(ds.arrivals) == 0:
        raise DatasetError(f"{ds.name}: no arrivals.csv, the pf backend needs arrival times "
                           "(run 'fgslam detect' on the audio first)")
    d = ds.dimension
    known = np.full((len(ds.speakers), d), np.nan)
    for j, s in enumerate(ds.speakers):
        if s.position is not None:
            known[j] = s.position
    if not np.isfinite(known[:, 0]).any():
        raise SolverError(f"{ds.name}: no speaker has a known position; the pf backend needs at least one "
                          "(key 'speakers[i].position' in dataset.toml) to turn pseudo-ranges into ranges")
    latency = np.array([s.latency_s or 0.0 for s in ds.speakers])
    em = ds.emission
    rounds = rounds_from_arrivals(ds.arrivals.round, ds.arrivals.speaker, ds.arrivals.t_s, len(ds.speakers),
                                  em.period_s, ds.speed_of_sound_mps, em.first_s or 0.0, latency)
    k, s = rounds.arrival_t_s.shape
    offsets = np.zeros((k, s, d))
    odom = yaw = None
    if ds.odometry is not None and len(ds.odometry) >= 2:
        o = ds.odometry
        odom = interpolate_track(rounds.t_s, o.t_s, o.position_m)
        at_arrival = positions_at_arrivals(rounds, o.t_s, o.position_m)
        offsets = np.nan_to_num(at_arrival - odom[:, None, :])
        if o.yaw_rad is not None:
            yaw = np.interp(rounds.t_s, o.t_s, np.unwrap(o.yaw_rad))
    return Problem(rounds=rounds, ids=ds.speaker_ids, known_m=known, odom_m=odom,
                   arrival_offset_m=offsets, odom_yaw_rad=yaw, period_s=em.period_s,
                   clock_stable=em.clock == "stable")


def make_grid(problem: Problem, cfg: PfConfig, poses_m: np.ndarray) -> Grid:
    """The map grid: ``cfg.bounds_m`` if given, else poses and known speakers grown by ``cfg.margin_m``."""
    d = problem.dimension
    cell = cfg.cell_m if d == 2 else cfg.voxel_m
    if cfg.bounds_m is not None:
        b = np.asarray(cfg.bounds_m, dtype=float)
        if b.shape != (2 * d,) or np.any(b[1::2] <= b[0::2]):
            raise SolverError(f"[pf] bounds_m = {cfg.bounds_m}, expected {2 * d} numbers "
                              "[min, max] per axis with min < max")
        return grid_around(np.stack([b[0::2], b[1::2]]), 0.0, cell)
    known = problem.known_m[np.isfinite(problem.known_m[:, 0])]
    margin = np.array([cfg.margin_m, cfg.margin_m, cfg.margin_z_m][:d])
    return grid_around(np.vstack([poses_m, known]), margin, cell)


def build_maps(problem: Problem, t_s: np.ndarray, position_m: np.ndarray, cfg: PfConfig,
               grid: Grid | None = None) -> dict[int, SpeakerMap]:
    """Grid maps of every unknown speaker from a receiver trajectory.

    Parameters
    ----------
    t_s : ndarray, (N,)
        Trajectory times, s (recording clock).
    position_m : ndarray, (N, d)
        Receiver positions in the map frame, m (truth, a factor-graph or a PF trajectory).

    Returns
    -------
    dict of speaker index to SpeakerMap
        Speakers without any ring are left out.
    """
    grid = grid or make_grid(problem, cfg, position_m)
    pos = positions_at_arrivals(problem.rounds, t_s, position_m)
    offset = round_offsets(problem.rounds.pseudo_range_m, pos, problem.known_m)
    if problem.clock_stable and cfg.clock == "auto":
        # a stable clock: the offset from its robust trend, so a known speaker's echo spoils no round
        offset = clock_offsets(problem.rounds, offset, problem.period_s, cfg.clock_window_rounds)
    ranges = problem.rounds.pseudo_range_m - offset[:, None]
    maps: dict[int, SpeakerMap] = {}
    for j in problem.unknown:
        ok = np.isfinite(ranges[:, j])
        if not ok.any():
            log.warning("speaker %s: no round with both its arrival and a known speaker's, not mapped",
                        problem.ids[j])
            continue
        maps[j] = speaker_map(grid, pos[ok, j], ranges[ok, j], cfg.range_sigma_m, cfg.z_max,
                              cfg.map_min_ratio, cfg.map_max_points)
        if maps[j].on_border:
            log.warning("speaker %s: map peak on the grid border, the speaker may lie outside the grid "
                        "(raise [pf] margin_m or set bounds_m)", problem.ids[j])
    return maps


def initial_particles(problem: Problem, cfg: PfConfig, rng: np.random.Generator,
                      start_m: np.ndarray | None, start_sigma_m: float, heading_rad: float,
                      heading_sigma_rad: float, grid: Grid) -> pf.Particles:
    """Particles around ``start_m`` (uniform over ``grid`` when None), heading offset ~ N(heading, sigma)."""
    n, d = cfg.particles, problem.dimension
    if start_m is None:
        lo, hi = grid.extent_m()
        pos = lo + (hi - lo) * rng.random((n, d))
    else:
        pos = start_m + max(start_sigma_m, 1e-3) * rng.standard_normal((n, d))
    if heading_sigma_rad >= math.pi:
        phi = rng.uniform(-math.pi, math.pi, n)
    else:
        phi = heading_rad + heading_sigma_rad * rng.standard_normal(n)
    p = pf.Particles(position_m=pos, phi_rad=phi, weight=np.full(n, 1.0 / n))
    if problem.clock_stable and cfg.clock == "auto":
        # offset unknown (the first round sets it), drift within its prior
        p.clock_m = np.zeros((n, 2))
        p.clock_cov = np.diag([1e6, cfg.clock_drift_sigma_mps ** 2])
    return p


def localize(problem: Problem, maps: dict[int, SpeakerMap], particles: pf.Particles, cfg: PfConfig,
             rng: np.random.Generator, odometry_sigma: tuple[float, float],
             progress: bool = True) -> dict[str, np.ndarray]:
    """Run the particle filter over all rounds.

    Returns
    -------
    dict with ``position_m`` (K, d), ``phi_rad`` (K,), ``spread_m`` (K,), ``ess`` (K,), ``clock_m`` (K, 2)
        Weighted-mean estimate, heading offset, particle spread, effective
        sample size and clock (offset m, drift m/s; NaN without the clock
        model) after each round's update.
    """
    rounds = problem.rounds
    k_total, d = len(rounds), problem.dimension
    supports = [(maps[j].support_m, maps[j].support_weight) if j in maps else None
                for j in range(len(problem.ids))]
    sigma_per_m, sigma_yaw_per_m = odometry_sigma
    out = {"position_m": np.zeros((k_total, d)), "phi_rad": np.zeros(k_total),
           "spread_m": np.zeros(k_total), "ess": np.zeros(k_total), "clock_m": np.full((k_total, 2), np.nan)}
    clock_walk = (cfg.clock_walk_m, cfg.clock_drift_walk_mps)
    for k in tqdm(range(k_total), desc="pf", unit="round", disable=not progress, leave=False):
        # 1. motion: the odometry increment since the last round, rotated into the map frame, plus noise
        #    (and the clock model's prediction over the emission interval)
        if k > 0:
            dt_emit = float(rounds.round[k] - rounds.round[k - 1]) * problem.period_s
            if problem.odom_m is not None:
                delta = problem.odom_m[k] - problem.odom_m[k - 1]
                step = float(np.linalg.norm(delta))
                sigma = sigma_per_m * step + cfg.motion_floor_m
                sigma_phi = sigma_yaw_per_m * step + cfg.heading_walk_rad
            else:
                delta = np.zeros(d)
                sigma = cfg.random_walk_mps * float(rounds.t_s[k] - rounds.t_s[k - 1]) + cfg.motion_floor_m
                sigma_phi = 0.0
            pf.move(particles, delta, sigma, sigma_phi, rng, dt_emit, clock_walk)
        # 2. weights: each particle's predicted rings correlated with the maps
        ll = pf.log_likelihood(particles, rounds.pseudo_range_m[k], problem.arrival_offset_m[k],
                               problem.known_m, supports, cfg.range_sigma_m, cfg.z_max, cfg.clock_jitter_m)
        pf.reweight(particles, ll)
        # 3. estimate, then resample (with regularization) when the weights degenerate
        out["position_m"][k], out["phi_rad"][k] = particles.mean()
        out["spread_m"][k] = particles.spread_m()
        out["ess"][k] = pf.effective_sample_size(particles.weight)
        if particles.clock_m is not None:
            out["clock_m"][k] = particles.weight @ particles.clock_m
        if out["ess"][k] < cfg.resample_ess * len(particles):
            pf.resample_regularized(particles, rng, cfg.jitter)
    return out


def odometry_sigmas(ds: Dataset, cfg: PfConfig) -> tuple[float, float]:
    """Odometry noise per metre (position, heading): config, else the dataset's, else defaults."""
    noise = ds.odometry_noise
    per_m = cfg.odometry_sigma_per_m
    if per_m is None:
        per_m = noise.sigma_per_m if noise is not None and noise.sigma_per_m is not None else 0.05
    yaw = cfg.odometry_sigma_yaw_per_m
    if yaw is None:
        yaw = noise.sigma_yaw_per_m if noise is not None and noise.sigma_yaw_per_m is not None else 0.02
    # the filter needs some slack over the true noise: it also absorbs interpolation and map errors
    return 2.0 * per_m, 2.0 * yaw


def heading_from_poses(problem: Problem, t_s: np.ndarray, position_m: np.ndarray) -> float:
    """Heading of the odometry frame in the map frame, by rigid alignment of odometry to the poses."""
    if problem.odom_m is None:
        return 0.0
    pose = interpolate_track(problem.rounds.t_s, t_s, position_m)
    rot, _ = rigid_align(problem.odom_m[:, :2], pose[:, :2])
    return math.atan2(rot[1, 0], rot[0, 0])


def factor_graph_poses(ds: Dataset, which: str, graph_sections: dict | None, progress: bool) -> Estimate:
    """The factor graph's trajectory (``which`` = "batch" or "isam2") with its config sections."""
    from fgslam.backend import solve

    sections = dict(graph_sections or {})
    if which == "isam2" and not progress:
        sections["isam2"] = replace(sections.get("isam2") or solve.Isam2Config(), progress=False)
    return (solve.solve_batch if which == "batch" else solve.solve_isam2)(ds, sections)


def pose_source(problem: Problem, cfg: PfConfig) -> str:
    """Resolve ``cfg.poses``: "auto" is "none" when the known speakers alone fix the receiver, else "isam2"."""
    if cfg.poses != "auto":
        return cfg.poses
    if not problem.unknown:
        return "none"
    n_known = int(np.isfinite(problem.known_m[:, 0]).sum())
    return "none" if n_known >= problem.dimension + 1 else "isam2"


def run_pf(ds: Dataset, cfg: PfConfig | None = None, poses: Estimate | None = None,
           out_dir: Path | None = None, progress: bool = True, graph_sections: dict | None = None) -> Estimate:
    """The pf backend: grid maps and particle-filter trajectory of ``ds``.

    Parameters
    ----------
    ds : Dataset
        Needs arrivals, at least one speaker with a known position; odometry is used when present.
    cfg : PfConfig, optional
    poses : Estimate, optional
        A trajectory in the map frame (e.g. the factor graph's): maps are built
        from it and the PF starts from it. Without it, ``cfg.poses`` says where
        to get one (the factor graph) or that PF and mapping alternate.
    out_dir : Path, optional
        Where to write ``maps/<speaker>.npy`` and ``maps/<speaker>.png``.
    progress : bool
        Progress bars.
    graph_sections : dict, optional
        Config sections of the factor graph (``graph``, ``init``, ``isam2``),
        used when ``cfg.poses`` asks for its trajectory.

    Returns
    -------
    Estimate
        One pose per round (at the round's mean arrival time), the refined map
        peaks (known speakers as given), and in ``info`` the centroid-99
        estimates, timings and particle statistics.
    """
    cfg = cfg or PfConfig()
    rng = np.random.default_rng(cfg.seed)
    problem = problem_from_dataset(ds)
    info: dict = {"backend": "pf", "particles": cfg.particles, "rounds": len(problem.rounds),
                  "clock_model": bool(problem.clock_stable and cfg.clock == "auto")}
    # 1. a trajectory to map from: the one given, the factor graph's, or none
    if poses is None and (source := pose_source(problem, cfg)) != "none":
        t0 = time.perf_counter()
        poses = factor_graph_poses(ds, source, graph_sections, progress)
        info["poses_source"], info["poses_s"] = source, time.perf_counter() - t0
    # 2. grid maps and the particle filter against them
    if poses is not None:
        maps, track = _from_poses(problem, cfg, rng, odometry_sigmas(ds, cfg), poses, info, progress)
    else:
        maps, track = _alternating(ds, problem, cfg, rng, odometry_sigmas(ds, cfg), info, progress)
    # 3. the estimate: PF trajectory, refined map peaks, statistics for the report
    info["rounds_per_s"] = len(problem.rounds) / max(info["filter_s"], 1e-9)
    info["mean_spread_m"] = float(np.mean(track["spread_m"]))
    info["mean_ess"] = float(np.mean(track["ess"]))
    if info["clock_model"]:
        # the drift of the emitter clock against the recording clock, as the filter ends
        info["clock_drift_ppm"] = float(track["clock_m"][-1, 1] / ds.speed_of_sound_mps * 1e6)
    info["centroid99"] = {problem.ids[j]: m.centroid_m.tolist() for j, m in maps.items()}
    speakers = {sid: problem.known_m[j].copy() for j, sid in enumerate(problem.ids) if j not in problem.unknown}
    speakers.update({problem.ids[j]: m.peak_m for j, m in maps.items()})
    yaw = None
    if problem.odom_yaw_rad is not None:
        yaw = np.angle(np.exp(1j * (problem.odom_yaw_rad + track["phi_rad"])))
    est = Estimate(t_s=problem.rounds.t_s.copy(), position_m=track["position_m"], yaw_rad=yaw,
                   speakers=speakers, speaker_sigma_m={problem.ids[j]: m.peak_sigma_m for j, m in maps.items()},
                   info=info)
    # 4. maps as .npy and PNG heat maps
    if out_dir is not None:
        from fgslam.pf.plots import save_maps

        save_maps(Path(out_dir), {problem.ids[j]: m for j, m in maps.items()}, ds.truth.speakers,
                  est.position_m)
    return est


def _from_poses(problem: Problem, cfg: PfConfig, rng: np.random.Generator, odo_sigma: tuple[float, float],
                poses: Estimate, info: dict, progress: bool) -> tuple[dict[int, SpeakerMap], dict]:
    """Paths (a) and (b): maps from ``poses``, then the PF started from and compared with them."""
    t0 = time.perf_counter()
    maps = build_maps(problem, poses.t_s, poses.position_m, cfg)
    grid = next(iter(maps.values())).grid if maps else make_grid(problem, cfg, poses.position_m)
    t1 = time.perf_counter()
    start = interpolate_track(problem.rounds.t_s[:1], poses.t_s, poses.position_m)[0]
    heading = heading_from_poses(problem, poses.t_s, poses.position_m)
    init = initial_particles(problem, cfg, rng, start, cfg.init_sigma_m, heading, POSE_HEADING_SIGMA_RAD, grid)
    track = localize(problem, maps, init, cfg, rng, odo_sigma, progress)
    ref = interpolate_track(problem.rounds.t_s, poses.t_s, poses.position_m)
    info["pf_minus_poses_rmse_m"] = float(np.sqrt(np.mean(np.sum((track["position_m"] - ref) ** 2, axis=1))))
    info["mode"] = "maps-from-poses"
    info["map_s"], info["filter_s"] = t1 - t0, time.perf_counter() - t1
    return maps, track


def _alternating(ds: Dataset, problem: Problem, cfg: PfConfig, rng: np.random.Generator,
                 odo_sigma: tuple[float, float], info: dict, progress: bool) -> tuple[dict[int, SpeakerMap], dict]:
    """Path (c): localize against what is known, map from that trajectory, localize again, repeat."""
    grid = _slam_grid(ds, problem, cfg)
    start = None if ds.start is None else ds.start.position
    start_sigma = cfg.init_sigma_m if ds.start is None else max(ds.start.sigma_m, 1e-3)
    maps: dict[int, SpeakerMap] = {}
    info["mode"] = "alternating"
    info["map_s"] = info["filter_s"] = 0.0
    # every pass but the last is followed by mapping; the last localizes against the final maps
    passes = cfg.slam_iterations + 1 if problem.unknown else 1
    for it in range(passes):
        t0 = time.perf_counter()
        init = initial_particles(problem, cfg, rng, start, start_sigma, cfg.heading_rad, cfg.heading_sigma_rad, grid)
        track = localize(problem, maps, init, cfg, rng, odo_sigma, progress)
        t1 = time.perf_counter()
        info["filter_s"] += t1 - t0
        if it < passes - 1:
            maps = build_maps(problem, problem.rounds.t_s, track["position_m"], cfg, grid)
            info["map_s"] += time.perf_counter() - t1
        log.info("pf pass %d/%d: mean particle spread %.3f m", it + 1, passes, float(np.mean(track["spread_m"])))
    return maps, track


def _slam_grid(ds: Dataset, problem: Problem, cfg: PfConfig) -> Grid:
    """The grid without a trajectory: known speakers, start and the odometry's extent around the start."""
    known = problem.known_m[np.isfinite(problem.known_m[:, 0])]
    pts = [known]
    if problem.odom_m is not None:
        centre = ds.start.position if ds.start is not None else known.mean(axis=0)
        reach = float(np.max(np.linalg.norm(problem.odom_m - problem.odom_m[0], axis=1)))
        pts.append(centre + np.array([[-reach] * problem.dimension, [reach] * problem.dimension]))
    elif ds.start is not None:
        pts.append(ds.start.position[None, :])
    return make_grid(problem, cfg, np.vstack(pts))
