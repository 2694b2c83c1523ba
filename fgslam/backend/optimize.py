"""Levenberg-Marquardt with recovery from indeterminate systems."""

from __future__ import annotations

import logging
from collections.abc import Callable

import gtsam

from fgslam.errors import SolverError

log = logging.getLogger(__name__)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
                        relative_tol: float,
                        fallback: Callable[[], gtsam.NonlinearFactorGraph] | None = None,
                        what: str = "batch solve",
                        ordering: gtsam.Ordering | None = None) -> tuple[gtsam.Values, dict]:
    """Optimise ``graph`` from ``values``; on an indeterminate system retry with ``fallback()`` priors added.

    ``ordering``: the elimination ordering (default: COLAMD, computed anew by every call).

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
            result = opt.optimize()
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
