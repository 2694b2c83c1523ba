"""Package exception hierarchy.

Every error a user can cause derives from :class:`FgslamError`; the command line
maps it to a one-line message and exit code 2. Messages name the file, the line
or key, and what was expected.
"""


class FgslamError(Exception):
    """Base class of all user-facing fgslam errors."""


class DatasetError(FgslamError):
    """A dataset folder, file, line or key breaks the dataset format."""


class AudioError(DatasetError):
    """The audio file cannot be read or does not fit the dataset (rate, channel, level)."""


class ConfigError(FgslamError):
    """A run or scenario configuration is malformed."""


class SolverError(FgslamError):
    """The estimation problem cannot be solved (e.g. indeterminate with the given data)."""
