"""Optional live view: the track so far and the speaker map, redrawn in a matplotlib window (a listener)."""

from __future__ import annotations

import time

import numpy as np

from fgslam.tools.dataset import Dataset


class LiveView:
    """A matplotlib figure updated from :class:`~fgslam.online.run.RoundEvent`\\ s, at most every ``interval_s``.

    Shows x-y of the estimated track, the current speaker estimates, and the
    true speakers where the dataset has them (for judging, not estimating).
    """

    def __init__(self, ds: Dataset, interval_s: float = 0.5):
        import matplotlib.pyplot as plt

        self.plt = plt
        self.interval_s = interval_s
        self._next = 0.0
        self._xy: list[np.ndarray] = []
        plt.ion()
        self.fig, self.ax = plt.subplots(figsize=(6, 6))
        self.ax.set_aspect("equal")
        self.ax.set_xlabel("x (m)")
        self.ax.set_ylabel("y (m)")
        self.ax.set_title(f"fgslam online: {ds.name}")
        (self.track,) = self.ax.plot([], [], "-", lw=1, label="track")
        (self.head,) = self.ax.plot([], [], "o", label="receiver")
        (self.spk,) = self.ax.plot([], [], "^", ms=9, label="speakers")
        if ds.truth.speakers:
            true = np.array(list(ds.truth.speakers.values()))
            self.ax.plot(true[:, 0], true[:, 1], "x", color="gray", label="true speakers")
        self.ax.legend(loc="upper right", fontsize="small")

    def __call__(self, ev) -> None:
        self._xy.append(ev.pose.position_m[:2])
        now = time.perf_counter()
        if now < self._next:
            return
        self._next = now + self.interval_s
        xy = np.array(self._xy)
        self.track.set_data(xy[:, 0], xy[:, 1])
        self.head.set_data(xy[-1:, 0], xy[-1:, 1])
        spk = np.array([p[:2] for p, _ in ev.session.speakers().values()]) if ev.session.tracking else np.zeros((0, 2))
        self.spk.set_data(spk[:, 0], spk[:, 1])
        self.ax.relim()
        self.ax.autoscale_view()
        self.ax.set_title(f"round {ev.pose.round}, t {ev.pose.t_s:.1f} s, latency {ev.latency_ms:.1f} ms")
        self.fig.canvas.draw_idle()
        self.plt.pause(0.001)
