"""Localization (and mapping) from pairwise range differences ``tdoa.csv``, for data without emission rounds.

The receiver track is a constant-velocity (white-noise-on-acceleration) state,
position ``X(k)`` and velocity ``V(k)``, at knots every ``1 / knot_rate_hz``;
``gtsam.WnoaMotionFactor`` is the motion prior between knots. Every measurement
``m = |p(t) - s_b| - |p(t) - s_a|`` at its own time t is predicted from the WNOA
interpolation of the two knots around t; the measurements of one knot interval
form one stacked factor (:mod:`fgslam.backend.tdoa_factor`), robust per
measurement. Optional constant biases ``B(i)`` (per pair or per speaker) and
unknown speakers ``L(j)`` are further variables; an optional downward range
(``height_file``, e.g. a laser altimeter) adds ``z(t) = range + c`` with one
offset variable ``H(0) = c``. Nothing but the measurements and the known
speaker positions enters: the start is found by a coarse search
(:mod:`fgslam.backend.tdoa_init`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, H, L, V, X

from fgslam.backend.graph import point_prior
from fgslam.backend.tdoa_factor import (IntervalMeasurements, box_factor, height_factor, hermite_coefficients,
                                       interval_factor)
from fgslam.backend.tdoa_init import (initial_speakers, initial_track, range_diff_residuals, refine_position,
                                     search_start)
from fgslam.config import check_ranges
from fgslam.errors import ConfigError, SolverError
from fgslam.estimate import Estimate
from fgslam.tools.csvtable import FLOAT, read_table
from fgslam.tools.dataset import Dataset

log = logging.getLogger(__name__)

#: name of the configuration section of :class:`PairwiseConfig`
SECTION = "pairwise"


@dataclass
class PairwiseConfig:
    """Section ``[pairwise]``: the range-difference (TDOA) solver."""

    knot_rate_hz: float = 4.0              # trajectory knots per second (more change nothing on UTIL)
    output_rate_hz: float = 10.0           # rate of the returned track (WNOA interpolation of the knots)
    accel_psd_m2ps3: float = 0.1           # WNOA power spectral density of acceleration, m^2/s^3
    vertical_psd_m2ps3: float = 0.002      # the same for the last axis in 3D (a vehicle flying level); < 0: as above
    sigma_m: float = 0.25                  # measurement sigma where tdoa.csv has no sigma_m, m
    loss: Literal["cauchy", "huber", "none"] = "cauchy"
    loss_scale: float = 1.5                # robust threshold, in sigmas
    bias: Literal["none", "pair", "speaker"] = "none"  # constant bias per speaker pair, or offset per speaker
    bias_sigma_m: float = 0.1              # zero-mean prior on each bias, m
    bias_no_shift: bool = True             # biases may not mimic a constant shift of the receiver (batch)
    max_median_residual_m: float = 0.5     # drop windows whose median |residual| exceeds this, m; 0: off
    inlier_window_s: float = 0.5           # window of that test, s
    adapt_sigma_rounds: int = 0            # inflate sigmas of pairs off in a window, then re-solve
    adapt_window_s: float = 1.0            # window of that re-weighting, s
    sigma_max_m: float = 1.0               # largest re-weighted sigma, m
    box_margin_m: float = 0.5              # receiver within the known speakers' box grown by this; < 0: off
    speaker_box_margin_m: float = -1.0     # unknown speakers within the known speakers' box grown by this; < 0: off
    gate_margin_m: float = 0.5             # drop |m| > |s_a - s_b| + margin (impossible for known speakers)
    start_window_s: float = 0.5            # window of one static start fix, s
    start_search_s: float = 6.0            # span searched for the start fix, s
    start_inlier_fraction: float = 0.8     # accept the first window explaining this fraction within 2 sigma
    start_grid_m: float = 0.5              # spacing of the start search grid, m
    init_window_s: float = 0.5             # measurements per knot for the initial track, s
    velocity_prior_sigma_mps: float = 1.0  # weak prior on the first velocity, m/s
    max_iterations: int = 50               # Levenberg-Marquardt iterations (batch)
    relative_error_tol: float = 1e-5       # Levenberg-Marquardt stopping tolerance
    isam2_relinearize_threshold: float = 0.01
    isam2_bootstrap_s: float = 3.0         # batch-solve this first span, then update iSAM2 knot by knot
    marginals: bool = True                 # marginal sigma of estimated speakers
    #: downward range file in the dataset folder (t_s, range_m; e.g. a laser altimeter); "auto": the one the
    #: dataset names in ``[source] tof_file`` (the UTIL importer's tof.csv), if any, in 3D; "": none
    height_file: str = "auto"
    height_sigma_m: float = 0.03           # sigma of one downward range sample, m
    height_offset_m: float = 0.0           # prior on c in z = range + c (floor + receiver above the sensor), m
    height_offset_sigma_m: float = 10.0    # its sigma (large: c estimated from the range differences), m

    def __post_init__(self) -> None:
        check_ranges("pairwise", self,
                     positive=("knot_rate_hz", "output_rate_hz", "accel_psd_m2ps3", "sigma_m", "loss_scale",
                               "bias_sigma_m", "inlier_window_s", "adapt_window_s", "sigma_max_m", "start_window_s",
                               "start_search_s", "start_grid_m", "init_window_s", "velocity_prior_sigma_mps",
                               "relative_error_tol", "isam2_relinearize_threshold", "height_sigma_m",
                               "height_offset_sigma_m"),
                     non_negative=("max_median_residual_m", "adapt_sigma_rounds", "isam2_bootstrap_s"))
        if not 0 < self.start_inlier_fraction <= 1:
            raise ConfigError(f"[pairwise] start_inlier_fraction = {self.start_inlier_fraction!r}, "
                              "expected a fraction in (0, 1]")
        if self.max_iterations < 1:
            raise ConfigError(f"[pairwise] max_iterations = {self.max_iterations!r}, expected at least 1")


# --------------------------------------------------------------------------- problem setup
@dataclass
class _Problem:
    """Measurements assigned to knot intervals, and what is known about the speakers."""

    knot_t_s: np.ndarray          # (K,)
    t_s: np.ndarray               # (n,) used measurements
    a: np.ndarray
    b: np.ndarray
    m: np.ndarray
    sigma_m: np.ndarray
    interval: np.ndarray          # (n,) knot interval of each measurement
    pair_id: np.ndarray           # (n,) index of the unordered speaker pair
    bias: np.ndarray              # (n, 2) bias variables B(i) in each measurement, -1: none
    bias_sign: np.ndarray         # (n, 2) their signs
    bias_names: list[str]         # name of each bias variable
    anchors_m: np.ndarray         # (S, d): known positions, initial values for unknown ones
    estimated: np.ndarray         # (S,) bool: speaker is a variable L(j)
    known: np.ndarray             # (S,) bool: position given
    box: tuple | None             # soft bounds (lo, hi, sigma) on knot positions
    n_gated: int
    bias_shift: np.ndarray | None = None  # (n_bias, d) shift directions of the biases, see _no_shift_factor
    height_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))     # (h,) downward range samples
    height_m: np.ndarray = field(default_factory=lambda: np.zeros(0))       # (h,) their ranges, m
    height_interval: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def keep(self, sel: np.ndarray) -> None:
        """Drop the measurements where ``sel`` (n,) is False."""
        for name in ("t_s", "a", "b", "m", "sigma_m", "interval", "pair_id", "bias", "bias_sign"):
            setattr(self, name, getattr(self, name)[sel])

    @property
    def dt_s(self) -> float:
        return float(self.knot_t_s[1] - self.knot_t_s[0])

    def intervals(self, lo: int, hi: int) -> list[IntervalMeasurements]:
        """Measurement blocks of the intervals lo..hi-1."""
        out = []
        starts = np.searchsorted(self.interval, np.arange(lo, hi + 1))
        for k in range(lo, hi):
            i0, i1 = starts[k - lo], starts[k - lo + 1]
            if i1 > i0:
                sl = slice(i0, i1)
                out.append(IntervalMeasurements(
                    k=k, coef=hermite_coefficients(self.t_s[sl] - self.knot_t_s[k], self.dt_s),
                    a=self.a[sl], b=self.b[sl], m=self.m[sl], inv_sigma=1.0 / self.sigma_m[sl],
                    bias=self.bias[sl], bias_sign=self.bias_sign[sl]))
        return out


def _problem(ds: Dataset, cfg: PairwiseConfig) -> _Problem:
    """Gate impossible measurements, place knots, index pairs; raise SolverError if not solvable."""
    if ds.tdoa is None or len(ds.tdoa) == 0:
        raise SolverError(f"dataset '{ds.name}' has no tdoa.csv, expected pairwise range differences")
    if min(cfg.knot_rate_hz, cfg.output_rate_hz, cfg.sigma_m, cfg.accel_psd_m2ps3) <= 0:
        raise SolverError("[pairwise] knot_rate_hz, output_rate_hz, sigma_m and accel_psd_m2ps3 must be positive")
    d = ds.dimension
    td = ds.tdoa
    n_spk = len(ds.speakers)
    known = np.array([s.position is not None for s in ds.speakers])
    estimated = np.array([s.position is None or s.position_sigma_m > 0 for s in ds.speakers])
    if known.sum() < d + 1:
        raise SolverError(f"{int(known.sum())} speakers with known position, expected at least {d + 1} "
                          f"to fix the {d}D map frame from range differences")
    anchors = np.zeros((n_spk, d))
    for i, s in enumerate(ds.speakers):
        if s.position is not None:
            anchors[i] = s.position
    sigma = td.sigma_m if td.sigma_m is not None else np.full(len(td), cfg.sigma_m)
    # gate: a range difference can never exceed the distance between two (known) speakers
    both = known[td.speaker_a] & known[td.speaker_b]
    baseline = np.linalg.norm(anchors[td.speaker_a] - anchors[td.speaker_b], axis=1)
    keep = ~both | (np.abs(td.range_diff_m) <= baseline + cfg.gate_margin_m)
    order = np.argsort(td.t_s[keep], kind="stable")
    t, a, b = td.t_s[keep][order], td.speaker_a[keep][order], td.speaker_b[keep][order]
    m, sigma = td.range_diff_m[keep][order], sigma[keep][order]
    # knots cover the measurement span
    dt = 1.0 / cfg.knot_rate_hz
    n_knots = max(2, int(np.ceil((t[-1] - t[0]) / dt)) + 1)
    knot_t = t[0] + dt * np.arange(n_knots)
    interval = np.clip(np.floor((t - t[0]) / dt).astype(np.int64), 0, n_knots - 2)
    # biases: one variable per unordered pair (sign by the measurement's order), or one offset per speaker
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    ids = ds.speaker_ids
    codes, pair_id = np.unique(lo * n_spk + hi, return_inverse=True)
    none = np.full(len(t), -1)
    if cfg.bias == "pair":
        bias = np.column_stack([pair_id, none])
        sign = np.column_stack([np.where(a == lo, 1.0, -1.0), np.zeros(len(t))])
        names = [f"{ids[c // n_spk]}-{ids[c % n_spk]}" for c in codes]
    elif cfg.bias == "speaker":
        bias, sign, names = np.column_stack([b, a]), np.column_stack([np.ones(len(t)), -np.ones(len(t))]), ids
    elif cfg.bias == "none":
        bias, sign, names = np.column_stack([none, none]), np.zeros((len(t), 2)), []
    else:
        raise SolverError(f"[pairwise] bias = '{cfg.bias}', expected 'none', 'pair' or 'speaker'")
    prob = _Problem(knot_t_s=knot_t, t_s=t, a=a, b=b, m=m, sigma_m=sigma, interval=interval,
                    pair_id=pair_id.astype(np.int64), bias=bias.astype(np.int64), bias_sign=sign, bias_names=names,
                    anchors_m=anchors, estimated=estimated, known=known, n_gated=int((~keep).sum()),
                    box=_box(anchors[known], cfg))
    height_file = _height_file(ds, cfg)
    if height_file:
        h_t, h_m = _read_heights(ds, height_file)
        inside = (h_t >= knot_t[0]) & (h_t <= knot_t[-1])
        prob.height_t_s, prob.height_m = h_t[inside], h_m[inside]
        prob.height_interval = np.clip(np.floor((prob.height_t_s - t[0]) / dt).astype(np.int64), 0, n_knots - 2)
    return prob


def _height_file(ds: Dataset, cfg: PairwiseConfig) -> str:
    """The downward range file to use: ``height_file``, or with "auto" the dataset's ``[source] tof_file`` (3D)."""
    if cfg.height_file != "auto":
        return cfg.height_file
    name = (ds.extra.get("source") or {}).get("tof_file", "")
    if name and ds.dimension == 3 and ds.root is not None and (ds.root / str(name)).is_file():
        log.info("heights from the dataset's downward range %s ([pairwise] height_file = \"auto\")", name)
        return str(name)
    return ""


def _read_heights(ds: Dataset, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Times (h,) s and ranges (h,) m of the downward range file ``name`` in the dataset folder."""
    if ds.dimension != 3:
        raise SolverError(f"[pairwise] height_file = '{name}' needs a 3D dataset, got {ds.dimension}D")
    path = None if ds.root is None else ds.root / name
    if path is None or not path.is_file():
        raise SolverError(f"[pairwise] height_file = '{name}': not found in the dataset folder "
                          f"{ds.root}, expected a CSV with columns t_s, range_m")
    table = read_table(path, name, {"t_s": FLOAT, "range_m": FLOAT}, ["t_s", "range_m"])
    if len(table.columns["t_s"]) == 0:
        raise SolverError(f"{name}: no rows, expected downward range samples t_s, range_m")
    order = np.argsort(table.columns["t_s"], kind="stable")
    return table.columns["t_s"][order], table.columns["range_m"][order]


def _box(known_m: np.ndarray, cfg: PairwiseConfig) -> tuple | None:
    """Soft bounds on the receiver: the known speakers' bounding box grown by ``box_margin_m``.

    The receiver moves among the speakers. Without the bound, spans of
    self-consistent junk (UTIL: the tag on the floor before take-off and after
    landing fits a point ~10 m above the room) drag the track out of the room,
    and the motion prior carries the error into the flight.
    """
    if cfg.box_margin_m < 0:
        return None
    return known_m.min(axis=0) - cfg.box_margin_m, known_m.max(axis=0) + cfg.box_margin_m, 0.01


# --------------------------------------------------------------------------- graph pieces
def _motion_factor(prob: _Problem, k: int, psd: np.ndarray) -> gtsam.NonlinearFactor:
    cls = gtsam.WnoaMotionFactorPoint3 if len(psd) == 3 else gtsam.WnoaMotionFactorPoint2
    t = prob.knot_t_s
    return cls(gtsam.StateData(X(k), V(k), float(t[k])), gtsam.StateData(X(k + 1), V(k + 1), float(t[k + 1])), psd)


def _span_graph(ds: Dataset, prob: _Problem, cfg: PairwiseConfig, lo: int, hi: int,
                with_unknown: bool) -> gtsam.NonlinearFactorGraph:
    """Motion and measurement factors of knots lo..hi (not the priors on first states, biases, speakers)."""
    graph = gtsam.NonlinearFactorGraph()
    psd = np.full(ds.dimension, cfg.accel_psd_m2ps3)
    if cfg.vertical_psd_m2ps3 > 0 and ds.dimension == 3:
        psd[-1] = cfg.vertical_psd_m2ps3
    for k in range(lo, hi):
        graph.add(_motion_factor(prob, k, psd))
    estimated = prob.estimated if with_unknown else np.zeros_like(prob.estimated)
    for block in prob.intervals(lo, hi):
        if not with_unknown:
            sel = prob.known[block.a] & prob.known[block.b]
            if not sel.any():
                continue
            block = IntervalMeasurements(block.k, block.coef[sel], block.a[sel], block.b[sel], block.m[sel],
                                         block.inv_sigma[sel], block.bias[sel], block.bias_sign[sel])
        graph.add(interval_factor(block, prob.anchors_m, estimated, cfg.loss, cfg.loss_scale, prob.box))
    # downward range samples: z(t) = range + c, robust per sample (the floor may have obstacles)
    starts = np.searchsorted(prob.height_interval, np.arange(lo, hi + 1))
    for k in range(lo, hi):
        sl = slice(starts[k - lo], starts[k - lo + 1])
        if sl.stop > sl.start:
            coef = hermite_coefficients(prob.height_t_s[sl] - prob.knot_t_s[k], prob.dt_s)
            graph.add(height_factor(k, coef, prob.height_m[sl], 1.0 / cfg.height_sigma_m, H(0), cfg.loss,
                                    cfg.loss_scale))
    return graph


def _global_priors(ds: Dataset, prob: _Problem, cfg: PairwiseConfig, pairs: np.ndarray,
                   speakers: np.ndarray, values: gtsam.Values | None) -> gtsam.NonlinearFactorGraph:
    """Priors of biases and of speakers with an uncertain known position; initial values into ``values``."""
    graph = gtsam.NonlinearFactorGraph()
    bias_noise = gtsam.noiseModel.Isotropic.Sigma(1, cfg.bias_sigma_m)
    for p in pairs:
        graph.add(gtsam.PriorFactorDouble(B(int(p)), 0.0, bias_noise))
        if values is not None:
            values.insert(B(int(p)), 0.0)
    for j in speakers:
        if values is not None:
            values.insert(L(int(j)), prob.anchors_m[j].copy())
        spk = ds.speakers[j]
        if spk.position is not None:
            graph.add(point_prior(L(int(j)), spk.position, spk.position_sigma_m))
        elif cfg.speaker_box_margin_m >= 0:
            # a speaker of the same installation: within the known speakers' box (free inside, stiff outside)
            known_m = prob.anchors_m[prob.known]
            graph.add(box_factor(L(int(j)), known_m.min(axis=0) - cfg.speaker_box_margin_m,
                                 known_m.max(axis=0) + cfg.speaker_box_margin_m, 0.01))
    return graph


def _first_state_priors(ds: Dataset, cfg: PairwiseConfig, prob: _Problem | None = None) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(point_prior(V(0), np.zeros(ds.dimension), cfg.velocity_prior_sigma_mps))
    if prob is not None and len(prob.height_m):
        graph.add(gtsam.PriorFactorDouble(H(0), cfg.height_offset_m,
                                          gtsam.noiseModel.Isotropic.Sigma(1, cfg.height_offset_sigma_m)))
    if ds.start is not None:
        graph.add(point_prior(X(0), ds.start.position, max(ds.start.sigma_m, 1e-3)))
    return graph


def _used(prob: _Problem, lo: int, hi: int, with_unknown: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pair-bias ids and estimated speakers used by the measurements of intervals lo..hi-1."""
    sel = (prob.interval >= lo) & (prob.interval < hi)
    if not with_unknown:
        sel &= prob.known[prob.a] & prob.known[prob.b]
    pairs = np.unique(prob.bias[sel][prob.bias[sel] >= 0])
    spk = np.unique(np.concatenate([prob.a[sel], prob.b[sel]])) if with_unknown else np.zeros(0, np.int64)
    return pairs, spk[prob.estimated[spk]]


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, cfg: PairwiseConfig) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt with isotropic damping, driven from Python.

    The same steps as :class:`gtsam.LevenbergMarquardtOptimizer`, but built from
    ``graph.linearize`` and ``GaussianFactorGraph.optimize``: with Python
    :class:`gtsam.CustomFactor` s in the graph, gtsam's optimiser spends ~3x
    longer per iteration (measured: 250 ms against 75 ms on a 45 s flight).
    """
    scalar = (ord("b"), ord("h"))
    dims = {int(k): 1 if gtsam.Symbol(k).chr() in scalar else len(values.atVector(k)) for k in values.keys()}
    err = graph.error(values)
    lam, its = 1e-4, 0
    try:
        for its in range(1, cfg.max_iterations + 1):
            lin = graph.linearize(values)
            while True:
                damped = lin.clone()
                root = np.sqrt(lam)
                for key, dim in dims.items():
                    damped.add(key, root * np.eye(dim), np.zeros(dim), gtsam.noiseModel.Unit.Create(dim))
                new_values = values.retract(damped.optimize())
                new_err = graph.error(new_values)
                if new_err <= err:
                    lam = max(lam / 10, 1e-9)
                    break
                lam *= 10
                if lam > 1e8:
                    return values, its
            improvement = (err - new_err) / max(err, 1e-300)
            values, err = new_values, new_err
            if improvement < cfg.relative_error_tol:
                break
    except RuntimeError as exc:
        raise SolverError(f"pairwise solver failed: {' '.join(str(exc).split())[:200]}") from None
    return values, its


# --------------------------------------------------------------------------- initial values
def _initial_values(ds: Dataset, prob: _Problem, cfg: PairwiseConfig, lo: int, hi: int,
                    start: tuple[int, np.ndarray, float]) -> gtsam.Values:
    """Knot states lo..hi from the known-speaker measurements, grown both ways from the start fix."""
    kk = prob.known[prob.a] & prob.known[prob.b]
    k0 = int(np.clip(start[0], lo, hi))
    args = (prob.t_s[kk], prob.anchors_m, prob.a[kk], prob.b[kk], prob.m[kk], start[1], cfg.sigma_m, cfg.loss,
            cfg.loss_scale, cfg.init_window_s)
    fwd, _ = initial_track(prob.knot_t_s[k0:hi + 1], *args)
    bwd, _ = initial_track(prob.knot_t_s[lo:k0 + 1][::-1], *args)
    pos = np.vstack([bwd[::-1][:-1], fwd])
    vel = np.gradient(pos, prob.knot_t_s[lo:hi + 1], axis=0)
    values = gtsam.Values()
    for i, k in enumerate(range(lo, hi + 1)):
        values.insert(X(k), pos[i])
        values.insert(V(k), vel[i])
    if len(prob.height_m):
        # the offset c of z = range + c: the median over the initial track (robust to its junk spans)
        sel = (prob.height_interval >= lo) & (prob.height_interval < max(hi, lo + 1))
        z = track_at(values, prob, prob.height_t_s[sel], ds.dimension)[:, -1] if sel.any() else np.zeros(1)
        values.insert(H(0), float(np.median(z - (prob.height_m[sel] if sel.any() else 0.0))))
    return values


def _start_position(ds: Dataset, prob: _Problem, cfg: PairwiseConfig) -> tuple[int, np.ndarray, float]:
    """Knot index and position to grow the initial track from, without truth.

    Windows of ``start_window_s`` (half-overlapping) over the first
    ``start_search_s`` are each fitted by a static coarse search; the window whose
    fit explains the largest fraction of its measurements wins (on the UTIL
    flights the first second, on the floor, is consistent with no position in
    the room).
    """
    if ds.start is not None:
        return 0, np.asarray(ds.start.position, dtype=np.float64), 1.0
    kk = prob.known[prob.a] & prob.known[prob.b]
    best = (-1.0, 0, None)
    t0 = prob.t_s[0]
    for w0 in np.arange(t0, max(t0 + cfg.start_search_s - cfg.start_window_s, t0) + 1e-9, cfg.start_window_s / 2):
        sel = kk & (prob.t_s >= w0) & (prob.t_s < w0 + cfg.start_window_s)
        if sel.sum() < 3 * (ds.dimension + 1):
            continue
        p, inliers = search_start(prob.anchors_m, prob.a[sel], prob.b[sel], prob.m[sel], cfg.sigma_m, cfg.loss,
                                  cfg.loss_scale, cfg.start_grid_m)
        if inliers > best[0] + 0.02:
            k = int(np.clip(round((w0 + cfg.start_window_s / 2 - t0) / prob.dt_s), 0, len(prob.knot_t_s) - 1))
            best = (inliers, k, p)
        if best[0] >= cfg.start_inlier_fraction:
            break
    if best[2] is None:
        raise SolverError(f"fewer than {3 * (ds.dimension + 1)} range differences between known speakers in "
                          f"any {cfg.start_window_s:g} s window of the first {cfg.start_search_s:g} s")
    return best[1], best[2], best[0]


def track_at(values: gtsam.Values, prob: _Problem, t_s: np.ndarray, d: int) -> np.ndarray:
    """Receiver positions (n, d) at times ``t_s`` by WNOA (Hermite) interpolation of the knot states."""
    k = np.clip(np.floor((t_s - prob.knot_t_s[0]) / prob.dt_s).astype(np.int64), 0, len(prob.knot_t_s) - 2)
    pos, vel = _knot_states(values, int(k.max()) + 2 if len(k) else 0, d)
    c = hermite_coefficients(t_s - prob.knot_t_s[k], prob.dt_s)
    return c[:, :1] * pos[k] + c[:, 1:2] * vel[k] + c[:, 2:3] * pos[k + 1] + c[:, 3:4] * vel[k + 1]


def _knot_states(values: gtsam.Values, n: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    get = values.atPoint3 if d == 3 else values.atPoint2
    return np.array([get(X(k)) for k in range(n)]), np.array([get(V(k)) for k in range(n)])


# --------------------------------------------------------------------------- solvers
def solve_pairwise(ds: Dataset, cfg: PairwiseConfig | None = None,
                   solver: Literal["batch", "isam2"] = "batch") -> Estimate:
    """Receiver track (and unknown speakers) from the dataset's pairwise range differences.

    Parameters
    ----------
    ds : Dataset
        With ``tdoa`` and at least ``dimension + 1`` speakers of known position;
        speakers without position (or with ``position_sigma_m > 0``) are estimated.
        Truth is never read.
    cfg : PairwiseConfig, optional
    solver : {"batch", "isam2"}
        Levenberg-Marquardt over the whole span, or iSAM2 updated knot by knot
        (after a batch bootstrap of ``isam2_bootstrap_s``).

    Returns
    -------
    Estimate
        The track at ``output_rate_hz``: times (N,) s and positions (N, d) m; all
        speakers (known ones as given); ``speaker_sigma_m`` (marginal, per axis) for
        estimated speakers, zeros for exact ones; ``info`` with ``solve_time_s``,
        iterations, start fix, biases, measurement counts (and for iSAM2 the online
        track ``online_t_s``, ``online_position_m``).

    Raises
    ------
    SolverError
        No tdoa data, too few known speakers, or the optimiser failed.
    """
    cfg = cfg or PairwiseConfig()
    t_start = time.perf_counter()
    # 1. measurements to knot intervals, impossible ones gated
    prob = _problem(ds, cfg)
    # 2. start position without truth: coarse search over the first seconds
    start = _start_position(ds, prob, cfg)
    log.info("%s: %d range differences (%d gated), %d knots, start fix %s m at %.2f s (%.0f%% inliers)",
             ds.name, len(prob.t_s), prob.n_gated, len(prob.knot_t_s), np.round(start[1], 2),
             prob.knot_t_s[start[0]], 100 * start[2])
    if solver == "batch":
        values, info = _solve_batch(ds, prob, cfg, start)
    elif solver == "isam2":
        values, info = _solve_isam2(ds, prob, cfg, start)
    else:
        raise SolverError(f"solver = '{solver}', expected 'batch' or 'isam2'")
    info["solve_time_s"] = time.perf_counter() - t_start
    info["start_fix"] = {"t_s": float(prob.knot_t_s[start[0]]), "position_m": start[1].tolist(),
                         "inlier_fraction": start[2]}
    return _estimate(ds, prob, values, info, cfg)


def _solve_batch(ds: Dataset, prob: _Problem, cfg: PairwiseConfig,
                 start: tuple[int, np.ndarray, float]) -> tuple[gtsam.Values, dict]:
    n = len(prob.knot_t_s) - 1
    # 3. initial track from the known speakers only, knot by knot
    values = _initial_values(ds, prob, cfg, 0, n, start)
    info: dict = {"solver": "batch", "iterations": 0}
    if prob.estimated.any():
        # 4. mapping: smooth the track on known-speaker pairs, then place the unknown speakers
        pairs, _ = _used(prob, 0, n, with_unknown=False)
        graph = _span_graph(ds, prob, cfg, 0, n, with_unknown=False)
        graph.push_back(_first_state_priors(ds, cfg, prob))
        graph.push_back(_global_priors(ds, prob, cfg, pairs, np.zeros(0, np.int64), values))
        values, its = _lm(graph, values, cfg)
        info["iterations_known_only"] = its
        prob.anchors_m = _place_speakers(ds, prob, cfg, values)
        values = _keep_states(values, n, ds.dimension)
    # 5. all measurements, biases and speakers: Levenberg-Marquardt
    pairs, spk = _used(prob, 0, n, with_unknown=True)
    if len(pairs) and cfg.bias_no_shift:
        prob.bias_shift = _shift_directions(prob, track_at(values, prob, prob.t_s, ds.dimension), pairs)
    graph = _solve_graph(ds, prob, cfg, pairs, spk, values)
    info["initial_error"] = graph.error(values)
    values, its = _lm(graph, values, cfg)
    info["iterations"] += its
    # 6. spans the track cannot explain (receiver on the floor: junk) are dropped, then solved again
    if cfg.max_median_residual_m > 0:
        keep = _explained(prob, cfg, residuals(values, prob, ds.dimension))
        info["n_unexplained"] = int((~keep).sum())
        if keep.mean() < 0.5:
            log.warning("%s: %.0f%% of the range differences unexplained by the track; keeping them all",
                        ds.name, 100 * (1 - keep.mean()))
        elif not keep.all():
            prob.keep(keep)
            graph = _solve_graph(ds, prob, cfg, pairs, spk, None)
            values, its = _lm(graph, values, cfg)
            info["iterations"] += its
    # 7. optionally re-weight each pair by the spread of its residuals
    adapt = cfg.adapt_sigma_rounds if ds.tdoa.sigma_m is None else 0
    for _ in range(adapt):
        info["adapt_sigma"] = _adapt_sigma(prob, cfg, residuals(values, prob, ds.dimension))
        graph = _solve_graph(ds, prob, cfg, pairs, spk, None)
        values, its = _lm(graph, values, cfg)
        info["iterations"] += its
    info["final_error"] = graph.error(values)
    if cfg.marginals and len(spk):
        info["_sigma"] = _speaker_sigmas(gtsam.Marginals(graph, values), spk)
    return values, info


def _place_speakers(ds: Dataset, prob: _Problem, cfg: PairwiseConfig, values: gtsam.Values) -> np.ndarray:
    """Unknown speakers placed by robust multilateration from the track in ``values`` (known ones kept)."""
    p_at = track_at(values, prob, prob.t_s, ds.dimension)
    known_m = prob.anchors_m[prob.known]
    height = (float(known_m[:, -1].min()) - 1.0, float(known_m[:, -1].max()) + 1.0)
    return initial_speakers(p_at, prob.anchors_m, ~prob.estimated, prob.a, prob.b, prob.m, cfg.sigma_m, cfg.loss,
                            cfg.loss_scale, height_range_m=height)


def _solve_graph(ds: Dataset, prob: _Problem, cfg: PairwiseConfig, pairs: np.ndarray, spk: np.ndarray,
                 values: gtsam.Values | None) -> gtsam.NonlinearFactorGraph:
    """The whole graph: motion, measurements, first-state, bias and speaker priors (initial values into values)."""
    graph = _span_graph(ds, prob, cfg, 0, len(prob.knot_t_s) - 1, with_unknown=True)
    graph.push_back(_first_state_priors(ds, cfg, prob))
    graph.push_back(_global_priors(ds, prob, cfg, pairs, spk, values))
    if prob.bias_shift is not None:
        graph.add(_no_shift_factor(pairs, prob.bias_shift))
    return graph


def _shift_directions(prob: _Problem, p_m: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """How each bias variable moves the measurements like a constant receiver shift: (len(pairs), d).

    Row j is the mean over measurements of ``sign_ij * d(|p - s_b| - |p - s_a|)/dp``
    for the measurements i that contain bias j, at the track ``p_m`` (n, d).
    """
    vb, va = p_m - prob.anchors_m[prob.b], p_m - prob.anchors_m[prob.a]
    g = vb / np.linalg.norm(vb, axis=1)[:, None] - va / np.linalg.norm(va, axis=1)[:, None]
    out = np.zeros((len(pairs), p_m.shape[1]))
    for row, j in enumerate(pairs):
        sign = np.sum(np.where(prob.bias == j, prob.bias_sign, 0.0), axis=1)
        out[row] = sign @ g / len(g)
    return out


def _no_shift_factor(pairs: np.ndarray, shift: np.ndarray, sigma_m: float = 1e-3) -> gtsam.CustomFactor:
    """``sum_j b_j G_j = 0``: the biases together may not act like a constant shift of the receiver.

    A level flight between two planes of speakers cannot tell a height offset from a
    pattern of pair biases (they trade almost freely); this removes that direction
    from the biases and leaves it to the track.
    """
    keys = [B(int(j)) for j in pairs]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        b = np.array([values.atDouble(k) for k in keys])
        if jac is not None:
            for i in range(len(keys)):
                jac[i] = shift[i][:, None] / sigma_m
        return shift.T @ b / sigma_m

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(shift.shape[1]), keys, error)


def _explained(prob: _Problem, cfg: PairwiseConfig, resid_m: np.ndarray, sel: np.ndarray | None = None) -> np.ndarray:
    """Which measurements (of ``sel``, default all) lie in windows of ``inlier_window_s`` whose median
    absolute residual against the solved track is at most ``max_median_residual_m``."""
    t = prob.t_s if sel is None else prob.t_s[sel]
    win = np.floor((t - prob.t_s[0]) / cfg.inlier_window_s).astype(np.int64)
    order = np.lexsort((np.abs(resid_m), win))
    starts = np.searchsorted(win[order], np.arange(win.max() + 2))
    med = np.array([np.median(np.abs(resid_m[order[i0:i1]])) if i1 > i0 else 0.0
                    for i0, i1 in zip(starts[:-1], starts[1:])])
    return med[win] <= cfg.max_median_residual_m


def residuals(values: gtsam.Values, prob: _Problem, d: int, sel: np.ndarray | None = None) -> np.ndarray:
    """Predicted minus measured range difference of the used measurements (``sel``, default all), m.

    Biases are included; the track is the WNOA interpolation of the knot states.
    """
    sel = np.ones(len(prob.t_s), bool) if sel is None else sel
    p = track_at(values, prob, prob.t_s[sel], d)
    s = prob.anchors_m.copy()
    for j in np.nonzero(prob.estimated)[0]:
        if values.exists(L(int(j))):
            s[j] = values.atVector(L(int(j)))
    bias = np.zeros(int(sel.sum()))
    vals = np.array([values.atDouble(B(i)) if values.exists(B(i)) else 0.0 for i in range(len(prob.bias_names))]
                    + [0.0])
    for col in range(2):
        bias += prob.bias_sign[sel, col] * vals[prob.bias[sel, col]]
    a, b = prob.a[sel], prob.b[sel]
    return np.linalg.norm(p - s[b], axis=1) - np.linalg.norm(p - s[a], axis=1) + bias - prob.m[sel]


def residuals_at(p: np.ndarray, prob: _Problem, sel: np.ndarray) -> np.ndarray:
    """Residuals (m,) of the measurements ``sel`` at one static position p (d,), biases left out."""
    return range_diff_residuals(p, prob.anchors_m, prob.a[sel], prob.b[sel], prob.m[sel])


def _adapt_sigma(prob: _Problem, cfg: PairwiseConfig, resid_m: np.ndarray) -> dict:
    """Inflate the sigma of each pair in each window of ``adapt_window_s`` to the spread of its residuals.

    The spread is ``1.4826 median |r|`` (an offset counts: a pair in non-line-of-
    sight is off, not noisy); sigmas only grow, never below ``sigma_m``, up to
    ``sigma_max_m``. Groups with fewer than 5 measurements keep their sigma.
    """
    win = np.floor((prob.t_s - prob.t_s[0]) / cfg.adapt_window_s).astype(np.int64)
    group = win * (int(prob.pair_id.max()) + 1) + prob.pair_id
    uniq, inv, counts = np.unique(group, return_inverse=True, return_counts=True)
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    spread = np.array([1.4826 * np.median(np.abs(resid_m[order[i0:i1]])) for i0, i1 in zip(starts[:-1], starts[1:])])
    base = np.full(len(prob.t_s), cfg.sigma_m)
    new = np.clip(np.where(counts[inv] >= 5, spread[inv], base), base, cfg.sigma_max_m)
    prob.sigma_m = new
    return {"inflated_fraction": float(np.mean(new > base * 1.5)), "median_sigma_m": float(np.median(new))}


def _keep_states(values: gtsam.Values, n: int, d: int) -> gtsam.Values:
    """Only the knot states of ``values`` (pair biases start again from zero)."""
    pos, vel = _knot_states(values, n + 1, d)
    out = gtsam.Values()
    for k in range(n + 1):
        out.insert(X(k), pos[k])
        out.insert(V(k), vel[k])
    if values.exists(H(0)):
        out.insert(H(0), values.atDouble(H(0)))
    return out


def _speaker_sigmas(marg, spk: np.ndarray) -> dict[int, np.ndarray]:
    out = {}
    for j in spk:
        try:
            out[int(j)] = np.sqrt(np.diag(marg.marginalCovariance(L(int(j)))))
        except RuntimeError:
            log.warning("no marginal covariance for speaker index %d", j)
    return out


def _solve_isam2(ds: Dataset, prob: _Problem, cfg: PairwiseConfig,
                 start: tuple[int, np.ndarray, float]) -> tuple[gtsam.Values, dict]:
    if prob.estimated.any():
        raise SolverError("solver 'isam2' needs every speaker position known (unknown speakers are only "
                          "initialised from the whole track); use solver 'batch' for mapping")
    n = len(prob.knot_t_s) - 1
    n_boot = int(np.clip(max(round(cfg.isam2_bootstrap_s * cfg.knot_rate_hz), start[0] + 5), 1, n))
    # 3. bootstrap: batch solve of the first span (3D iSAM2 from a single knot can diverge)
    values = _initial_values(ds, prob, cfg, 0, n_boot, start)
    pairs, _ = _used(prob, 0, n_boot, with_unknown=True)
    graph = _span_graph(ds, prob, cfg, 0, n_boot, with_unknown=True)
    graph.push_back(_first_state_priors(ds, cfg, prob))
    graph.push_back(_global_priors(ds, prob, cfg, pairs, np.zeros(0, np.int64), values))
    values, its = _lm(graph, values, cfg)
    n_dropped = 0
    if cfg.max_median_residual_m > 0:
        span = prob.interval < n_boot
        keep = ~span
        keep[span] = _explained(prob, cfg, residuals(values, prob, ds.dimension, span), span)
        if not keep.all():
            n_dropped += int((~keep).sum())
            prob.keep(keep)
            graph = _span_graph(ds, prob, cfg, 0, n_boot, with_unknown=True)
            graph.push_back(_first_state_priors(ds, cfg, prob))
            graph.push_back(_global_priors(ds, prob, cfg, pairs, np.zeros(0, np.int64), None))
            values, more = _lm(graph, values, cfg)
            its += more
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.isam2_relinearize_threshold)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    get = "calculateEstimatePoint3" if ds.dimension == 3 else "calculateEstimatePoint2"
    try:
        isam.update(graph, values)
        online = [getattr(isam, get)(X(k)) for k in range(n_boot + 1)]
        have_pairs = set(int(p) for p in pairs)
        pos, vel = online[-1], getattr(isam, get)(V(n_boot))
        update_s = []
        # 4. one iSAM2 update per new knot: motion factor, the interval's measurements, new pair biases
        for k in range(n_boot, n):
            t0 = time.perf_counter()
            new_graph = gtsam.NonlinearFactorGraph()
            new_values = gtsam.Values()
            pred = pos + vel * prob.dt_s
            sel = (prob.interval == k) & prob.known[prob.a] & prob.known[prob.b]
            if sel.sum() >= 3:
                pred = refine_position(pred, prob.anchors_m, prob.a[sel], prob.b[sel], prob.m[sel], cfg.sigma_m,
                                       cfg.loss, cfg.loss_scale, iterations=3, prior_m=pred, prior_sigma_m=0.3)
                if prob.box is not None:
                    pred = np.clip(pred, prob.box[0], prob.box[1])
                # the interval's measurements, unexplained at the refined prediction (junk), are left out
                here = prob.interval == k
                resid = residuals_at(pred, prob, here)
                if cfg.max_median_residual_m > 0 and np.median(np.abs(resid)) > cfg.max_median_residual_m:
                    n_dropped += int(here.sum())
                    prob.keep(~here)
            # the downward range sets the new knot's height (one iSAM2 step does not recover a bad one)
            here_h = prob.height_interval == k
            if here_h.any():
                pred[-1] = float(np.median(prob.height_m[here_h])) + isam.calculateEstimateDouble(H(0))
            new_values.insert(X(k + 1), pred)
            new_values.insert(V(k + 1), vel)
            new_graph.push_back(_span_graph(ds, prob, cfg, k, k + 1, with_unknown=True))
            new_pairs = [p for p in _used(prob, k, k + 1, True)[0] if int(p) not in have_pairs]
            new_graph.push_back(_global_priors(ds, prob, cfg, np.array(new_pairs, np.int64),
                                               np.zeros(0, np.int64), new_values))
            have_pairs.update(int(p) for p in new_pairs)
            isam.update(new_graph, new_values)
            pos, vel = getattr(isam, get)(X(k + 1)), getattr(isam, get)(V(k + 1))
            online.append(pos)
            update_s.append(time.perf_counter() - t0)
        result = isam.calculateEstimate()
    except RuntimeError as exc:
        raise SolverError(f"iSAM2 failed: {' '.join(str(exc).split())[:200]}") from None
    info = {"solver": "isam2", "iterations": its, "bootstrap_knots": n_boot, "online_position_m": np.array(online),
            "n_unexplained": n_dropped,
            "update_time_s": {"median": float(np.median(update_s)) if update_s else 0.0,
                              "max": float(np.max(update_s)) if update_s else 0.0}}
    return result, info


def _estimate(ds: Dataset, prob: _Problem, values: gtsam.Values, info: dict, cfg: PairwiseConfig) -> Estimate:
    d = ds.dimension
    # the track at the output rate, interpolated like the measurements (independent of the knot rate)
    t0, t1 = prob.knot_t_s[0], prob.knot_t_s[-1]
    t_out = t0 + np.arange(int(np.floor((t1 - t0) * cfg.output_rate_hz)) + 1) / cfg.output_rate_hz
    pos = track_at(values, prob, t_out, d)
    get = values.atPoint3 if d == 3 else values.atPoint2
    speakers, sigmas = {}, {}
    for j, spk in enumerate(ds.speakers):
        if prob.estimated[j] and values.exists(L(j)):
            speakers[spk.id] = np.asarray(get(L(j)))
            if j in info.get("_sigma", {}):
                sigmas[spk.id] = info["_sigma"][j]
        elif spk.position is not None:
            speakers[spk.id] = np.asarray(spk.position, dtype=np.float64)
            sigmas[spk.id] = np.zeros(d)  # given exactly
    info.pop("_sigma", None)
    if values.exists(H(0)):
        info["height_offset_m"] = values.atDouble(H(0))
        info["n_heights"] = int(len(prob.height_m))
    info["bias_m"] = {name: values.atDouble(B(p)) for p, name in enumerate(prob.bias_names) if values.exists(B(p))}
    info.update(factor="stacked-interval-custom", n_measurements=int(len(ds.tdoa)), n_used=int(len(prob.t_s)),
                n_gated=prob.n_gated, n_knots=int(len(prob.knot_t_s)), knot_rate_hz=1.0 / prob.dt_s)
    if "online_position_m" in info:
        info["online_position_m"] = np.asarray(info["online_position_m"]).tolist()
        info["online_t_s"] = prob.knot_t_s[:len(info["online_position_m"])].tolist()
    return Estimate(t_s=t_out, position_m=pos, speakers=speakers, speaker_sigma_m=sigmas, info=info)
