"""Grid-map / particle-filter baseline: ring grid maps of the speakers and a particle filter on them.

Modules: :mod:`~fgslam.pf.rounds` (arrivals as pseudo-ranges and ranges),
:mod:`~fgslam.pf.gridmap` (ring log-likelihood maps, peak estimates),
:mod:`~fgslam.pf.particles` (motion, weights, resampling), :mod:`~fgslam.pf.slam`
(the composing backend :func:`run_pf`), :mod:`~fgslam.pf.plots` (``.npy`` + PNG).
"""

from fgslam.pf.slam import SECTIONS, PfConfig, build_maps, localize, problem_from_dataset, run_pf

__all__ = ["PfConfig", "SECTIONS", "run_pf", "build_maps", "localize", "problem_from_dataset"]
