"""Error metrics against ground truth: rigid alignment, trajectory and map errors."""

from __future__ import annotations

import numpy as np


def rigid_align(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation mapping ``source`` onto ``target`` (Kabsch/Umeyama, no scale).

    Parameters
    ----------
    source, target : ndarray, (N, d)
        Corresponding points, m.

    Returns
    -------
    R : ndarray, (d, d)
        Proper rotation (det = +1).
    t : ndarray, (d,)
        Translation, m; ``target ~= source @ R.T + t``.
    """
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cov = (target - mu_t).T @ (source - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = np.ones(source.shape[1])
    d[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ np.diag(d) @ vt
    return rot, mu_t - rot @ mu_s


def error_stats(err_m: np.ndarray) -> dict[str, float]:
    """RMSE, mean, median, 95th percentile and max of error norms ``err_m`` (N,), m."""
    err_m = np.asarray(err_m, dtype=float)
    return {"rmse_m": float(np.sqrt(np.mean(err_m ** 2))), "mean_m": float(np.mean(err_m)),
            "median_m": float(np.median(err_m)), "p95_m": float(np.percentile(err_m, 95)),
            "max_m": float(np.max(err_m)), "n": int(len(err_m))}


def interpolate_track(t_s: np.ndarray, track_t_s: np.ndarray, track_m: np.ndarray) -> np.ndarray:
    """Positions of a timed track at times ``t_s`` (linear interpolation per axis), (len(t_s), d)."""
    return np.column_stack([np.interp(t_s, track_t_s, track_m[:, i]) for i in range(track_m.shape[1])])


def trajectory_errors(t_s: np.ndarray, est_m: np.ndarray, truth_t_s: np.ndarray, truth_m: np.ndarray,
                      mask: np.ndarray | None = None) -> tuple[dict, tuple[np.ndarray, np.ndarray] | None]:
    """Trajectory errors, raw and after rigid alignment, and the alignment (None without overlap).

    Estimates outside the truth's time span are not scored; ``mask`` (N,) selects
    the poses to score (e.g. flight part only).
    """
    inside = (t_s >= truth_t_s[0]) & (t_s <= truth_t_s[-1])
    if mask is not None:
        inside &= mask
    t, est = t_s[inside], est_m[inside]
    if len(t) == 0:
        return {}, None
    truth = interpolate_track(t, truth_t_s, truth_m)
    rot, trans = rigid_align(est, truth)
    return ({"trajectory": error_stats(np.linalg.norm(est - truth, axis=1)),
             "trajectory_aligned": error_stats(np.linalg.norm(est @ rot.T + trans - truth, axis=1))},
            (rot, trans))


def speaker_errors(speakers_est: dict[str, np.ndarray], speakers_true: dict[str, np.ndarray],
                   known: set[str] | frozenset = frozenset(),
                   alignment: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Per-speaker position errors (m), raw and, given a trajectory alignment, aligned.

    Speakers in ``known`` (given to the solver) are listed but left out of the
    ``speaker_error`` summary, which is over mapped speakers only.
    """
    common = [s for s in speakers_est if s in speakers_true]
    out: dict = {"speakers": {s: float(np.linalg.norm(speakers_est[s] - speakers_true[s])) for s in common}}
    if alignment is not None:
        rot, trans = alignment
        out["speakers_aligned"] = {s: float(np.linalg.norm(speakers_est[s] @ rot.T + trans - speakers_true[s]))
                                   for s in common}
    mapped = [s for s in common if s not in known]
    if mapped:
        errs = np.array([out["speakers"][s] for s in mapped])
        out["speaker_error"] = {"median_m": float(np.median(errs)), "max_m": float(np.max(errs))}
    return out
