"""The factor graph of the round model: variables, factors, priors and the frame.

Variables: ``X(i)`` receiver pose of round i (Pose2 in 2D, Pose3 in 3D), ``L(j)``
speaker position, ``B(i)`` round emission offset ``b_i`` in metres (c times
seconds), ``D(j)`` per-speaker output latency ``d_j`` in metres, and, only when
latencies are estimated, ``C(i*J + j)`` the combined offset ``b_i + d_j`` of one
arrival. Factors (all C++, no Python callbacks):

* arrival: ``gtsam.RangeFactorWithTransformBias2D/3D`` -- error
  ``|x_i (+) body_T_sensor - l_j| + bias - z``; ``body_T_sensor`` carries the
  microphone's motion between the pose time and the arrival (from odometry);
  robust (Huber/Cauchy) against echoes;
* emitter clock ``"stable"``: the offset's second difference is small (constant
  drift plus a random walk), a linear factor on ``B(i-2), B(i-1), B(i)``;
* latency: ``C(i*J+j) - B(i) - D(j) = 0``, a tight linear factor;
* motion: odometry ``BetweenFactor``s; without odometry a random walk plus, by
  default, a constant-velocity (white-noise-on-acceleration) factor on the
  second difference of three consecutive positions, with the heading held;
* frame: known speakers, the ``[start]`` prior, and gauge priors on ``X(0)`` for
  what neither fixes (the map frame is then the odometry frame).

Linear factors are ``gtsam.LinearContainerFactor`` around a JacobianFactor (exact,
since they are linear).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, D, L, S, X

from fgslam.backend.measurements import Rounds, rotate
from fgslam.config import check_ranges
from fgslam.errors import ConfigError, SolverError
from fgslam.tools.dataset import Dataset

log = logging.getLogger(__name__)

TIGHT_SIGMA = 1e-4  #: sigma of priors that fix a gauge or an exactly known value (m or rad)
LINK_SIGMA_M = 1e-5  #: sigma of the exact link C = B + D, m
#: the batch solves detour through the Huber optimum when more than this share of the arrivals lies beyond
#: OUTLIER_SIGMAS of their speaker's robust sigma after the first solve (echoes; Gaussian noise leaves ~1e-6);
#: the iSAM2 finish decides it at its own estimate, so near the threshold one solver may detour and not the other
HUBER_DETOUR_SHARE = 1e-3
#: the Huber detour's result is kept only when the configured kernel's cost there is at most this much (relative)
#: above its cost before: near-tie optima differ by ~0.1 %, which the detour may trade to make the solvers agree;
#: a larger rise means the Huber stage ran off (far echoes pulled speakers metres away) and the solve
#: before it is kept (docs/backend.md, "Solvers")
DETOUR_MAX_COST_RISE = 0.01
OUTLIER_SIGMAS = 5.0
#: reweighting passes for the late-side kernel (``late_robust_k``) after the first noise refit; each pass
#: solves again (batch: LM; iSAM2: at the end, the window's arrival factors replaced)
LATE_PASSES = 1
#: the late-side kernel applies when the share of residuals beyond LATE_TAIL sigmas on the late side exceeds
#: LATE_RATIO times that on the early side plus LATE_EXCESS (Gaussian noise: 0.13 % on either side)
LATE_TAIL = 3.0
LATE_RATIO = 1.5
LATE_EXCESS = 0.005


def detour_ran_off(error_before: float, error_after: float) -> bool:
    """Did the Huber detour end at a worse optimum of the configured kernel (by more than
    ``DETOUR_MAX_COST_RISE``)? Then the solve before it is kept (and a message logged)."""
    ran_off = error_after > error_before * (1.0 + DETOUR_MAX_COST_RISE)
    if ran_off:
        log.info("the Huber detour ended at a worse optimum (cost %.1f against %.1f): kept the solve before it",
                 error_after, error_before)
    return ran_off


def check_reference_speaker(cfg: GraphConfig, ids: list[str]) -> None:
    """``[graph] reference_speaker`` names one of the dataset's speakers (or is empty); else ConfigError."""
    if cfg.reference_speaker and cfg.reference_speaker not in ids:
        raise ConfigError(f"[graph] reference_speaker = '{cfg.reference_speaker}', expected one of " + ", ".join(ids))


def insert_double(values: gtsam.Values, key: int, x: float) -> None:
    """``values.insert(key, x)`` for a float, by keyword: pybind11 then skips the 45 overloads before the
    float one by their argument names instead of trying to convert ``x`` to each type (9 us, not 23 us)."""
    values.insert(j=key, c=float(x))


def insert_pose(values: gtsam.Values, key: int, pose: gtsam.Pose2 | gtsam.Pose3) -> None:
    """``values.insert(key, pose)`` by keyword, as :func:`insert_double` (2.2 us, not 4.2 us)."""
    if isinstance(pose, gtsam.Pose2):
        values.insert(j=key, pose2=pose)
    else:
        values.insert(j=key, pose3=pose)


@dataclass
class GraphConfig:
    """Section ``[graph]``: measurement and motion models of the factor graph."""

    range_sigma_m: float = 0.003
    robust: Literal["huber", "cauchy", "none"] = "cauchy"
    robust_k: float = 1.0
    #: kernel width (in sigmas) for late arrivals -- measured range longer than predicted, as an echo or a
    #: late pick always is; early ones keep ``robust_k``. 0: symmetric. Applied by reweighting at the
    #: solution (:meth:`Problem.fit_late_weights`), see docs/backend.md, "Late arrivals"
    late_robust_k: float = 0.5
    noise_from_residuals: bool = True
    snr_weighting: bool = False
    max_range_sigma_m: float = 0.1
    clock: Literal["dataset", "stable", "unknown"] = "dataset"
    clock_sigma_m: float = 1e-4
    estimate_latency: bool = False
    reference_speaker: str = ""
    latency_prior_m: float = 0.5
    use_odometry: bool = True
    odometry_sigma_per_m: float | None = None
    odometry_sigma_yaw_per_m: float | None = None
    odometry_floor_m: float = 0.002
    odometry_floor_rad: float = 0.002
    motion_sigma_mps: float = 1.0
    motion_model: Literal["constant_velocity", "random_walk"] = "constant_velocity"
    #: white-noise-on-acceleration power spectral density q without odometry, m^2/s^3
    motion_accel_psd_m2ps3: float = 1.5
    min_speaker_arrivals: int = 10
    max_speaker_sigma_m: float = 1.0
    #: 3D: where the arrivals cannot tell a speaker from its mirror image through the plane of a flat path
    #: (a microphone at one height), put it "above" (+z) or "below" that plane; "": leave it where the
    #: solve put it and warn (docs/backend.md, "Mirror images")
    speaker_side: Literal["", "above", "below"] = ""
    max_iterations: int = 100
    relative_tol: float = 1e-3
    pose_covariance: bool = False

    def __post_init__(self) -> None:
        check_ranges("graph", self,
                     positive=("range_sigma_m", "robust_k", "clock_sigma_m", "latency_prior_m", "odometry_floor_m",
                               "odometry_floor_rad", "motion_sigma_mps", "motion_accel_psd_m2ps3",
                               "max_speaker_sigma_m", "max_range_sigma_m"),
                     non_negative=("odometry_sigma_per_m", "odometry_sigma_yaw_per_m"),
                     at_least=(("max_iterations", 1), ("min_speaker_arrivals", 1)))
        if not self.late_robust_k >= 0:
            raise ConfigError(f"[graph] late_robust_k = {self.late_robust_k!r}, expected 0 (off) or a positive "
                              "number")
        if self.max_range_sigma_m < self.range_sigma_m:
            raise ConfigError(f"[graph] max_range_sigma_m = {self.max_range_sigma_m!r}, expected >= range_sigma_m "
                              f"= {self.range_sigma_m!r}")
        if self.motion_model not in ("constant_velocity", "random_walk"):
            raise ConfigError(f"[graph] motion_model = {self.motion_model!r}, expected 'constant_velocity' or "
                              "'random_walk'")


@dataclass
class State:
    """Values of all variables as arrays (map or odometry frame).

    ``position_m`` (K, d), ``yaw_rad`` (K,), ``speakers_m`` (J, d) (NaN where not
    mapped), ``bias_m`` (K,), ``latency_m`` (J,).
    """

    position_m: np.ndarray
    yaw_rad: np.ndarray
    speakers_m: np.ndarray
    bias_m: np.ndarray
    latency_m: np.ndarray

    def copy(self) -> "State":
        return State(*(np.array(a, copy=True) for a in (self.position_m, self.yaw_rad, self.speakers_m,
                                                          self.bias_m, self.latency_m)))


class Problem:
    """One dataset's graph: decides the model (clock, latency, frame) once, builds factors on demand.

    Parameters
    ----------
    ds : Dataset
    rounds : Rounds
    cfg : GraphConfig
    """

    def __init__(self, ds: Dataset, rounds: Rounds, cfg: GraphConfig):
        self.ds, self.rounds, self.cfg = ds, rounds, cfg
        self.d = ds.dimension
        self.J = len(ds.speakers)
        self.clock = ds.emission.clock if cfg.clock == "dataset" else cfg.clock
        self.has_odometry = rounds.odo_position_m is not None
        self.known = np.array([s.position is not None for s in ds.speakers])
        counts = np.bincount(rounds.speaker, minlength=self.J)
        #: speakers in the graph: known ones, and unknown ones heard often enough to be mapped
        self.active = self.known | (counts >= cfg.min_speaker_arrivals)
        for j in np.nonzero(~self.active)[0]:
            log.warning("speaker '%s': only %d arrivals (< min_speaker_arrivals = %d), not mapped",
                        ds.speakers[j].id, counts[j], cfg.min_speaker_arrivals)
        self.ref = self._reference()
        has_known_latency = np.array([s.latency_s is not None for s in ds.speakers])
        self.latency_free = (np.zeros(self.J, bool) if not cfg.estimate_latency
                             else self.active & ~has_known_latency)
        self.latency_free[self.ref] = False
        keep = self.active[rounds.speaker]
        self.m_idx = np.nonzero(keep)[0]  # arrivals used
        self.mark = np.zeros(len(rounds.range_m), bool)
        self.mark[self.m_idx] = True
        base = gtsam.noiseModel.Isotropic.Sigma(1, cfg.range_sigma_m)
        #: range sigma of each speaker's arrivals (m): ``range_sigma_m``, or fitted by :meth:`refit_noise`
        self.speaker_sigma_m = np.full(self.J, cfg.range_sigma_m)
        #: per-arrival sigma factor (M,) from the frontend's SNR (1 without it), see :meth:`_snr_scale`
        self.arrival_scale = self._snr_scale()
        #: per-arrival sigma factor (M,) of the late-side kernel, 1 until :meth:`fit_late_weights`
        self.late_scale = np.ones(len(rounds.range_m))
        self._noise_cache: dict = {}
        #: the initial windows use Huber: convex, so a far-off start cannot let a speaker run away
        #: (a redescending kernel such as Cauchy gives far residuals almost no weight)
        self._range_noise_init = _robust("huber", cfg.robust_k, base)
        self._link_noise = gtsam.noiseModel.Isotropic.Sigma(1, LINK_SIGMA_M)
        self._zero = gtsam.Values()  # linearisation point of the linear factors
        self._blocks: dict[tuple, list[np.ndarray]] = {}  # the linear factors' (1, 1) blocks by coefficients
        self._zero_keys: set[int] = set()
        self._range_cls = gtsam.RangeFactorWithTransformBias2D if self.d == 2 else gtsam.RangeFactorWithTransformBias3D
        # per-round slices of the (round-sorted) arrivals
        self.m_start = np.searchsorted(rounds.round_idx, np.arange(len(rounds) + 1))
        self.odo_sigma_per_m, self.odo_sigma_yaw_per_m = self._odometry_noise()
        #: the [start] prior is the receiver position where odometry begins; S(0) is that pose, tied to X(0)
        self.start_delta = None
        if ds.start is not None and self.has_odometry:
            odo = ds.odometry
            yaw0 = 0.0 if odo.yaw_rad is None else float(odo.yaw_rad[0])
            a = self.pose(rounds.odo_position_m[0], rounds.odo_yaw_rad[0])
            self.start_delta = a.between(self.pose(odo.position_m[0], yaw0))

    # ------------------------------------------------------------------ model decisions
    def _reference(self) -> int:
        ids = self.ds.speaker_ids
        if self.cfg.reference_speaker:
            check_reference_speaker(self.cfg, ids)
            return ids.index(self.cfg.reference_speaker)
        known = np.nonzero(self.known)[0]
        if len(known):
            return int(known[0])
        counts = np.bincount(self.rounds.speaker, minlength=self.J)
        return int(np.argmax(counts))

    def _odometry_noise(self) -> tuple[float, float]:
        on = self.ds.odometry_noise
        s = self.cfg.odometry_sigma_per_m
        y = self.cfg.odometry_sigma_yaw_per_m
        if s is None:
            s = on.sigma_per_m if on is not None and on.sigma_per_m is not None else 0.03
        if y is None:
            y = on.sigma_yaw_per_m if on is not None and on.sigma_yaw_per_m is not None else 0.02
        return s, y

    def _snr_scale(self) -> np.ndarray:
        """Sigma factor of each arrival from its SNR against its speaker's median SNR, in [0.5, 4].

        A matched filter's timing error scales with 1/sqrt(SNR) (amplitude ratio
        10^(-dB/20)); at RT60 0.5 s / SNR 5 dB the quarter of arrivals with the lowest
        SNR is 3-6x more often more than 3 cm off than the highest quarter. The
        speaker's own median is the reference, so the per-speaker sigma keeps its
        meaning. Opt-in (``[graph] snr_weighting = true``; measured mixed on the
        benchmark, see docs/backend.md); 1 without ``snr_db``.
        """
        r = self.rounds
        scale = np.ones(len(r.range_m))
        if not self.cfg.snr_weighting or r.snr_db is None or not np.isfinite(r.snr_db).any():
            return scale
        for j in range(self.J):
            sel = (r.speaker == j) & np.isfinite(r.snr_db)
            if sel.any():
                scale[sel] = 10.0 ** ((np.median(r.snr_db[sel]) - r.snr_db[sel]) / 20.0)
        return np.clip(scale, 0.5, 4.0)

    def range_noise(self, m: int, j: int, huber: bool = False):
        """Robust noise model of arrival ``m`` (speaker ``j``): the speaker's sigma times the SNR factor.

        ``huber``: with the Huber kernel (``robust_k``) instead of the configured one.
        """
        late = self.late_scale[m] if m < len(self.late_scale) else 1.0  # rounds added later: none yet
        q = round(float(self.arrival_scale[m] * late), 2)  # 1 % steps: few distinct models to build
        key = (j, q, huber)
        noise = self._noise_cache.get(key)
        if noise is None:
            noise = _robust("huber" if huber else self.cfg.robust, self.cfg.robust_k,
                            gtsam.noiseModel.Isotropic.Sigma(1, float(self.speaker_sigma_m[j]) * q))
            self._noise_cache[key] = noise
        return noise

    def arrival_sigma_m(self, m: np.ndarray) -> np.ndarray:
        """Range sigma (M,) m of the arrivals ``m`` (M,) as :meth:`range_noise` builds their noise models."""
        late = np.ones(len(m))
        seen = m < len(self.late_scale)  # rounds added later: none yet
        late[seen] = self.late_scale[m[seen]]
        return self.speaker_sigma_m[self.rounds.speaker[m]] * np.round(self.arrival_scale[m] * late, 2)

    def bias_key(self, i: int, j: int) -> int:
        return C(i * self.J + j) if self.latency_free[j] else B(i)

    def velocity_offsets(self, st: State, i0: int, i1: int) -> None:
        """Without odometry: sensor offsets of rounds [i0, i1) from the velocity of ``st`` (central differences).

        The microphone moves between the pose time and each arrival; odometry gives
        that motion, otherwise the estimated trajectory does (constant velocity).
        """
        if self.has_odometry or len(self.rounds) < 2:
            return
        r = self.rounds
        n = len(r)
        i = np.arange(i0, i1)
        lo, hi = np.maximum(i - 1, 0), np.minimum(i + 1, n - 1)
        hi = np.where(hi >= i1, i, hi) if i1 < n else hi  # no look-ahead past the last known round
        lo = np.where(lo == hi, np.maximum(hi - 1, 0), lo)
        dt = r.t_s[hi] - r.t_s[lo]
        v = (st.position_m[hi] - st.position_m[lo]) / np.where(dt > 0, dt, np.inf)[:, None]
        m = np.arange(self.m_start[i0], self.m_start[i1])
        k = r.round_idx[m] - i0
        r.sensor_offset_m[m] = rotate(st.yaw_rad[r.round_idx[m]], v[k] * r.dt_s[m][:, None], inverse=True)

    def residuals(self, st: State, n: int | None = None) -> np.ndarray:
        """Residuals ``|x + R off - s| + b + d - z`` (m) of the used arrivals ``m_idx`` (of the first ``n`` rounds)."""
        r = self.rounds
        m = self.used_arrivals(n)
        i, j = r.round_idx[m], r.speaker[m]
        p = st.position_m[i] + rotate(st.yaw_rad[i], r.sensor_offset_m[m])
        return np.linalg.norm(p - st.speakers_m[j], axis=1) + st.bias_m[i] + st.latency_m[j] - r.range_m[m]

    def used_arrivals(self, n: int | None = None) -> np.ndarray:
        """Indices of the used arrivals (of the first ``n`` rounds)."""
        return self.m_idx if n is None else self.m_idx[self.rounds.round_idx[self.m_idx] < n]

    def outlier_share(self, st: State, n: int | None = None, k: float = OUTLIER_SIGMAS,
                      speaker_sigma_m: np.ndarray | None = None, res: np.ndarray | None = None) -> float:
        """Share of the used arrivals (first ``n`` rounds) whose residual at ``st`` exceeds ``k`` times their
        range sigma: the speaker's (``speaker_sigma_m`` (J,) m, default the model's) times the SNR factor.
        ``res``: those residuals (:meth:`residuals`) when the caller has them."""
        m = self.used_arrivals(n)
        if not len(m):
            return 0.0
        spk = self.speaker_sigma_m if speaker_sigma_m is None else speaker_sigma_m
        sigma = spk[self.rounds.speaker[m]] * self.arrival_scale[m]
        return float(np.mean(np.abs(self.residuals(st, n) if res is None else res) > k * sigma))

    def robust_sigmas(self, st: State, n: int | None = None, res: np.ndarray | None = None) -> np.ndarray:
        """Each speaker's robust scale of its residuals at ``st`` (first ``n`` rounds), (J,) m.

        1.4826 x the median absolute residual (in units of the arrival's SNR
        factor), between ``range_sigma_m`` and ``max_range_sigma_m``; the model's
        sigma for a speaker with fewer than ``min_speaker_arrivals`` arrivals.
        Echoes barely move it, so residuals many of these sigmas out are outliers
        whatever the timing noise. ``res``: the residuals (:meth:`residuals`) when the caller has them.
        """
        m = self.used_arrivals(n)
        res = np.abs(self.residuals(st, n) if res is None else res) / self.arrival_scale[m]
        spk = self.rounds.speaker[m]
        sigma = self.speaker_sigma_m.copy()
        for j in np.nonzero(self.active)[0]:
            if np.sum(spk == j) >= self.cfg.min_speaker_arrivals:
                sigma[j] = np.clip(1.4826 * np.median(res[spk == j]), self.cfg.range_sigma_m,
                                   self.cfg.max_range_sigma_m)
        return sigma

    def huber_detour(self, st: State, n: int | None = None) -> bool:
        """Whether a batch solve at ``st`` should pass through the Huber optimum (``robust = "cauchy"`` and more
        than ``HUBER_DETOUR_SHARE`` of the arrivals beyond ``OUTLIER_SIGMAS`` robust sigmas: echoes)."""
        if self.cfg.robust != "cauchy":
            return False
        res = self.residuals(st, n)
        return self.outlier_share(st, n, speaker_sigma_m=self.robust_sigmas(st, n, res), res=res) > HUBER_DETOUR_SHARE

    def refit_noise(self, st: State, n: int | None = None) -> bool:
        """Per-speaker range sigmas from the residuals at ``st`` (first ``n`` rounds); True when they changed.

        The frontend's timing noise differs between speakers (distance, band,
        reverberation) by an order of magnitude. Each speaker's sigma becomes
        its robust scale (:meth:`robust_sigmas`); the robust kernel
        (``robust_k`` sigmas) widens with it. Off with ``noise_from_residuals = false``.
        """
        if not self.cfg.noise_from_residuals:
            return False
        sigma = self.robust_sigmas(st, n)
        changed = not np.allclose(sigma, self.speaker_sigma_m, rtol=0.05)
        self.speaker_sigma_m = sigma
        self._noise_cache = {}
        log.info("range sigma per speaker from the residuals: %s mm",
                 ", ".join(f"{self.ds.speakers[j].id} {1e3 * sigma[j]:.1f}" for j in np.nonzero(self.active)[0]))
        return changed

    def fit_late_weights(self, st: State, n: int | None = None) -> bool:
        """Sigma factors giving late arrivals the narrower kernel ``late_robust_k`` at ``st``; True when changed.

        An echo or a late pick is always later than the direct path: the
        residual ``|x - s| + b - z`` of such an arrival is negative, while an
        early error is timing noise. GTSAM's kernels are symmetric, so the
        asymmetry is one reweighting step: an arrival with residual ``r < 0``
        gets its sigma scaled by ``sqrt(w_k(r) / w_late(r))`` (the ratio of the
        configured kernel's weight to a Cauchy's of width ``late_robust_k``), so
        that at ``st`` its weight is the late kernel's. The factor lies in
        ``[1, robust_k / late_robust_k]``; early arrivals keep 1. Only when the
        tails are one-sided (:data:`LATE_TAIL`, :data:`LATE_RATIO`,
        :data:`LATE_EXCESS`), else every factor is 1: on symmetric noise a
        narrower late side would only bias the ranges early.
        """
        kl = self.cfg.late_robust_k
        if kl <= 0 or self.cfg.robust == "none":
            return False
        m = self.used_arrivals(n)
        sigma = self.speaker_sigma_m[self.rounds.speaker[m]] * self.arrival_scale[m]
        res = self.residuals(st, n)
        u = np.abs(res) / sigma
        k = self.cfg.robust_k
        w = 1.0 / (1.0 + (u / k) ** 2) if self.cfg.robust == "cauchy" else np.minimum(1.0, k / np.maximum(u, 1e-12))
        w_late = 1.0 / (1.0 + (u / kl) ** 2)
        late = res < 0
        scale = np.where(late, np.sqrt(np.maximum(w / w_late, 1.0)), 1.0)
        # only where the tails are one-sided (echoes, late picks): on symmetric noise the narrower late
        # side would only bias the ranges early and cost precision
        tail_late, tail_early = np.mean(late & (u > LATE_TAIL)), np.mean(~late & (u > LATE_TAIL))
        if not tail_late > LATE_RATIO * tail_early + LATE_EXCESS:
            scale[:] = 1.0
        log.info("late arrivals: %.1f %% beyond %g sigma (early: %.1f %%), late-side kernel %s", 100 * tail_late,
                 LATE_TAIL, 100 * tail_early, "on" if scale.max() > 1 else "off")
        old = np.ones(len(self.rounds.range_m))  # the rounds may have grown since the last fit (online)
        old[:len(self.late_scale)] = self.late_scale[:len(old)]
        old = old[m]
        self.late_scale = np.ones(len(self.rounds.range_m))
        self.late_scale[m] = scale
        self._noise_cache = {}
        return not np.allclose(old, scale, atol=0.05)

    def start_position(self, st: State) -> np.ndarray:
        """Receiver position at the start prior's time in the frame of ``st``."""
        x0 = self.pose(st.position_m[0], st.yaw_rad[0])
        p = x0 if self.start_delta is None else x0.compose(self.start_delta)
        return np.array([p.x(), p.y()]) if self.d == 2 else np.asarray(p.translation())

    def anchors(self) -> list[tuple[str, np.ndarray]]:
        """Points with a known map position: known speakers, and the start prior (as 'start')."""
        out = [(s.id, s.position) for s in self.ds.speakers if s.position is not None]
        if self.ds.start is not None:
            out.append(("start", self.ds.start.position))
        return out

    def rotation_anchored(self) -> bool:
        """True when the known points fix the heading of the map frame (two distinct points in xy)."""
        pts = np.array([p for _, p in self.anchors()]) if self.anchors() else np.zeros((0, self.d))
        return len(pts) >= 2 and np.ptp(pts[:, :2], axis=0).max() > 0.05

    # ------------------------------------------------------------------ values
    def pose(self, position: np.ndarray, yaw: float):
        if self.d == 2:
            return gtsam.Pose2(float(position[0]), float(position[1]), float(yaw))
        return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw)), gtsam.Point3(*map(float, position)))

    def values(self, st: State, i0: int, i1: int, with_globals: bool) -> gtsam.Values:
        """Values of rounds [i0, i1) (and of speakers and latencies when ``with_globals``)."""
        v = gtsam.Values()
        for i in range(i0, i1):
            insert_pose(v, X(i), self.pose(st.position_m[i], st.yaw_rad[i]))
            insert_double(v, B(i), st.bias_m[i])
            for m in range(self.m_start[i], self.m_start[i + 1]):
                j = self.rounds.speaker[m]
                if self.mark[m] and self.latency_free[j]:
                    insert_double(v, C(i * self.J + j), st.bias_m[i] + st.latency_m[j])
        if with_globals:
            if self.start_delta is not None:
                v.insert(S(0), self.pose(st.position_m[0], st.yaw_rad[0]).compose(self.start_delta))
            for j in np.nonzero(self.active)[0]:
                v.insert(L(j), st.speakers_m[j].astype(float))
                if self.latency_free[j]:
                    insert_double(v, D(j), st.latency_m[j])
        return v

    def state(self, v: gtsam.Values, n: int, previous: State | None = None) -> State:
        """Arrays of the first ``n`` rounds from ``v`` (speakers not in ``v`` from ``previous`` or NaN)."""
        pos = np.zeros((n, self.d))
        yaw = np.zeros(n)
        bias = np.zeros(n)
        for i in range(n):
            if self.d == 2:
                p = v.atPose2(X(i))
                pos[i] = (p.x(), p.y())
                yaw[i] = p.theta()
            else:
                p = v.atPose3(X(i))
                pos[i] = p.translation()
                yaw[i] = p.rotation().yaw()
            bias[i] = v.atDouble(B(i))
        spk = np.full((self.J, self.d), np.nan) if previous is None else previous.speakers_m.copy()
        lat = np.zeros(self.J) if previous is None else previous.latency_m.copy()
        for j in range(self.J):
            if v.exists(L(j)):
                spk[j] = v.atPoint2(L(j)) if self.d == 2 else v.atPoint3(L(j))
            if v.exists(D(j)):
                lat[j] = v.atDouble(D(j))
        return State(pos, yaw, spk, bias, lat)

    # ------------------------------------------------------------------ factors
    def _linear(self, keys: list[int], coeffs: list[float], noise) -> gtsam.LinearContainerFactor:
        for k in keys:
            if k not in self._zero_keys:
                insert_double(self._zero, k, 0.0)
                self._zero_keys.add(k)
        blocks = self._blocks.get(tuple(coeffs))
        if blocks is None:  # (a round's clock factor has the coefficients of the one before)
            blocks = self._blocks[tuple(coeffs)] = [np.array([[a]]) for a in coeffs]
        args: list = []
        for k, a in zip(keys, blocks):
            args += [k, a]
        return gtsam.LinearContainerFactor(gtsam.JacobianFactor(*args, np.zeros(1), noise), self._zero)

    def round_factors(self, i0: int, i1: int, initial: bool = False,
                      huber: bool = False) -> gtsam.NonlinearFactorGraph:
        """Arrival, latency-link, clock and motion factors of rounds [i0, i1) (links to i0-1, i0-2).

        ``initial``: Huber kernel and ``range_sigma_m`` on every arrival whatever the configuration (initial
        windows). ``huber``: the Huber kernel with the fitted noise model (:meth:`range_noise`).
        """
        g = gtsam.NonlinearFactorGraph()
        noise = self._range_noise_init
        r = self.rounds
        d3 = self.d == 3
        for i in range(i0, i1):
            # arrivals: one range factor each, motion within the round in body_T_sensor
            for m in range(self.m_start[i], self.m_start[i + 1]):
                if not self.mark[m]:
                    continue
                j = int(r.speaker[m])
                off = r.sensor_offset_m[m]
                bts = (gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*off)) if d3
                       else gtsam.Pose2(float(off[0]), float(off[1]), 0.0))
                g.add(self._range_cls(X(i), L(j), self.bias_key(i, j), float(r.range_m[m]),
                                      noise if initial else self.range_noise(m, j, huber), bts))
                if self.latency_free[j]:
                    g.add(self._linear([C(i * self.J + j), B(i), D(j)], [1.0, -1.0, -1.0], self._link_noise))
            # emitter clock: offset + drift with a small random walk of the drift
            if self.clock == "stable" and i >= 2:
                n1 = float(r.k[i] - r.k[i - 1])
                n2 = float(r.k[i - 1] - r.k[i - 2])
                sigma = self.cfg.clock_sigma_m * np.sqrt(0.5 * (n1 + n2))
                g.add(self._linear([B(i), B(i - 1), B(i - 2)], [1 / n1, -1 / n1 - 1 / n2, 1 / n2],
                                   gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
            if i >= 1:
                g.add(self.motion_factor(i))
            if i >= 2 and self.constant_velocity:
                g.add(self.velocity_factor(i))
        return g

    @property
    def constant_velocity(self) -> bool:
        """Without odometry, the constant-velocity factor is part of the motion model."""
        return not self.has_odometry and self.cfg.motion_model == "constant_velocity"

    def velocity_factor(self, i: int) -> gtsam.LinearContainerFactor:
        """White noise on acceleration: ``(x_i - x_{i-1})/dt1 - (x_{i-1} - x_{i-2})/dt2 ~ N(0, q (dt1 + dt2)/3)``.

        The variance is that of the difference of the two mean velocities under
        acceleration white noise of PSD ``q`` (``motion_accel_psd_m2ps3``).

        The positions' second difference is linear in the translations. Without
        odometry the heading is not observed and every pose's heading is held at 0
        (:meth:`frame_factors`, tight heading terms in :meth:`motion_factor`); at
        heading 0 the pose's local coordinates about the identity are its
        translation exactly, so this is an exact linear factor about identity poses
        (no Python callback in the optimiser). About any other heading it would not be.
        """
        r, d = self.rounds, self.d
        dt1, dt2 = float(r.t_s[i] - r.t_s[i - 1]), float(r.t_s[i - 1] - r.t_s[i - 2])
        keys = [X(i), X(i - 1), X(i - 2)]
        for k in keys:
            if k not in self._zero_keys:
                self._zero.insert(k, gtsam.Pose2() if d == 2 else gtsam.Pose3())
                self._zero_keys.add(k)
        dim = 3 if d == 2 else 6
        cols = slice(0, 2) if d == 2 else slice(3, 6)  # translation in the tangent (Pose2 x y t, Pose3 r t)
        args: list = []
        for k, a in zip(keys, (1 / dt1, -1 / dt1 - 1 / dt2, 1 / dt2)):
            blk = np.zeros((d, dim))
            blk[:, cols] = a * np.eye(d)
            args += [k, blk]
        sigma = np.sqrt(self.cfg.motion_accel_psd_m2ps3 * (dt1 + dt2) / 3.0)
        return gtsam.LinearContainerFactor(
            gtsam.JacobianFactor(*args, np.zeros(d), gtsam.noiseModel.Isotropic.Sigma(d, sigma)), self._zero)

    def motion_factor(self, i: int):
        """Odometry between X(i-1) and X(i), or a random walk without odometry."""
        r = self.rounds
        if self.has_odometry:
            p0, p1 = r.odo_position_m[i - 1], r.odo_position_m[i]
            dist = float(np.linalg.norm(p1 - p0))
            st = self.odo_sigma_per_m * dist + self.cfg.odometry_floor_m
            sy = self.odo_sigma_yaw_per_m * dist + self.cfg.odometry_floor_rad
            a = self.pose(p0, r.odo_yaw_rad[i - 1])
            b = self.pose(p1, r.odo_yaw_rad[i])
            delta = a.between(b)
            if self.d == 2:
                return gtsam.BetweenFactorPose2(X(i - 1), X(i), delta, gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([st, st, sy])))
            return gtsam.BetweenFactorPose3(X(i - 1), X(i), delta, gtsam.noiseModel.Diagonal.Sigmas(
                np.array([1e-3, 1e-3, sy, st, st, st])))
        dt = float(r.t_s[i] - r.t_s[i - 1])
        st = self.cfg.motion_sigma_mps * dt + self.cfg.odometry_floor_m
        sy = TIGHT_SIGMA if self.constant_velocity else 1.0  # the velocity factor needs the heading held
        if self.d == 2:
            return gtsam.BetweenFactorPose2(X(i - 1), X(i), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(
                np.array([st, st, sy])))
        return gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(
            np.array([1e-3, 1e-3, sy, st, st, st])))

    def batch_graph(self, frame: State, n: int, initial: bool = False,
                    huber: bool = False) -> gtsam.NonlinearFactorGraph:
        """Every factor of rounds [0, n) and the map frame's priors at ``frame``: the batch problem.

        ``initial``, ``huber``: the arrivals' kernel as in :meth:`round_factors` (the initial windows'; the
        batch solve's detour through the Huber optimum after its first solve,
        :func:`fgslam.backend.solve.batch_refine`).
        """
        g = self.round_factors(0, n, initial=initial, huber=huber)
        g.push_back(self.frame_factors("map", frame))
        return g

    def frame_factors(self, frame: Literal["map", "odometry"], st: State) -> gtsam.NonlinearFactorGraph:
        """Priors fixing the frame, the known speakers and the latency gauge.

        ``frame = "odometry"``: X(0) fixed at its value in ``st`` (known speakers
        treated as unknown); ``"map"``: known speakers, start prior, and gauge priors
        on X(0) for whatever they leave free.
        """
        g = gtsam.NonlinearFactorGraph()
        d = self.d
        # without odometry the heading is not observed (an omnidirectional microphone): it is held at 0,
        # where the constant-velocity factor's linearisation about identity poses is exact
        x0 = self.pose(st.position_m[0], st.yaw_rad[0] if self.has_odometry else 0.0)
        if self.start_delta is not None:
            g.add(_between(X(0), S(0), self.start_delta, d, TIGHT_SIGMA))
        if frame == "odometry":
            g.add(_pose_prior(X(0), x0, d, TIGHT_SIGMA, TIGHT_SIGMA))
        else:
            for j, s in enumerate(self.ds.speakers):
                if s.position is not None:
                    g.add(point_prior(L(j), s.position, max(s.position_sigma_m, TIGHT_SIGMA)))
            if self.ds.start is not None:
                start = self.ds.start
                sigma = max(start.sigma_m, TIGHT_SIGMA)
                if self.start_delta is None:
                    # no odometry to carry the start (recording time 0) to the first pose: allow the motion
                    sigma = float(np.hypot(sigma, self.cfg.motion_sigma_mps * max(self.rounds.t_s[0], 0.0)))
                noise = gtsam.noiseModel.Isotropic.Sigma(d, sigma)
                cls = gtsam.PoseTranslationPrior2D if d == 2 else gtsam.PoseTranslationPrior3D
                g.add(cls(X(0) if self.start_delta is None else S(0), np.asarray(start.position, float), noise))
            if not self.anchors():
                cls = gtsam.PoseTranslationPrior2D if d == 2 else gtsam.PoseTranslationPrior3D
                g.add(cls(X(0), st.position_m[0].astype(float), gtsam.noiseModel.Isotropic.Sigma(d, TIGHT_SIGMA)))
            heading_free = not self.has_odometry or not self.rotation_anchored()
            if d == 2 and heading_free:
                g.add(gtsam.PoseRotationPrior2D(X(0), x0, gtsam.noiseModel.Isotropic.Sigma(1, TIGHT_SIGMA)))
            if d == 3:  # roll and pitch are never observed; yaw only where nothing else fixes it
                g.add(gtsam.PoseRotationPrior3D(X(0), x0, gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([TIGHT_SIGMA, TIGHT_SIGMA, TIGHT_SIGMA if heading_free else 10.0]))))
        for j in np.nonzero(self.latency_free)[0]:
            g.add(gtsam.PriorFactorDouble(D(j), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, self.cfg.latency_prior_m)))
        return g

    def weak_priors(self, st: State, n: int, sigma_m: float) -> gtsam.NonlinearFactorGraph:
        """Weak priors on every variable at ``st``: the fallback for an indeterminate system."""
        g = gtsam.NonlinearFactorGraph()
        for j in np.nonzero(self.active)[0]:
            g.add(point_prior(L(j), st.speakers_m[j], sigma_m))
        for i in range(n):
            g.add(_pose_prior(X(i), self.pose(st.position_m[i], st.yaw_rad[i]), self.d, sigma_m, 1.0))
            g.add(gtsam.PriorFactorDouble(B(i), float(st.bias_m[i]), gtsam.noiseModel.Isotropic.Sigma(1, 10 * sigma_m)))
        return g

    def check_solvable(self) -> None:
        """Refuse, with the reason, inputs that no initial guess can make determinate."""
        r = self.rounds
        need = self.d + 1
        if len(r) < 3:
            raise SolverError(f"dataset '{self.ds.name}': only {len(r)} round(s) with arrivals, expected at least 3")
        if not self.has_odometry and self.known.sum() < need:
            raise SolverError(
                f"dataset '{self.ds.name}': without odometry the trajectory can only be started from speakers "
                f"with known positions, and {int(self.known.sum())} are known (expected at least {need} in "
                f"{self.d}D); add odometry.csv or known speaker positions")
        if not self.active.any() or self.known.sum() + (self.active & ~self.known).sum() < 2:
            raise SolverError(f"dataset '{self.ds.name}': fewer than 2 speakers with usable arrivals (a speaker "
                              f"needs [graph] min_speaker_arrivals = {self.cfg.min_speaker_arrivals} arrivals, or "
                              "a known position)")
        if self.latency_free.any() and self.clock == "unknown" and not self.has_odometry:
            # each round's free offset and position absorb the known speakers' latencies; only the motion prior
            # and the unknown speakers are left to tell them (synthetic, 3 known speakers of 4, 30 s, seeds 1-3:
            # 4.6-8.8 m RMSE, against 7-11 cm with the latencies left at 0; docs/backend.md, "Emitter clock")
            log.warning("dataset '%s': latencies estimated with an unknown clock and no odometry are nearly "
                        "undetermined and can carry the solution metres off; set [graph] estimate_latency = false, "
                        "or give odometry or a stable clock", self.ds.name)


def _robust(kind: str, k: float, base):
    """``base`` with the robust kernel ``kind`` ("huber", "cauchy"; "none": ``base`` itself) of width ``k``."""
    if kind == "none":
        return base
    est = (gtsam.noiseModel.mEstimator.Huber.Create(k) if kind == "huber"
           else gtsam.noiseModel.mEstimator.Cauchy.Create(k))
    return gtsam.noiseModel.Robust.Create(est, base)


def position_sigma_m(pose: gtsam.Pose2 | gtsam.Pose3, cov: np.ndarray) -> list[float]:
    """Map-frame position sigmas (d,) m of a pose from its marginal covariance.

    GTSAM's pose covariances are in the pose's tangent space, whose
    translation axes are the body axes; rotated into the map frame,
    ``R Sigma_t R^T``, so the sigmas are per map axis.
    """
    if isinstance(pose, gtsam.Pose2):
        rot, cov_t = pose.rotation().matrix(), cov[:2, :2]
    else:
        rot, cov_t = pose.rotation().matrix(), cov[3:, 3:]
    return np.sqrt(np.diag(rot @ cov_t @ rot.T)).tolist()


def point_prior(key: int, p: np.ndarray, sigma: float) -> gtsam.NonlinearFactor:
    """An isotropic prior (sigma in m) on the 2D or 3D point ``key``."""
    p = np.asarray(p, float)
    noise = gtsam.noiseModel.Isotropic.Sigma(len(p), sigma)
    return gtsam.PriorFactorPoint2(key, p, noise) if len(p) == 2 else gtsam.PriorFactorPoint3(key, p, noise)


def _between(k1: int, k2: int, delta, d: int, sigma: float):
    if d == 2:
        return gtsam.BetweenFactorPose2(k1, k2, delta, gtsam.noiseModel.Isotropic.Sigma(3, sigma))
    return gtsam.BetweenFactorPose3(k1, k2, delta, gtsam.noiseModel.Isotropic.Sigma(6, sigma))


def _pose_prior(key: int, pose, d: int, sigma_m: float, sigma_rad: float):
    if d == 2:
        return gtsam.PriorFactorPose2(key, pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([sigma_m, sigma_m, sigma_rad])))
    return gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Diagonal.Sigmas(
        np.array([sigma_rad] * 3 + [sigma_m] * 3)))
