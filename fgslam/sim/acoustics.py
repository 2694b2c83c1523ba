"""Room acoustics of the simulator: image sources (pyroomacoustics) rendered for a moving microphone.

pyroomacoustics computes each speaker's image sources and their wall damping once
(shoebox, absorption from inverse Sabine). For every round the microphone
position changes, so delays and spreading losses are recomputed in numpy:

* the direct path and the early images (order <= ``EARLY_ORDER``) are rendered
  from the analytic chirp at their exact fractional delay, so the true arrival
  time is exact to floating-point precision;
* later images are rounded to the nearest sample and convolved with the sampled
  chirp: their sub-sample placement does not matter for a reverberant tail.

Images more than ``TAIL_DB`` below the direct path (for a microphone in the
middle of the room) are dropped.

A speaker may be directional: a first-order pattern ``(1 - a) + a cos(angle)``
about its axis. Every path is weighted by the pattern at the direction in which it
*leaves* the speaker: an image's direction to the microphone, with the axes along
which it was reflected an odd number of times flipped back (``ImageSources.parity``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyroomacoustics as pra
import scipy.signal

from fgslam.errors import ConfigError
from fgslam.tools.dataset import Chirp
from frontend.chirps import lfm_at, waveform

EARLY_ORDER = 2
TAIL_DB = 50.0


@dataclass
class ImageSources:
    """Image sources of one speaker: positions (M, 3) m, amplitude damping (M,), reflection order (M,).

    ``parity`` (M, 3) is -1 along each axis in which the image is mirrored (an odd number of reflections on
    that axis's walls), +1 otherwise: the direction in which a path leaves the real speaker is its image's
    direction to the microphone times ``parity``.
    """

    position_m: np.ndarray
    damping: np.ndarray
    order: np.ndarray
    parity: np.ndarray


def image_sources(room_m: list[float], speakers_m: np.ndarray, rt60_s: float, fs_hz: int,
                  max_order: int) -> list[ImageSources]:
    """Image sources of every speaker in a shoebox room with reverberation time ``rt60_s``."""
    if rt60_s <= 0:
        return [ImageSources(s[None, :].copy(), np.ones(1), np.zeros(1, dtype=int), np.ones((1, 3)))
                for s in speakers_m]
    try:
        e_absorption, order = pra.inverse_sabine(rt60_s, room_m)
    except ValueError:
        raise ConfigError(f"scenario: rt60_s = {rt60_s!r} is too short for a {room_m} m room "
                          "(inverse Sabine needs more than full absorption); use a longer RT60 or 0") from None
    room = pra.ShoeBox(room_m, fs=fs_hz, materials=pra.Material(e_absorption),
                       max_order=min(order, max_order), air_absorption=False)
    for s in speakers_m:
        room.add_source(list(s))
    room.add_microphone(list(np.asarray(room_m) / 2))
    room.image_source_model()
    centre = np.asarray(room_m) / 2
    out = []
    for src, s in zip(room.sources, speakers_m):
        pos = src.images.T
        damping = src.damping[0]
        gain = damping / np.maximum(np.linalg.norm(pos - centre, axis=1), 0.1)
        direct = 1 / max(np.linalg.norm(s - centre), 0.1)
        keep = gain >= direct * 10 ** (-TAIL_DB / 20)
        # an image at s + 2 m L along an axis is unmirrored there (even reflections), one at -s + 2 m L mirrored
        steps = (pos - s) / (2 * np.asarray(room_m, dtype=float))
        parity = np.where(np.abs(steps - np.rint(steps)) < 1e-4, 1.0, -1.0)
        out.append(ImageSources(pos[keep], damping[keep], src.orders[keep], parity[keep]))
    return out


class Renderer:
    """Adds one speaker's chirp, heard through the room, into a recording buffer.

    ``axis`` (3,) and ``directivity`` a: the speaker radiates ``(1 - a) + a cos(angle from axis)`` (0: omni,
    0.5: cardioid); ``axis`` may be None when ``directivity`` is 0.
    """

    def __init__(self, chirp: Chirp, images: ImageSources, fs_hz: int, c_mps: float,
                 axis: np.ndarray | None = None, directivity: float = 0.0):
        self.chirp, self.fs_hz, self.c_mps = chirp, fs_hz, c_mps
        self.directivity = float(directivity)
        self.axis = None if axis is None else np.asarray(axis, dtype=float) / np.linalg.norm(axis)
        early = images.order <= EARLY_ORDER
        self.early, self.late = _subset(images, early), _subset(images, ~early)
        self.samples = waveform(chirp, fs_hz)
        self.n_chirp = len(self.samples)

    def pattern(self, images: ImageSources, mic_m: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        """The speaker's gain along each path's direction of departure, (M,)."""
        if self.directivity == 0:
            return np.ones(len(dist_m))
        cos = ((mic_m - images.position_m) * images.parity) @ self.axis / dist_m
        return (1 - self.directivity) + self.directivity * cos

    def direct_gain(self, mic_m: np.ndarray, speaker_m: np.ndarray) -> float:
        """Amplitude of the direct path at the microphone (spherical spreading, 1/(4 pi r), the pattern)."""
        dist = np.array([max(np.linalg.norm(mic_m - speaker_m), 1e-3)])
        direct = ImageSources(speaker_m[None, :], np.ones(1), np.zeros(1, dtype=int), np.ones((1, 3)))
        return float(self.pattern(direct, mic_m, dist)[0] / (4 * np.pi * dist[0]))

    def add(self, out: np.ndarray, emit_s: float, mic_m: np.ndarray) -> None:
        """Add the chirp emitted at ``emit_s`` (recording clock) as heard at ``mic_m`` into ``out``."""
        fs = self.fs_hz
        # early reflections and the direct path: analytic chirp at exact fractional delays
        dist = np.maximum(np.linalg.norm(self.early.position_m - mic_m, axis=1), 1e-3)
        start_s = emit_s + dist / self.c_mps
        gain = self.early.damping * self.pattern(self.early, mic_m, dist) / (4 * np.pi * dist)
        n0 = np.floor(start_s * fs).astype(np.int64) + 1
        idx = n0[:, None] + np.arange(self.n_chirp + 1)[None, :]
        vals = gain[:, None] * lfm_at(self.chirp, idx / fs - start_s[:, None])
        ok = (idx >= 0) & (idx < len(out))
        np.add.at(out, idx[ok], vals[ok])
        if len(self.late.damping) == 0:
            return
        # late reverberation: nearest-sample impulse train convolved with the sampled chirp
        dist = np.linalg.norm(self.late.position_m - mic_m, axis=1)
        taps = np.rint((emit_s + dist / self.c_mps) * fs).astype(np.int64)
        first = int(taps.min())
        rir = np.bincount(taps - first, weights=self.late.damping * self.pattern(self.late, mic_m, dist)
                          / (4 * np.pi * dist))
        sound = scipy.signal.oaconvolve(rir, self.samples)
        lo, hi = max(first, 0), min(first + len(sound), len(out))
        if hi > lo:
            out[lo:hi] += sound[lo - first:hi - first]


def _subset(images: ImageSources, mask: np.ndarray) -> ImageSources:
    return ImageSources(images.position_m[mask], images.damping[mask], images.order[mask], images.parity[mask])


def band_noise(rng: np.random.Generator, n: int, fs_hz: int, band_hz: tuple[float, float],
               inband_power: float) -> np.ndarray:
    """White Gaussian noise whose power inside ``band_hz`` is ``inband_power``, (n,)."""
    share = (band_hz[1] - band_hz[0]) / (fs_hz / 2)
    return rng.normal(scale=np.sqrt(inband_power / share), size=n)


def room_noise(rng: np.random.Generator, n: int, fs_hz: int, power: float, cutoff_hz: float = 8000.0) -> np.ndarray:
    """Loud out-of-band noise: low-passed noise plus mains hum and a few tones, total ``power``, (n,).

    A 12th-order Butterworth low-pass keeps its leakage into the chirp band more
    than 70 dB below its level, so it tests the frontend's pre-filter without
    changing the in-band SNR.
    """
    sos = scipy.signal.butter(12, cutoff_hz, fs=fs_hz, output="sos")
    x = scipy.signal.sosfilt(sos, rng.normal(size=n))
    t = np.arange(n) / fs_hz
    for f_hz, rel in ((100.0, 1.0), (150.0, 0.5), (1000.0, 0.3), (3150.0, 0.2)):
        x += rel * np.std(x) * np.sin(2 * np.pi * f_hz * t + rng.uniform(0, 2 * np.pi))
    return x * np.sqrt(power / np.mean(x ** 2))
