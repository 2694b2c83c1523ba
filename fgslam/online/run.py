"""The online loop: audio blocks in, a pose per completed round, the results of ``fgslam run`` at the end.

1. blocks come from an :class:`~fgslam.online.source.AudioSource`; a gap in
   their sample index (dropped blocks) is filled with silence, so times keep the recording clock;
2. the streaming frontend (:class:`frontend.stream.StreamingDetector`) turns
   them into arrivals, reported per round as soon as the round's search windows are covered;
3. each completed round goes to the :class:`~fgslam.online.session.OnlineSession`
   (batch bootstrap, then one iSAM2 update per round) and its pose to the listeners (status line);
4. at the end of the stream, or on Ctrl-C, the tail is flushed and the results
   are written like ``fgslam run`` does (atomic files), plus ``arrivals.csv``.

Latency of a round: from the moment the block that completes the round is
handed to the frontend to the moment the updated pose is out (``perf_counter``).
Its stream delay: the stream time of that block's last sample minus the end of
the round's last direct-path chirp (the frontend's look-ahead, audio seconds).
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from fgslam.backend.init import warm_up as warm_up_backend
from fgslam.config import sections_to_toml
from fgslam.errors import AudioError, DatasetError, FgslamError
from fgslam.estimate import Estimate
from fgslam.online.session import OnlineSession, PoseUpdate
from fgslam.online.source import AudioSource, Block, OdometryStream, RecordingSource
from fgslam.runner import RECORD_SECTION, load_run_config
from fgslam.tools.atomic import output_dir
from fgslam.tools.dataset import ARRIVALS, Dataset, save_arrivals
from fgslam.tools.results import scoring_mask, write_results
from frontend.pipeline import check_recording
from frontend.stream import Arrival, StreamingDetector

log = logging.getLogger(__name__)


@dataclass
class RoundEvent:
    """What a listener gets after each pose update.

    ``pose`` is the new pose; ``latency_ms`` block-in to pose-out; ``delay_s``
    the frontend's look-ahead for this round (stream seconds); ``stream_s`` the
    stream time; ``session`` the live session (for speaker estimates).
    """

    pose: PoseUpdate
    latency_ms: float
    delay_s: float
    stream_s: float
    wall_s: float
    session: OnlineSession


#: stream time between two gc.freeze() calls while streaming, s
GC_FREEZE_EVERY_S = 10.0


@dataclass
class OnlineStats:
    """Per-round measurements of one online run (rounds after the bootstrap)."""

    latency_ms: list[float] = field(default_factory=list)
    session_ms: list[float] = field(default_factory=list)  # the estimator's part of the latency
    delay_s: list[float] = field(default_factory=list)
    rss_mb: list[tuple[float, float, int]] = field(default_factory=list)  # (stream s, RSS MB, rounds)
    gaps: int = 0
    gap_samples: int = 0
    overlap_samples: int = 0
    blocks: int = 0
    stream_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False
    bootstrap_latency_ms: float | None = None

    def summary(self) -> dict:
        def stats(x: list[float], scale: float = 1.0) -> dict:
            if not x:
                return {"n": 0}
            a = np.asarray(x) * scale
            return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max()),
                    "n": len(a)}
        return {"latency_ms": stats(self.latency_ms), "session_ms": stats(self.session_ms),
                "stream_delay_ms": stats(self.delay_s, 1e3),
                "bootstrap_latency_ms": self.bootstrap_latency_ms,
                "gaps": self.gaps, "gap_samples": self.gap_samples, "overlap_samples": self.overlap_samples,
                "blocks": self.blocks, "stream_s": self.stream_s, "wall_s": self.wall_s,
                "speed_x": self.stream_s / self.wall_s if self.wall_s > 0 else None,
                "interrupted": self.interrupted, "rss_mb": self.rss_mb}


def rss_mb() -> float | None:
    """Resident memory of this process, MB (Linux ``/proc``; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


class _StopFlag:
    """SIGINT sets a flag the loop checks between blocks, so Ctrl-C never cuts an update in half."""

    def __init__(self) -> None:
        self.set = False
        self._old = None

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            def handler(signum, frame):
                if self.set:  # a second Ctrl-C: stop at once
                    raise KeyboardInterrupt
                self.set = True
            self._old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def stream_rounds(ds: Dataset, source: Iterable[Block], fs_hz: float, session: OnlineSession, sections: dict,
                  listeners: list[Callable[[RoundEvent], None]] = (), stats: OnlineStats | None = None,
                  rss_every_s: float = 30.0) -> tuple[StreamingDetector, OnlineStats]:
    """Run blocks through the frontend into ``session`` until the source ends or Ctrl-C.

    Returns
    -------
    detector : StreamingDetector
        The frontend after the flush (its counters tell silent / clipped input).
    stats : OnlineStats
    """
    stats = stats or OnlineStats()
    det = StreamingDetector(ds, fs_hz, sections["frontend"])
    det.warm_up()  # the frontend's kernels compiled (or loaded) before the stream, not during its first rounds
    warm_up_backend()  # and the backend's per-round fit (the bootstrap and every prediction)
    chirp_s = det.mf.n_chirp / fs_hz
    block_size = sections["online"].block_size
    log.info("stream open (%d-sample blocks): rounds are reported as they complete; Ctrl-C stops", block_size)
    expected = 0
    t_wall0 = time.perf_counter()
    next_rss = next_freeze = 0.0

    def feed(found: list[Arrival], t_in: float, now_s: float) -> None:
        # one session update per completed round (the frontend reports rounds in order)
        i = 0
        while i < len(found):
            j = i
            while j < len(found) and found[j].round == found[i].round:
                j += 1
            tracking = session.tracking
            t_s0 = time.perf_counter()
            pose = session.add_round(found[i:j], now_s)
            if pose is not None:
                t_out = time.perf_counter()
                latency = 1e3 * (t_out - t_in)
                delay = now_s - (max(a.t_s for a in found[i:j]) + chirp_s)
                if tracking:
                    stats.latency_ms.append(latency)
                    stats.session_ms.append(1e3 * (t_out - t_s0))
                    stats.delay_s.append(delay)
                else:
                    stats.bootstrap_latency_ms = latency
                event = RoundEvent(pose, latency, delay, now_s, t_out - t_wall0, session)
                for listener in listeners:
                    listener(event)
            i = j

    with _StopFlag() as stop:
        try:
            for block in source:
                t_in = time.perf_counter()
                stats.blocks += 1
                samples = block.samples
                # 1. keep the recording clock: silence for lost samples, drop repeated ones
                if block.start > expected:
                    gap = block.start - expected
                    stats.gaps += 1
                    stats.gap_samples += gap
                    log.warning("%d samples (%.3f s) lost before %.3f s, filled with silence", gap, gap / fs_hz,
                                block.start / fs_hz)
                    for a in range(0, gap, block_size):
                        found = det.push(np.zeros(min(block_size, gap - a)))
                        feed(found, t_in, (expected + a + min(block_size, gap - a)) / fs_hz)
                    expected = block.start
                elif block.start < expected:
                    cut = expected - block.start
                    stats.overlap_samples += min(cut, len(samples))
                    samples = samples[cut:]
                # 2. frontend, 3. session
                expected += len(samples)
                now_s = expected / fs_hz
                try:
                    found = det.push(samples)
                except AudioError as exc:  # (the detector does not know the file)
                    raise AudioError(f"{source.name}: {exc}") from None
                feed(found, t_in, now_s)
                if now_s >= next_rss:
                    stats.rss_mb.append((now_s, rss_mb() or 0.0, session.n_rounds))
                    next_rss = now_s + rss_every_s
                if now_s >= next_freeze:
                    # the objects so far out of the cyclic garbage collector's reach: its full collections walked
                    # every live object of the session and stalled a round by 50-70 ms (docs/online.md)
                    gc.freeze()
                    next_freeze = now_s + GC_FREEZE_EVERY_S
                if stop.set:
                    raise KeyboardInterrupt
        except KeyboardInterrupt:
            stats.interrupted = True
            log.warning("interrupted at %.2f s of stream; writing the results so far", expected / fs_hz)
        finally:
            gc.unfreeze()  # collectable again once the stream is over
        # 4. the tail: rounds the last samples complete
        t_in = time.perf_counter()
        feed(det.flush(), t_in, expected / fs_hz)
    stats.stream_s = expected / fs_hz
    stats.wall_s = time.perf_counter() - t_wall0
    stats.rss_mb.append((stats.stream_s, rss_mb() or 0.0, session.n_rounds))
    return det, stats


def run_online(ds: Dataset, out_dir: str | Path, config: dict | str | Path | None = None,
               source: AudioSource | None = None, speed: float | None = None, use_odometry: bool = True,
               listeners: list[Callable[[RoundEvent], None]] = ()) -> dict:
    """Play ``ds``'s recording (or ``source``) through the online estimator; write results into ``out_dir``.

    Parameters
    ----------
    ds : Dataset
        Speakers with chirps, ``[emission]``; with audio unless ``source`` is given.
    out_dir : path
        Results folder (``trajectory.tum``, ``speakers.csv``, ``metrics.json``,
        ``config.toml``, ``arrivals.csv``), written also after Ctrl-C.
    config : dict or path, optional
        Run configuration (sections of ``fgslam run`` plus ``[online]``).
    source : AudioSource, optional
        Default: the dataset's recording at ``speed``.
    speed : float or None
        Pacing of the default source: 1 = real time, None = as fast as possible.
    use_odometry : bool
        Feed the dataset's ``odometry.csv`` (up to the stream time).
    listeners : list of callables
        Called with a :class:`RoundEvent` after every pose update (status line, live view).

    Returns
    -------
    dict
        The metrics written to ``metrics.json``; ``info.online`` holds latencies,
        stream delay, speed and memory samples, ``info.online.interrupted`` tells a stopped run.
    """
    sections = load_run_config(config)
    out_dir = Path(out_dir)
    with output_dir(out_dir, ds.root):  # a failed run leaves no folder of its own behind
        if source is None:
            if ds.audio is None:
                raise DatasetError(f"{ds.name}: no [audio] recording to play; give a live source (--input)")
            source = RecordingSource(ds.audio, sections["online"].block_size, speed)
        odometry = OdometryStream(ds.odometry) if use_odometry and ds.odometry is not None and len(ds.odometry) >= 2 \
            else None
        session = OnlineSession(ds, sections, odometry)
        t0 = time.perf_counter()
        det, stats = stream_rounds(ds, source, source.fs_hz, session, sections, list(listeners))
        t_stream = time.perf_counter() - t0
        if ds.audio is not None and not stats.interrupted and stats.gaps == 0:
            check_recording(det, ds.audio.file, ds.audio.channel, ds.audio.channels)
        # the final estimate (final iSAM2 iterations, marginals)
        t1 = time.perf_counter()
        error = None
        try:
            est = session.estimate()
        except FgslamError as exc:
            if not stats.interrupted:
                raise  # an unsolvable stream is an error, as in fgslam run; only Ctrl-C writes what there is
            error = str(exc)
            log.warning("no estimate: %s", error)
            est = Estimate(t_s=np.zeros(0), position_m=np.zeros((0, ds.dimension)), yaw_rad=np.zeros(0))
        runtime = {"stream": t_stream, "final": time.perf_counter() - t1, "total": time.perf_counter() - t0}
        est.info["online"] = stats.summary()
        if error:
            est.info["error"] = error
        if session.found:
            save_arrivals(session.arrivals(), ds.speaker_ids, out_dir / ARRIVALS)
        effective = {RECORD_SECTION: {"backend": "online", "dataset": str(ds.root or ds.name),
                                      "speed": "max" if speed is None else float(speed),
                                      "odometry": odometry is not None},
                     **sections}
        mask = scoring_mask(ds, est.t_s) if len(est.t_s) else None
        return write_results(out_dir, ds, est, sections_to_toml(effective), runtime, metrics_mask=mask)


class StatusLine:
    """One updating line on a terminal: round, position, speakers with sigma, latency (a listener).

    Parameters
    ----------
    stream : text stream
        Default ``sys.stderr``.
    interval_s : float
        Redraw at most this often (wall clock).
    sigma_interval_s : float
        Refresh the speaker sigmas (iSAM2 marginals, the costly part) at most this often.
    """

    def __init__(self, stream: TextIO | None = None, interval_s: float = 0.25, sigma_interval_s: float = 2.0):
        self.stream = stream or sys.stderr
        self.interval_s, self.sigma_interval_s = interval_s, sigma_interval_s
        self._next = 0.0
        self._next_sigma = 0.0
        self._sigma: dict[str, np.ndarray | None] = {}
        self._width = 0
        self.lines = 0

    def __call__(self, ev: RoundEvent) -> None:
        now = time.perf_counter()
        if now < self._next:
            return
        self._next = now + self.interval_s
        want_sigma = now >= self._next_sigma
        if want_sigma:
            self._next_sigma = now + self.sigma_interval_s
        spk = ev.session.speakers(sigma=want_sigma)
        if want_sigma:
            self._sigma = {k: s for k, (_, s) in spk.items()}
        self.write(format_status(ev, {k: (p, self._sigma.get(k)) for k, (p, _) in spk.items()}))

    def write(self, text: str) -> None:
        pad = max(0, self._width - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._width = len(text)
        self.lines += 1

    def close(self) -> None:
        if self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def format_status(ev: RoundEvent, speakers: dict[str, tuple[np.ndarray, np.ndarray | None]]) -> str:
    """``round 412 t 41.3 s  x (1.234, 2.345)  S1 (0.12, 3.40)±0.004 ...  latency 3.1 ms  52x``."""
    fmt = lambda p: "(" + ", ".join(f"{v:.3f}" for v in p) + ")"  # noqa: E731
    parts = [f"round {ev.pose.round}", f"t {ev.pose.t_s:.1f} s", f"x {fmt(ev.pose.position_m)} m"]
    for sid, (p, s) in speakers.items():
        parts.append(f"{sid} {fmt(p)}" + (f"±{float(np.max(s)):.3f}" if s is not None else ""))
    parts.append(f"latency {ev.latency_ms:.1f} ms")
    if ev.wall_s > 0:
        parts.append(f"{ev.stream_s / ev.wall_s:.1f}x")
    return "  ".join(parts)
