"""Stacked range-difference factor: all TDOA measurements between two trajectory knots in one factor.

A measurement ``m = |p(t) - s_b| - |p(t) - s_a| (+ bias of the pair)`` at time
``t`` in ``[t_k, t_k+1]`` is predicted from the white-noise-on-acceleration
(constant-velocity) state of the two knots: the GP posterior mean of the
position, which for WNOA is the cubic Hermite spline
``p(t) = h00 x_k + h10 dt v_k + h01 x_k+1 + h11 dt v_k+1``.

One Python :class:`gtsam.CustomFactor` per knot interval evaluates all its
measurements (~20-40) with numpy, so the Python overhead is paid once per
interval instead of once per measurement. The robust loss is applied per
measurement inside the factor (a robust noise model on a stacked factor would
down-weight the whole interval at once): the factor returns
``psi(e_i) = sign(e_i) sqrt(2 rho(e_i))`` of the whitened residual ``e_i``, so the
factor's error is exactly ``sum rho(e_i)``, with the exact Jacobian
``psi'(e_i) de_i/dx``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

#: robust losses understood by :func:`robust_psi`
LOSSES = ("cauchy", "huber", "none")


def hermite_coefficients(tau_s: np.ndarray, dt_s: float) -> np.ndarray:
    """WNOA (cubic Hermite) interpolation weights of ``x_k, v_k, x_k+1, v_k+1`` at ``tau_s`` after knot k.

    Returns
    -------
    ndarray, (N, 4)
        Weights; the velocity weights include the factor ``dt_s`` (s).
    """
    s = np.asarray(tau_s, dtype=np.float64) / dt_s
    s2, s3 = s * s, s * s * s
    return np.column_stack([2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * dt_s, -2 * s3 + 3 * s2, (s3 - s2) * dt_s])


def robust_psi(e: np.ndarray, loss: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed square root of ``2 rho(e)`` and its derivative, for whitened residuals ``e`` (N,).

    ``scale`` is the loss's threshold in units of sigma. Returns ``(psi, dpsi)``.
    """
    if loss == "none":
        return e, np.ones_like(e)
    if loss == "huber":
        a = np.abs(e)
        out = a > scale
        root = np.sqrt(np.maximum(2 * scale * a - scale * scale, 1e-300))
        psi = np.where(out, np.sign(e) * root, e)
        dpsi = np.where(out, scale / root, 1.0)
        return psi, dpsi
    if loss == "cauchy":
        u = (e / scale) ** 2
        lg = np.log1p(u)
        psi = np.sign(e) * scale * np.sqrt(lg)
        small = u < 1e-10
        ratio = np.sqrt(np.where(small, 1.0, u) / np.where(small, 1.0, lg))
        dpsi = np.where(small, 1.0, ratio) / (1.0 + u)
        return psi, dpsi
    raise ValueError(f"unknown loss '{loss}', expected one of {', '.join(LOSSES)}")


def robust_weight(e: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """IRLS weight ``rho'(e) / e`` of whitened residuals (for numpy-side solves)."""
    if loss == "huber":
        return np.minimum(1.0, scale / np.maximum(np.abs(e), 1e-12))
    if loss == "cauchy":
        return 1.0 / (1.0 + (e / scale) ** 2)
    return np.ones_like(e)


@dataclass
class IntervalMeasurements:
    """The measurements of one knot interval, ready for :func:`interval_factor`.

    Attributes
    ----------
    k : int
        Index of the first knot; the factor connects knots k and k+1.
    coef : ndarray, (n, 4)
        Hermite weights of ``x_k, v_k, x_k+1, v_k+1``.
    a, b : ndarray of int, (n,)
        Speaker indices (into the dataset's speakers) of each pair.
    m : ndarray, (n,)
        Measured range differences ``|p - s_b| - |p - s_a|``, m.
    inv_sigma : ndarray, (n,)
        1 / measurement sigma, 1/m.
    bias : ndarray of int, (n, 2)
        Indices of up to two bias variables ``B(i)`` in the measurement (-1: none);
        a pair bias uses one, per-speaker offsets use ``B(b) - B(a)``.
    bias_sign : ndarray, (n, 2)
        Sign of each bias term in the predicted measurement.
    """

    k: int
    coef: np.ndarray
    a: np.ndarray
    b: np.ndarray
    m: np.ndarray
    inv_sigma: np.ndarray
    bias: np.ndarray
    bias_sign: np.ndarray


def interval_factor(meas: IntervalMeasurements, anchors_m: np.ndarray, unknown: np.ndarray,
                    loss: str, loss_scale: float,
                    box: tuple[np.ndarray, np.ndarray, float] | None = None) -> gtsam.CustomFactor:
    """One :class:`gtsam.CustomFactor` on ``X(k), V(k), X(k+1), V(k+1)``, the unknown speakers ``L(j)``
    it sees and the biases ``B(i)`` it uses.

    Parameters
    ----------
    meas : IntervalMeasurements
    anchors_m : ndarray, (K, d)
        Known speaker positions, m (rows of unknown speakers are ignored); d = 2 or 3.
    unknown : ndarray of bool, (K,)
        Which speakers are variables ``L(j)``.
    loss, loss_scale : str, float
        Robust loss and its threshold in sigmas.
    box : (lo (d,), hi (d,), sigma_m), optional
        Soft bounds on the position of knot k: ``d`` extra rows, the excursion
        outside ``[lo, hi]`` divided by ``sigma_m`` (zero inside).
    """
    k = meas.k
    n = len(meas.m)
    anchors_m = np.asarray(anchors_m, dtype=np.float64)
    lm_ids = np.unique(np.concatenate([meas.a[unknown[meas.a]], meas.b[unknown[meas.b]]]))
    pair_ids = np.unique(meas.bias[meas.bias >= 0])
    keys = [X(k), V(k), X(k + 1), V(k + 1)] + [L(int(j)) for j in lm_ids] + [B(int(p)) for p in pair_ids]
    coef = meas.coef
    a_idx, b_idx, m, inv_sigma = meas.a, meas.b, meas.m, meas.inv_sigma
    # per-variable row masks, computed once
    lm_rows = [(int(j), a_idx == j, b_idx == j) for j in lm_ids]
    pair_rows = [(int(p), np.sum(np.where(meas.bias == p, meas.bias_sign, 0.0), axis=1)) for p in pair_ids]
    dim = anchors_m.shape[1]
    at = "atPoint3" if dim == 3 else "atPoint2"
    c0, c1, c2, c3 = (coef[:, i:i + 1].copy() for i in range(4))
    n_box = 0 if box is None else dim
    rows = n + n_box
    if box is not None:
        lo, hi, box_sigma = box

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        get = getattr(values, at)
        xk = get(X(k))
        p = c0 * xk + c1 * get(V(k)) + c2 * get(X(k + 1)) + c3 * get(V(k + 1))
        s = anchors_m
        if lm_rows:
            s = anchors_m.copy()
            for j, _, _ in lm_rows:
                s[j] = get(L(j))
        da_vec, db_vec = p - s[a_idx], p - s[b_idx]
        da = np.sqrt(np.einsum("ij,ij->i", da_vec, da_vec))
        db = np.sqrt(np.einsum("ij,ij->i", db_vec, db_vec))
        r = db - da - m
        for pid, sign in pair_rows:
            r = r + sign * values.atDouble(B(pid))
        psi, dpsi = robust_psi(r * inv_sigma, loss, loss_scale)
        out = np.empty(rows)
        out[:n] = psi
        if n_box:
            below, above = xk < lo, xk > hi
            out[n:] = (np.where(below, xk - lo, 0.0) + np.where(above, xk - hi, 0.0)) / box_sigma
        if jac is not None:
            g = (dpsi * inv_sigma)[:, None]
            ua = da_vec / np.maximum(da, 1e-9)[:, None]
            ub = db_vec / np.maximum(db, 1e-9)[:, None]
            jp = g * (ub - ua)
            blocks = [jp * c0, jp * c1, jp * c2, jp * c3]
            blocks += [g * (ua * rows_a[:, None] - ub * rows_b[:, None]) for _, rows_a, rows_b in lm_rows]
            blocks += [(g[:, 0] * sign)[:, None] for _, sign in pair_rows]
            for i, block in enumerate(blocks):
                if n_box:
                    full = np.zeros((rows, block.shape[1]))
                    full[:n] = block
                    if i == 0:
                        full[n:] = np.diag((below | above) / box_sigma)
                    block = full
                jac[i] = block
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(rows), keys, error)


def height_factor(k: int, coef: np.ndarray, range_m: np.ndarray, inv_sigma: float, offset_key: int,
                  loss: str, loss_scale: float) -> gtsam.CustomFactor:
    """Downward range samples of one knot interval: ``z(t) = range + c``, one factor on
    ``X(k), V(k), X(k+1), V(k+1)`` and the offset ``c`` (a double variable ``offset_key``).

    ``z(t)`` is the WNOA (Hermite) interpolation of the knots' last coordinate;
    ``c`` is the height of the floor plus that of the receiver above the range
    sensor's zero. The robust loss is applied per sample, as in :func:`interval_factor`.

    Parameters
    ----------
    k : int
        First knot of the interval.
    coef : ndarray, (n, 4)
        Hermite weights of the samples' times (:func:`hermite_coefficients`).
    range_m : ndarray, (n,)
        Measured ranges to the floor, m.
    inv_sigma : float
        1 / sample sigma, 1/m.
    offset_key : int
        Key of the offset ``c`` (m), a double variable shared by every sample.
    loss, loss_scale : str, float
        Robust loss (``"cauchy"``, ``"huber"``, ``"none"``) and its threshold in sigmas.

    Returns
    -------
    gtsam.CustomFactor
        ``n`` whitened, robustified residuals ``(z(t) - range - c) / sigma``.
    """
    n = len(range_m)
    c0, c1, c2, c3 = (coef[:, i:i + 1].copy() for i in range(4))
    keys = [X(k), V(k), X(k + 1), V(k + 1), offset_key]
    rng = np.asarray(range_m, dtype=np.float64)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        z = (c0[:, 0] * values.atPoint3(X(k))[2] + c1[:, 0] * values.atPoint3(V(k))[2]
             + c2[:, 0] * values.atPoint3(X(k + 1))[2] + c3[:, 0] * values.atPoint3(V(k + 1))[2])
        psi, dpsi = robust_psi((z - rng - values.atDouble(offset_key)) * inv_sigma, loss, loss_scale)
        if jac is not None:
            g = (dpsi * inv_sigma)[:, None]
            ez = np.zeros((n, 3))
            ez[:, 2] = 1.0
            for i, c in enumerate((c0, c1, c2, c3)):
                jac[i] = g * c * ez
            jac[4] = -g
        return psi

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), keys, error)


def box_factor(key: int, lo: np.ndarray, hi: np.ndarray, sigma_m: float) -> gtsam.CustomFactor:
    """Soft bounds on a point variable: its excursion outside a box, one row per axis.

    Parameters
    ----------
    key : int
        Key of a Point2/Point3 variable.
    lo, hi : ndarray, (d,)
        Box corners, m.
    sigma_m : float
        Sigma of an excursion, m (zero error inside the box).

    Returns
    -------
    gtsam.CustomFactor
        ``d`` residuals ``excursion / sigma_m``.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    at = "atPoint3" if len(lo) == 3 else "atPoint2"

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        p = getattr(values, at)(key)
        below, above = p < lo, p > hi
        if jac is not None:
            jac[0] = np.diag((below | above) / sigma_m)
        return (np.where(below, p - lo, 0.0) + np.where(above, p - hi, 0.0)) / sigma_m

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(lo)), [key], error)
