"""From a dataset to the backend's measurements: per-round pseudo-ranges, pose times, odometry.

Pure numpy, no GTSAM. The round model is
``c * (t_kj - nominal_k) = |x(t_kj) - s_j| + b_k + d_j``
with ``nominal_k = first_s + k * period_s``; ``range_m`` below is the left side
(known latencies already removed). One pose per round, at the round's mean
arrival time; the microphone's motion between that time and each arrival is
taken from odometry (in the body frame, where the odometry frame's unknown
rotation does not matter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.errors import SolverError
from fgslam.tools.dataset import Dataset


@dataclass
class Rounds:
    """Measurements of the rounds that have at least one arrival.

    Attributes
    ----------
    k : ndarray, (K,) int
        Emission round numbers.
    t_s : ndarray, (K,)
        Pose time of each round (mean arrival time), recording clock, s.
    round_idx, speaker : ndarray, (M,) int
        Per arrival: index into the K rounds, index into ``ds.speakers``.
    range_m : ndarray, (M,)
        Pseudo-range ``c * (t - nominal_k - known latency)``, m.
    dt_s : ndarray, (M,)
        Arrival time minus pose time, s.
    odo_position_m : ndarray, (K, d) or None
        Odometry position at each pose time (odometry frame), m.
    odo_yaw_rad : ndarray, (K,) or None
        Odometry heading at each pose time, rad (0 where odometry has no yaw).
    sensor_offset_m : ndarray, (M, d)
        Microphone displacement from the pose time to the arrival time, in the
        body frame of the pose (zero without odometry), m.
    n_speakers : int
    dimension : int
    snr_db : ndarray, (M,) or None
        The frontend's SNR of each arrival, dB, where the arrivals carry one.
    """

    k: np.ndarray
    t_s: np.ndarray
    round_idx: np.ndarray
    speaker: np.ndarray
    range_m: np.ndarray
    dt_s: np.ndarray
    odo_position_m: np.ndarray | None
    odo_yaw_rad: np.ndarray | None
    sensor_offset_m: np.ndarray
    n_speakers: int
    dimension: int
    snr_db: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.k)


def rotation(yaw_rad: np.ndarray, dimension: int) -> np.ndarray:
    """Rotation matrices about z, (N, d, d)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    r = np.zeros((len(yaw_rad), dimension, dimension))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1] = c, -s, s, c
    if dimension == 3:
        r[:, 2, 2] = 1.0
    return r


def rotate(yaw_rad: np.ndarray, vec_m: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Each row of ``vec_m`` (N, d) rotated about z by its ``yaw_rad`` (N,): R v, or R^T v with ``inverse``.

    The same sums of products as ``einsum`` over :func:`rotation`'s matrices, the same values (a zero may
    come out as -0), without building them (the online session rotates a round's few offsets each round).
    """
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    if inverse:
        s = -s
    out = np.empty_like(vec_m, dtype=float)
    out[:, 0] = c * vec_m[:, 0] - s * vec_m[:, 1]
    out[:, 1] = s * vec_m[:, 0] + c * vec_m[:, 1]
    if vec_m.shape[1] == 3:
        out[:, 2] = vec_m[:, 2]
    return out


def interpolate_odometry(ds: Dataset, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Odometry position (N, d) and unwrapped yaw (N,) at times ``t_s`` (linear, clamped at the ends)."""
    odo = ds.odometry
    assert odo is not None
    pos = np.column_stack([np.interp(t_s, odo.t_s, odo.position_m[:, i]) for i in range(ds.dimension)])
    if odo.yaw_rad is None:
        return pos, np.zeros(len(t_s))
    yaw = odo.yaw_rad
    if len(yaw) > 1 and np.abs(np.diff(yaw)).max() >= np.pi:  # else unwrapping changes nothing (online windows)
        yaw = np.unwrap(yaw)
    return pos, np.interp(t_s, odo.t_s, yaw)


#: odometry may start or end this much inside the span of the rounds (s) before it is refused
ODOMETRY_SLACK_S = 1.0
#: the longest odometry gap interpolated over, s
ODOMETRY_GAP_S = 1.0


def _check_coverage(ds: Dataset, t_pose: np.ndarray) -> None:
    """Refuse odometry that does not cover the rounds: clamped at its ends it would stop the receiver."""
    odo = ds.odometry
    if len(odo) < 2 or odo.t_s[0] > t_pose[0] + ODOMETRY_SLACK_S or odo.t_s[-1] < t_pose[-1] - ODOMETRY_SLACK_S:
        raise SolverError(f"odometry.csv: covers {odo.t_s[0]:.2f}..{odo.t_s[-1]:.2f} s in {len(odo)} row(s), but "
                          f"the rounds span {t_pose[0]:.2f}..{t_pose[-1]:.2f} s; expected odometry over the "
                          "recording (or run without it: --set graph.use_odometry=false)")
    # the largest gap among those overlapping the rounds (one outside them does not matter)
    gaps = np.where((odo.t_s[:-1] < t_pose[-1]) & (odo.t_s[1:] > t_pose[0]), np.diff(odo.t_s), 0.0)
    i = int(np.argmax(gaps))
    if gaps[i] > ODOMETRY_GAP_S:
        # (interpolated across it in a straight line, the motion there would be made up: 85 cm RMSE for a 12 s gap)
        raise SolverError(f"odometry.csv: no rows between t = {odo.t_s[i]:.2f} and {odo.t_s[i + 1]:.2f} s (a "
                          f"{gaps[i]:.2f} s gap inside the rounds), expected rows at most {ODOMETRY_GAP_S:g} s apart "
                          "(or run without it: --set graph.use_odometry=false)")


def build_rounds(ds: Dataset, use_odometry: bool = True) -> Rounds:
    """The backend measurements of ``ds`` (its ``arrivals`` must be present).

    Raises
    ------
    SolverError
        When there are no arrivals or no emission schedule.
    """
    arr = ds.arrivals
    if arr is None or len(arr) == 0:
        raise SolverError(f"dataset '{ds.name}': no arrivals, nothing to estimate")
    if ds.emission is None:
        raise SolverError(f"dataset '{ds.name}': no [emission] table, the round model needs period_s")
    c = ds.speed_of_sound_mps
    period, first = ds.emission.period_s, ds.emission.first_s or 0.0
    step = None if (arr.round == arr.round[0]).all() else np.diff(arr.round)
    if step is None:  # one round (each call of the online session)
        k, round_idx = arr.round[:1], np.zeros(len(arr), dtype=np.int64)
    elif (step >= 0).all():  # sorted by round, as arrivals are: np.unique's result without its sort
        starts = np.concatenate([[True], step > 0])
        k, round_idx = arr.round[starts], np.cumsum(starts) - 1
    else:
        k, round_idx = np.unique(arr.round, return_inverse=True)
    counts = np.bincount(round_idx, minlength=len(k))
    t_pose = np.bincount(round_idx, weights=arr.t_s, minlength=len(k)) / counts
    latency = np.array([s.latency_s or 0.0 for s in ds.speakers])
    nominal = first + period * arr.round
    range_m = c * (arr.t_s - nominal - latency[arr.speaker])
    dt = arr.t_s - t_pose[round_idx]
    d = ds.dimension
    offset = np.zeros((len(arr), d))
    odo_pos = odo_yaw = None
    if use_odometry and ds.odometry is not None:
        _check_coverage(ds, t_pose)
        # at the pose times and the arrival times in one pass (the heading unwrapped once)
        pos, yaw = interpolate_odometry(ds, np.concatenate([t_pose, arr.t_s]))
        odo_pos, odo_yaw, p_arr = pos[:len(k)], yaw[:len(k)], pos[len(k):]
        offset = rotate(odo_yaw[round_idx], p_arr - odo_pos[round_idx], inverse=True)
    return Rounds(k=k, t_s=t_pose, round_idx=round_idx, speaker=arr.speaker.astype(np.int64), range_m=range_m,
                  dt_s=dt, odo_position_m=odo_pos, odo_yaw_rad=odo_yaw, sensor_offset_m=offset,
                  n_speakers=len(ds.speakers), dimension=d,
                  snr_db=None if arr.snr_db is None else np.asarray(arr.snr_db, float))


def subset(rounds: Rounds, n: int) -> Rounds:
    """The first ``n`` rounds of ``rounds``."""
    m = rounds.round_idx < n
    return Rounds(k=rounds.k[:n], t_s=rounds.t_s[:n], round_idx=rounds.round_idx[m], speaker=rounds.speaker[m],
                  range_m=rounds.range_m[m], dt_s=rounds.dt_s[m],
                  odo_position_m=None if rounds.odo_position_m is None else rounds.odo_position_m[:n],
                  odo_yaw_rad=None if rounds.odo_yaw_rad is None else rounds.odo_yaw_rad[:n],
                  sensor_offset_m=rounds.sensor_offset_m[m], n_speakers=rounds.n_speakers,
                  dimension=rounds.dimension, snr_db=None if rounds.snr_db is None else rounds.snr_db[m])


class Columns:
    """Arrays that only grow at their end, with room to grow: appending costs the rows appended.

    :meth:`append` returns a view of the rows so far; writes into it land in the
    buffer (the backend writes sensor offsets in place). Used for the rounds of
    the online problem and the states of the iSAM2 tracker.
    """

    def __init__(self) -> None:
        self.buf: dict[str, np.ndarray] = {}
        self.n: dict[str, int] = {}

    def holds(self, name: str, a: np.ndarray) -> bool:
        """``a`` is a view of the rows of buffer ``name`` (as :meth:`append` returned it)."""
        return name in self.buf and a.base is self.buf[name]

    def reset(self) -> None:
        """Forget every buffer: the next :meth:`append` of each takes its ``first`` over again."""
        self.buf.clear()
        self.n.clear()

    def append(self, name: str, first: np.ndarray, more: np.ndarray) -> np.ndarray:
        """``first`` (the array so far, (N, ...), taken over on the first call) followed by ``more`` (M, ...).

        Returns a view of the (N + M, ...) rows in the buffer. A view taken before
        a later call that reallocates stays on the old buffer: writes into it
        are lost, so keep only the latest.
        """
        if name not in self.buf:
            self.buf[name], self.n[name] = np.array(first), len(first)
        buf, n = self.buf[name], self.n[name]
        if n + len(more) > len(buf):  # double the room: amortised, no copy of every row each round
            grown = np.empty((max(2 * len(buf), n + len(more)),) + buf.shape[1:], buf.dtype)
            grown[:n] = buf[:n]
            self.buf[name] = buf = grown
        buf[n:n + len(more)] = more
        self.n[name] = n + len(more)
        return buf[:n + len(more)]
