"""fgslam: acoustic SLAM from chirp arrival times.

Map loudspeakers and track one microphone with a GTSAM factor graph (batch and
iSAM2) or with the grid-map / particle-filter baseline.
"""

from fgslam.errors import FgslamError, DatasetError, ConfigError, AudioError, SolverError

__version__ = "0.1.0"
__all__ = ["FgslamError", "DatasetError", "ConfigError", "AudioError", "SolverError", "__version__"]
