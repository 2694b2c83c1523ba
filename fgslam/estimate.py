"""What every backend returns: one receiver track and one speaker map."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Estimate:
    """A backend's solution, in the map frame.

    Attributes
    ----------
    t_s : ndarray, (N,)
        Pose times on the recording clock, s.
    position_m : ndarray, (N, d)
        Receiver positions, m.
    yaw_rad : ndarray, (N,), optional
        Heading of each pose (2D yaw, or yaw of a 3D pose), rad.
    speakers : dict of str to ndarray (d,)
        Estimated (or known) speaker positions, m.
    speaker_sigma_m : dict of str to ndarray (d,)
        One-sigma marginal uncertainty per axis, m, where the backend gives it.
    info : dict
        Backend-specific scalars and arrays for reports (latencies, clock drift,
        update times, iterations...). Must be JSON-serialisable.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    yaw_rad: np.ndarray | None = None
    speakers: dict[str, np.ndarray] = field(default_factory=dict)
    speaker_sigma_m: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
