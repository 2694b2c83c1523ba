"""A simulation scenario: every option of ``fgslam simulate``, typed, with defaults and units.

The same dataclass fills the command-line options (one flag per field, its help
from the field's metadata) and reads a scenario TOML file, so a scenario can be
kept and re-run.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

from fgslam.errors import ConfigError
from fgslam.tools.dataset import is_safe_name
from frontend.config import min_period_s


def _opt(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


def _list_opt(default: list, help: str):
    return field(default_factory=lambda: list(default), metadata={"help": help})


@dataclass
class Scenario:
    """Room, emitters, path, odometry and noise of one simulated recording."""

    seed: int = _opt(0, "random seed; the same seed gives the same dataset")
    name: str = _opt("", "dataset name (default: the output folder's name)")
    dimension: Literal[2, 3] = _opt(2, "2: speakers and microphone at one height, (x, y) positions; 3: (x, y, z)")
    room_m: list[float] = _list_opt([6.0, 4.5, 3.0], "room size x, y, z in m (shoebox)")
    rt60_s: float = _opt(0.3, "reverberation time RT60 in s (wall absorption from inverse Sabine); 0 = anechoic")
    max_image_order: int = _opt(40, "cap on the image-source order (the tail beyond it is dropped)")
    snr_db: float = _opt(20.0, "in-band SNR in dB: direct-path chirp power at the microphone over "
                               "noise power in the chirp band")
    oob_noise_db: float = _opt(20.0, "out-of-band room noise (below 8 kHz) level in dB relative to the "
                                     "direct-path chirp power; loud but outside the chirp band")
    fs_hz: int = _opt(48000, "sample rate of the recording in Hz")
    speakers: int = _opt(4, "number of speakers")
    speaker_positions: list[list[float]] = _list_opt([], "explicit speaker positions in m (one [x, y, z] per "
                                                          "speaker; overrides automatic placement)")
    known_speakers: int = _opt(1, "how many speakers' positions are written to dataset.toml as known "
                                  "(the first ones); they fix the map frame")
    start_prior_sigma_m: float = _opt(0.05, "sigma in m of the [start] prior written from the true start; "
                                            "0 = write no start prior")
    speaker_margin_m: float = _opt(0.3, "distance of automatically placed speakers from the walls in m")
    speaker_heights_m: list[float] = _list_opt([], "3D: heights in m that automatically placed speakers "
                                                   "alternate between, each jittered by +-0.1 m (default: 0.4 m "
                                                   "above the floor and below the ceiling; docs/frontend.md on "
                                                   "the floor's echo of a speaker near it)")
    speaker_directivity: float = _opt(0.0, "first-order pattern of every speaker, gain (1 - a) + a cos(angle "
                                           "from its axis): 0 omni, 0.5 cardioid, 1 figure-of-eight; each axis "
                                           "points horizontally at the room's centre")
    height_m: float = _opt(1.2, "height of speakers and microphone in 2D, m")
    band_hz: list[float] = _list_opt([16500.0, 23500.0], "chirp band low, high in Hz (disjoint sub-bands, "
                                                         "alternating up/down sweeps)")
    chirp_s: float = _opt(0.030, "chirp duration in s")
    taper: float = _opt(0.2, "Tukey window fraction of each chirp, 0..1")
    period_s: float = _opt(0.1, "emission period in s (all speakers emit together); at least RT60 / 2 keeps "
                                "the echoes of earlier rounds 30 dB or more below each round's (docs/frontend.md)")
    first_s: float = _opt(0.1, "nominal time of the first emission on the recording clock in s")
    duration_s: float = _opt(30.0, "length of the recording in s")
    speed_mps: float = _opt(0.5, "microphone speed along its path in m/s")
    path_margin_m: float = _opt(0.8, "distance the microphone path keeps from the walls in m")
    truth_rate_hz: float = _opt(100.0, "rate of the ground-truth trajectory in Hz")
    odometry: bool = _opt(True, "write odometry.csv (dead reckoning with drift)")
    odometry_rate_hz: float = _opt(50.0, "rate of odometry.csv in Hz")
    odo_scale_error: float = _opt(0.02, "odometry distance scale error (fraction; 0.02 = 2 %% long)")
    odo_heading_rw_rad_per_sqrt_m: float = _opt(0.01, "odometry heading random walk in rad per sqrt(m)")
    odo_heading_bias_rad_per_m: float = _opt(0.005, "odometry heading drift in rad per m travelled")
    clock_offset_s: float | None = _opt(None, "emitter clock offset in s from the nominal schedule "
                                              "(default: random within +-period/4)")
    clock_drift_ppm: float = _opt(20.0, "emitter clock drift against the recording clock in ppm")
    latency_ms: float = _opt(0.0, "per-speaker unknown output latency: uniform in 0..latency_ms ms")
    drop_rate: float = _opt(0.0, "probability that a speaker's chirp is missing in a round (0..1)")
    speed_of_sound_mps: float = _opt(343.0, "speed of sound in m/s")
    subtype: str = _opt("PCM_16", "FLAC sample format (PCM_16 or PCM_24)")

    def __post_init__(self) -> None:
        top_m = self.room_m[2] if len(self.room_m) == 3 else math.inf  # (a bad room_m is reported below)
        n_spk = max(self.speakers, 1)
        check = [
            (self.seed >= 0, "seed", "a non-negative integer"),
            (is_safe_name(self.name), "name", "a name without '/', '\\' or '..' (it names result folders)"),
            (self.dimension in (2, 3), "dimension", "2 or 3"),
            (len(self.room_m) == 3 and min(self.room_m) > 0, "room_m", "three positive sizes in m"),
            (self.rt60_s >= 0, "rt60_s", "a number >= 0"),
            (self.fs_hz >= 8000, "fs_hz", "a sample rate >= 8000 Hz"),
            (self.speakers >= 1, "speakers", "at least 1"),
            (0 <= self.known_speakers <= self.speakers, "known_speakers", f"0..{self.speakers}"),
            (len(self.band_hz) == 2 and 0 < self.band_hz[0] < self.band_hz[1] < self.fs_hz / 2, "band_hz",
             f"low < high below the Nyquist frequency {self.fs_hz / 2:g} Hz"),
            (0 < self.chirp_s and min_period_s(self.chirp_s) <= self.period_s + 1e-9, "chirp_s",
             f"a duration above 0 that period_s = {self.period_s!r} can hold (the detector needs a period of "
             f"{min_period_s(max(self.chirp_s, 0.0)):.4g} s for it: frontend.config.min_period_s)"),
            (0 <= self.taper <= 1, "taper", "a fraction in 0..1"),
            (self.period_s > 0, "period_s", "a positive period in s"),
            (self.duration_s > self.first_s + self.period_s, "duration_s", "longer than first_s + period_s"),
            (self.speed_mps >= 0, "speed_mps", "a speed >= 0"),
            (0 <= self.drop_rate < 1, "drop_rate", "a probability in 0..1, below 1 (some chirps must play)"),
            (self.latency_ms >= 0, "latency_ms", "a number >= 0"),
            (0 <= self.speaker_directivity <= 1, "speaker_directivity", "a pattern coefficient in 0..1"),
            (self.subtype in ("PCM_16", "PCM_24"), "subtype", "PCM_16 or PCM_24"),
            (self.max_image_order >= 0, "max_image_order", "an order >= 0"),
            (self.dimension == 3 or 0 < self.height_m < top_m, "height_m", f"a height inside the room (0..{top_m:g} m)"),
            (self.truth_rate_hz > 0, "truth_rate_hz", "a positive rate in Hz"),
            (self.odometry_rate_hz > 0, "odometry_rate_hz", "a positive rate in Hz"),
            (math.isfinite(self.speed_of_sound_mps) and self.speed_of_sound_mps > 0, "speed_of_sound_mps",
             "a positive speed in m/s"),
            (len(self.band_hz) != 2 or (self.band_hz[1] - self.band_hz[0]) / n_spk * self.chirp_s >= 10, "band_hz",
             f"a band that gives each of the {n_spk} chirps a sweep of 10 / chirp_s = "
             f"{10 / max(self.chirp_s, 1e-9):.0f} Hz or more (time x bandwidth >= 10)"),
            (all(min(self.room_m[:2]) > 2 * m for m in (self.path_margin_m, self.speaker_margin_m)),
             "path_margin_m", "margins that leave room inside the room"),
        ]
        for ok, key, expected in check:
            if not ok:
                raise ConfigError(f"scenario: {key} = {getattr(self, key)!r}, expected {expected}")
        if self.speaker_heights_m and (self.dimension == 2 or self.speaker_positions):
            raise ConfigError(f"scenario: speaker_heights_m = {self.speaker_heights_m!r}, expected it only in 3D "
                              "and without speaker_positions (2D speakers are at height_m; positions give z)")
        for i, h in enumerate(self.speaker_heights_m):
            if not 0.1 < h < self.room_m[2] - 0.1:
                raise ConfigError(f"scenario: speaker_heights_m[{i}] = {h!r}, expected a height 0.1 m or more "
                                  f"inside the room (0..{self.room_m[2]:g} m)")
        for i, p in enumerate(self.speaker_positions):
            if len(p) != 3 or not all(0 < x < r for x, r in zip(p, self.room_m)):
                raise ConfigError(f"scenario: speaker_positions[{i}] = {p!r}, expected [x, y, z] inside the room")
            if self.dimension == 2 and abs(p[2] - self.height_m) > 1e-9:
                # a 2D dataset has no z: the acoustics would use this one, the truth the plane's
                raise ConfigError(f"scenario: speaker_positions[{i}] = {p!r}: in 2D every speaker is at height_m = "
                                  f"{self.height_m!r}, expected z = {self.height_m!r}")
        if self.speaker_positions and len(self.speaker_positions) != self.speakers:
            raise ConfigError(f"scenario: speaker_positions has {len(self.speaker_positions)} entries, "
                              f"expected speakers = {self.speakers}")


def scenario_fields() -> list[dataclasses.Field]:
    """The scenario's fields, in declaration order (for building CLI options)."""
    return list(dataclasses.fields(Scenario))
