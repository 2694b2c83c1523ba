"""Room simulator: pyroomacoustics image-source rooms, moving microphone, drifting odometry."""

from fgslam.sim.scenario import Scenario
from fgslam.sim.simulate import bank_digest, simulate

__all__ = ["Scenario", "bank_digest", "simulate"]
