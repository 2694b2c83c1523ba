"""Audio sources and the odometry stream of the online mode.

An audio source is anything iterable over :class:`Block`\\ s of mono samples
with the index of their first sample on the recording clock. A source that
loses samples (a sound card overflow, a dropped network packet) says so by a
jump in ``start``; the loop fills the gap with silence so the arrival times
keep their clock. Three sources:

* :class:`RecordingSource` -- a dataset's recording, paced at real time
  (``speed=1``), faster (``speed=k``) or as fast as possible (``speed=None``);
* :class:`ArraySource` -- samples in memory, paced the same way (tests, other programs);
* :class:`SoundDeviceSource` -- a sound card through ``sounddevice`` (optional
  dependency, imported only when the source starts).
"""

from __future__ import annotations

import logging
import queue
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fgslam.errors import AudioError, DatasetError
from fgslam.tools.csvtable import write_table
from fgslam.tools.dataset import ARRIVALS, TOML_NAME, Audio, Dataset, Track, load_dataset

log = logging.getLogger(__name__)


class Block(NamedTuple):
    """``samples`` (n,) float64 whose first sample has index ``start`` on the recording clock."""

    start: int
    samples: np.ndarray


class AudioSource:
    """Base of the audio sources: ``fs_hz`` and iteration over :class:`Block`\\ s.

    Parameters
    ----------
    fs_hz : float
        Sample rate, Hz.
    block_size : int
        Samples per block.
    speed : float or None
        Pacing: a block is handed out when its last sample would have been
        recorded at ``speed`` times real time; None = as fast as possible.
    """

    #: what the source reads, for messages about its samples
    name = "the input"

    def __init__(self, fs_hz: float, block_size: int, speed: float | None = None):
        if block_size < 1:
            raise ValueError(f"block_size = {block_size}, expected >= 1")
        if speed is not None and not speed > 0:
            raise ValueError(f"speed = {speed!r}, expected a positive factor or None (as fast as possible)")
        self.fs_hz, self.block_size, self.speed = float(fs_hz), int(block_size), speed

    def _raw(self) -> Iterator[Block]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[Block]:
        t0 = time.perf_counter()
        for block in self._raw():
            if self.speed is not None:
                # the block exists once its last sample has been recorded
                due = t0 + (block.start + len(block.samples)) / (self.fs_hz * self.speed)
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            yield block


class RecordingSource(AudioSource):
    """A dataset's recording (:class:`~fgslam.tools.dataset.Audio`), block by block in bounded memory.

    The file is decoded in chunks of whole blocks (about ``CHUNK_SAMPLES``) and
    the chunks are cut into blocks: the same blocks as reading block by block,
    but libsndfile's per-read cost (two seeks) is paid once a chunk, not once a
    block (that was 13% of ``--speed max`` with 512-sample blocks).
    """

    #: samples decoded per file read (rounded down to whole blocks, at least one)
    CHUNK_SAMPLES = 16384

    def __init__(self, audio: Audio, block_size: int = 512, speed: float | None = None):
        super().__init__(audio.fs_hz, block_size, speed)
        self.audio = audio
        self.name = str(audio.file)

    def _raw(self) -> Iterator[Block]:
        n = self.block_size
        start = 0
        for chunk in self.audio.blocks(n * max(1, self.CHUNK_SAMPLES // n)):
            for a in range(0, len(chunk), n):
                samples = chunk[a:a + n]
                yield Block(start, samples)
                start += len(samples)


class ArraySource(AudioSource):
    """Samples in memory, (N,), as consecutive blocks."""

    def __init__(self, samples: np.ndarray, fs_hz: float, block_size: int = 512, speed: float | None = None):
        super().__init__(fs_hz, block_size, speed)
        self.samples = np.asarray(samples, dtype=np.float64)

    def _raw(self) -> Iterator[Block]:
        for start in range(0, len(self.samples), self.block_size):
            yield Block(start, self.samples[start:start + self.block_size])


class SoundDeviceSource(AudioSource):
    """Live input from a sound card (PortAudio through ``sounddevice``), until the iteration is stopped.

    Parameters
    ----------
    device : int or str or None
        sounddevice device: index, or a substring of its name; None = default input.
    fs_hz : float
        Sample rate to open the device at, Hz (the chirps are built at this rate).
    block_size : int
        Frames per callback.
    channel : int
        0-based input channel holding the microphone.
    queue_blocks : int
        Blocks buffered between the audio callback and the loop; beyond that
        blocks are dropped (and show as a gap in ``start``).

    Notes
    -----
    Sample indices come from the callback's frame count; after an input
    overflow (samples lost inside PortAudio) they are re-based on the ADC time
    stamp, so the lost span becomes a gap of the right length.
    """

    def __init__(self, device: int | str | None, fs_hz: float = 48000.0, block_size: int = 512, channel: int = 0,
                 queue_blocks: int = 64):
        super().__init__(fs_hz, block_size, None)  # the card paces itself
        self.device, self.channel, self.queue_blocks = device, int(channel), int(queue_blocks)
        self.name = f"--input {device}"
        self.dropped_blocks = 0
        self.overflows = 0

    def check(self):
        """The ``sounddevice`` module and the device's description, or ``AudioError`` (before a stream opens)."""
        try:
            import sounddevice as sd
        except (ImportError, OSError):  # OSError: the PortAudio library itself is missing
            raise AudioError("install sounddevice to use --input (pip install 'fgslam[live]')") from None
        try:
            info = sd.query_devices(self.device, "input")
        except (ValueError, sd.PortAudioError) as exc:
            raise AudioError(f"--input {self.device}: no such input device ({exc}); "
                             "list them with: python -m sounddevice") from None
        channels = int(info["max_input_channels"])
        if not 0 <= self.channel < channels:
            raise AudioError(f"--input {self.device}: channel {self.channel} asked, the device "
                             f"'{info['name']}' has {channels} input channel(s)")
        return sd, info

    def _raw(self) -> Iterator[Block]:
        sd, info = self.check()
        channels = int(info["max_input_channels"])
        q: queue.Queue = queue.Queue(maxsize=self.queue_blocks)
        clock = {"next": 0, "adc0": None}

        def callback(indata, frames, time_info, status) -> None:
            # runs in PortAudio's thread: no blocking, no logging
            adc = float(time_info.inputBufferAdcTime)
            if clock["adc0"] is None:
                clock["adc0"] = adc
            start = clock["next"]
            if status.input_overflow and adc > 0:
                self.overflows += 1
                start = max(start, int(round((adc - clock["adc0"]) * self.fs_hz)))
            clock["next"] = start + frames
            try:
                q.put_nowait(Block(start, indata[:, self.channel].astype(np.float64)))
            except queue.Full:
                self.dropped_blocks += 1

        log.info("listening on '%s' at %g Hz, channel %d of %d", info["name"], self.fs_hz, self.channel, channels)
        with sd.InputStream(device=self.device, channels=self.channel + 1, samplerate=self.fs_hz,
                            blocksize=self.block_size, dtype="float32", callback=callback):
            while True:
                try:
                    yield q.get(timeout=2.0)
                except queue.Empty:
                    raise AudioError(f"--input {self.device}: no audio for 2 s, the device stopped") from None


class OdometryStream:
    """A dataset's odometry, handed out only up to the stream time (as if it arrived in real time).

    The heading is unwrapped once over the whole track; unwrapping is causal, so
    any prefix equals the unwrapped prefix, and windows need no unwrapping again.
    """

    def __init__(self, track: Track):
        self.t_s = np.asarray(track.t_s, dtype=np.float64)
        self.position_m = np.asarray(track.position_m, dtype=np.float64)
        self.yaw_rad = None if track.yaw_rad is None else np.unwrap(track.yaw_rad)

    def until(self, t_s: float, since_s: float | None = None) -> Track | None:
        """Samples with time <= ``t_s`` (from the last one before ``since_s`` on); None when fewer than 2."""
        hi = int(np.searchsorted(self.t_s, t_s, side="right"))
        lo = 0 if since_s is None else max(0, int(np.searchsorted(self.t_s, since_s, side="right")) - 1)
        if hi - lo < 2:
            return None
        return Track(self.t_s[lo:hi], self.position_m[lo:hi], None if self.yaw_rad is None else self.yaw_rad[lo:hi])


def load_description(root: str | Path) -> Dataset:
    """A dataset folder used only for its description (chirps, schedule, speakers) for live input.

    The dataset loader wants measurements (audio, arrivals or TDOA); a folder
    for live input may have none, so its ``dataset.toml`` (without ``[audio]``)
    is validated in a scratch folder beside a one-row arrivals table (then dropped).
    """
    import tomllib

    import tomli_w

    root = Path(root)
    path = root / TOML_NAME
    if (root / ARRIVALS).is_file() or not path.is_file():
        ds = load_dataset(root)  # complete folder, or the loader's own message for a missing one
    else:
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise DatasetError(f"{path}: unreadable dataset description ({exc})") from None
        doc.pop("audio", None)
        with tempfile.TemporaryDirectory(prefix="fgslam-live-") as tmp:
            (Path(tmp) / TOML_NAME).write_text(tomli_w.dumps(doc), encoding="utf-8")
            ids = [e.get("id") for e in doc.get("speakers", []) if isinstance(e, dict) and isinstance(e.get("id"), str)]
            if ids:  # without speakers the loader's own message names the problem
                write_table(Path(tmp) / ARRIVALS, {"round": np.array([0]), "speaker": np.array(ids[:1], dtype=object),
                                                   "t_s": np.array([0.0])})
            ds = load_dataset(tmp)
        ds.root = root  # chirp files are relative to the real folder
    ds.audio = ds.arrivals = ds.tdoa = ds.odometry = None
    ds.truth.trajectory = ds.truth.arrivals = None
    if ds.emission is None:
        raise DatasetError(f"{path}: missing table [emission], required for live input")
    if any(s.chirp is None for s in ds.speakers):
        raise DatasetError(f"{path}: every [[speakers]] needs a [speakers.chirp] table for live input")
    return ds
