"""Levenberg-Marquardt with recovery from indeterminate systems."""

from __future__ import annotations

import logging
from collections.abc import Callable

import gtsam
import numpy as np

from fgslam.errors import SolverError

log = logging.getLogger(__name__)

#: :func:`_iterate`: the largest step ratio used to estimate the distance left (a ratio near 1 is a slow crawl)
STEP_RATIO_MAX = 0.95


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
                        relative_tol: float,
                        fallback: Callable[[], gtsam.NonlinearFactorGraph] | None = None,
                        what: str = "batch solve",
                        ordering: gtsam.Ordering | None = None,
                        converged_m: float | None = None) -> tuple[gtsam.Values, dict]:
    """Optimise ``graph`` from ``values``; on an indeterminate system retry with ``fallback()`` priors added.

    ``ordering``: the elimination ordering (default: COLAMD, computed anew by every call).
    ``converged_m``: instead of the relative decrease of the cost, stop when the estimated distance to the
    optimum is below this (m or rad, largest coordinate; :func:`_iterate`).

    Returns
    -------
    result : gtsam.Values
    info : dict
        ``iterations``, ``error_initial``, ``error_final``, ``recovered`` (weak priors were needed).

    Raises
    ------
    SolverError
        When the system stays indeterminate (or the solver fails) even with the weak priors.
    """
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(1e-9)
    if ordering is not None:
        params.setOrdering(ordering)
    info = {"recovered": False}
    for attempt in range(2):
        try:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            info["error_initial"] = graph.error(values)
            result = opt.optimize() if converged_m is None else _iterate(opt, values, max_iterations, converged_m)
            info["iterations"] = opt.iterations()
            info["error_final"] = graph.error(result)
            return result, info
        except RuntimeError as exc:
            msg = " ".join(str(exc).split())
            if attempt == 1 or fallback is None:
                raise SolverError(f"{what}: the system is indeterminate even with weak priors "
                                  f"({msg[:160]}); the data do not fix every speaker and pose") from None
            log.warning("%s: %s; retrying with weak priors on every variable", what, msg[:120])
            graph = gtsam.NonlinearFactorGraph(graph)
            graph.push_back(fallback())
            info["recovered"] = True
    raise AssertionError("unreachable")


def _iterate(opt: gtsam.LevenbergMarquardtOptimizer, values: gtsam.Values, max_iterations: int,
             converged_m: float) -> gtsam.Values:
    """Iterate ``opt`` until the estimated distance to the optimum is below ``converged_m``.

    With robust kernels Gauss-Newton converges only linearly (each step
    reweights at the last iterate; the kernel's curvature is not in the
    Hessian): on the from-audio cases each step is 0.5-0.85 times the previous
    one, and the relative-decrease test (``relative_tol = 1e-3``) stopped 1-6 cm
    short of the optimum along weakly determined directions (speakers,
    latencies) while the cost changed by 0.1 %. The distance left is estimated
    from the last step ``s`` (largest change of any coordinate) as
    ``s q / (1 - q)``, ``q`` the largest ratio of consecutive steps among the
    last three (at most ``STEP_RATIO_MAX``; one ratio alone stopped a winding
    path early). Stops too when an iteration no longer lowers the cost.
    """
    prev, steps = values, []
    for _ in range(max_iterations):
        err = opt.error()
        opt.iterate()
        cur = opt.values()
        steps.append(largest_change(prev, cur))
        prev = gtsam.Values(cur)
        if not opt.error() < err:
            break
        # the ratio from the last three steps: on a winding path one ratio can be small by chance
        last = steps[-4:]
        ratios = [b / a for a, b in zip(last, last[1:]) if a > 0]
        q = min(max(ratios, default=1.0), STEP_RATIO_MAX)
        if len(ratios) >= 2 and steps[-1] < converged_m and steps[-1] * q / (1 - q) < converged_m:
            break
    else:
        log.info("LM: %d iterations without converging to %g (last step %.2g)", max_iterations, converged_m,
                 steps[-1] if steps else 0.0)
    return opt.values()


def largest_change(a: gtsam.Values, b: gtsam.Values) -> float:
    """Largest change of any coordinate from ``a`` to ``b`` (same keys), m or rad."""
    return float(np.abs(a.localCoordinates(b).vector()).max(initial=0.0))
