"""A playback kit for a deployment: the chirp bank as audio files to play, and the recording's dataset.toml.

``fgslam chirps`` writes it. Each speaker plays its own track (or one channel of
the multichannel file), all started together; the microphone's recording, saved
into the kit folder as ``audio.flac``, makes the folder a dataset (and ``fgslam
online KIT --input DEVICE`` runs live from its dataset.toml alone).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import tomli_w

from fgslam.errors import ConfigError
from fgslam.tools.atomic import atomic_dir, check_new_dir
from fgslam.tools.dataset import Audio, Chirp, Dataset, Emission, Speaker, dataset_toml
from frontend.chirps import DEFAULT_BAND_HZ, DESIGNS, cross_talk_db, design_bank, emission_track
from frontend.config import min_period_s

log = logging.getLogger(__name__)

#: per-speaker sweep width below which reverberant rooms cost timing accuracy several-fold (docs/frontend.md,
#: "Known limits": 1.17 kHz per chirp gave 10.6 mm median error where 1.75 kHz gave 3.1-3.3 mm, RT60 0.3 s)
NARROW_CHIRP_HZ = 1500.0
PLAY_ALL = "play_all.wav"
#: a speaker id of a kit names its file play_<id>.wav: letters, digits, '_', '-', '.' (not first), and not "all"
KIT_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")
MAX_LOOP_S = 600.0  #: the files loop without a seam: ten minutes is plenty (and 8 channels stay under WAV's 4 GiB)
#: least sweep x duration of a chirp: below it the bank's chirps are hardly chirps (and N is far too large)
MIN_TIME_BANDWIDTH = 10.0

_HEADER = """\
# Written by 'fgslam chirps' for a recording that does not exist yet. Play the speakers'
# tracks together ({play_all}: one channel per speaker in the order below, best from one
# multichannel output, so that the speakers share a clock; separate players started together
# (play_<id>.wav) keep a constant offset each ([graph] estimate_latency = true) but drift apart
# at their clocks' ppm: 50 ppm is 1 m of range per minute). Record the microphone into
# audio.flac in this folder (any format soundfile reads; then change audio.file), add the
# positions you know ([[speakers]] position = [...]) and, optionally, first_s under
# [emission]; then 'fgslam run {name}'.
# Live instead: 'fgslam online {name} --input DEVICE --out DIR' (only this file is read).
# Placement: face the speakers into the room, and keep them about 1 m or more from the floor
# and the ceiling: a surface close behind or below a speaker puts its echo inside the chirp's
# main lobe (docs/frontend.md, "Known limits").
"""


@dataclass
class Kit:
    """What :func:`write_kit` wrote."""

    out: Path
    ids: list[str]
    chirps: list[Chirp]
    worst_cross_talk_db: float  #: the largest leakage of one chirp into another's matched filter
    n_periods: int


def write_kit(out: str | Path, n_speakers: int, band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
              chirp_s: float = 0.030, taper: float = 0.2, design: str = "subbands", fs_hz: int = 48000,
              period_s: float = 0.1, loop_s: float = 60.0, level: float = 0.5, dimension: int = 2,
              ids: list[str] | None = None, rt60_s: float | None = None) -> Kit:
    """Design a chirp bank and write its playback files and the dataset.toml of the recording into ``out``.

    Parameters
    ----------
    out : path
        New (or empty) folder; written atomically.
    n_speakers : int
    band_hz, chirp_s, taper, design
        As :func:`frontend.chirps.design_bank` (Hz, s).
    fs_hz : int
        Sample rate of the playback files, Hz; record at the same rate.
    period_s : float
        Emission period, s (a whole number of samples).
    loop_s : float
        Length of the playback files, s, rounded up to whole periods (they loop without a seam).
    level : float
        Peak level of each track, 0..1 of full scale.
    dimension : int
        2 or 3, for dataset.toml.
    ids : list of str, optional
        Speaker ids (default S1..Sn).
    rt60_s : float, optional
        The room's reverberation time, s, if known: a period shorter than RT60 / 2 is warned about.

    Raises
    ------
    ConfigError
        A value out of range.
    FgslamError
        ``out`` exists and is not an empty folder.
    """
    from frontend.stream import MIN_CHIRP_SAMPLES

    ids = ids or [f"S{j + 1}" for j in range(n_speakers)]
    lo, hi = band_hz
    rough_sweep_hz = (hi - lo) / max(n_speakers, 1) * (2 if design == "pairs" else 1)  # (before the guards)
    checks = [(n_speakers >= 1, "speakers", n_speakers, "at least 1"),
              (fs_hz >= 8000, "fs_hz", fs_hz, "a sample rate >= 8000 Hz"),
              (0 < lo < hi < fs_hz / 2, "band_hz", list(band_hz), f"0 < low < high < {fs_hz / 2:g} Hz (Nyquist)"),
              (math.isfinite(period_s) and period_s > 0, "period_s", period_s, "a positive period in s"),
              (0 < chirp_s and min_period_s(chirp_s) <= period_s + 1e-9, "chirp_s", chirp_s,
               f"a chirp that period_s = {period_s:g} can hold (the detector needs a period of "
               f"{min_period_s(max(chirp_s, 0.0)):.4g} s for it: frontend.config.min_period_s)"),
              (chirp_s * fs_hz >= MIN_CHIRP_SAMPLES, "chirp_s", chirp_s,
               f"at least {MIN_CHIRP_SAMPLES} samples at {fs_hz} Hz"),
              (rough_sweep_hz * chirp_s >= MIN_TIME_BANDWIDTH, "speakers", n_speakers,
               f"few enough that each chirp sweeps {MIN_TIME_BANDWIDTH:g} / chirp_s = "
               f"{MIN_TIME_BANDWIDTH / chirp_s:.0f} Hz or more (it would sweep {rough_sweep_hz:.0f} Hz)"),
              (0 <= taper <= 1, "taper", taper, "0..1"), (design in DESIGNS, "design", design, " or ".join(DESIGNS)),
              (0 < level <= 1, "level", level, "0 < level <= 1"), (dimension in (2, 3), "dimension", dimension, "2 or 3"),
              (period_s <= loop_s <= MAX_LOOP_S, "loop_s", loop_s, f"period_s = {period_s:g} .. {MAX_LOOP_S:g} s"),
              (rt60_s is None or (math.isfinite(rt60_s) and rt60_s > 0), "rt60_s", rt60_s, "a positive time in s"),
              (len(ids) == n_speakers and len(set(ids)) == n_speakers, "ids", ",".join(ids),
               f"{n_speakers} different ids"),
              (all(KIT_ID.fullmatch(i) and i != "all" for i in ids), "ids", ",".join(ids),
               "ids of letters, digits, '_', '-' and '.' (not first), at most 64 each, none 'all' (they name files)")]
    for ok, key, value, expected in checks:
        if not ok:
            raise ConfigError(f"chirps: {key} = {value!r}, expected {expected}")
    out = Path(out)
    check_new_dir(out, "a new folder for the kit")

    # 1. the bank, and how much each chirp leaks into the others' matched filters
    chirps = design_bank(n_speakers, (lo, hi), chirp_s, taper, design=design)
    xt = cross_talk_db(chirps, fs_hz)
    worst_db = float(np.max(xt[~np.eye(n_speakers, dtype=bool)], initial=-np.inf))
    # 2. the design's known weak points, said before anything is played
    sweep_hz = min(abs(c.f1_hz - c.f0_hz) for c in chirps)
    if worst_db > -20:
        log.warning("the chirps leak into each other's matched filters at %.1f dB: expect missed and false "
                    "arrivals (docs/frontend.md, 'Chirp-bank designs')", worst_db)
    if sweep_hz < NARROW_CHIRP_HZ:
        log.warning("each chirp sweeps %.0f Hz: below ~%.0f Hz echoes cost timing accuracy several-fold in "
                    "reverberant rooms; use fewer speakers or a wider band (docs/frontend.md, 'Known limits')",
                    sweep_hz, NARROW_CHIRP_HZ)
    if rt60_s is not None and period_s < rt60_s / 2:
        log.warning("period %.3g s is shorter than RT60 / 2 = %.3g s: the earlier rounds' echoes of the same "
                    "chirps will limit the timing (docs/frontend.md, 'Echoes of earlier rounds')",
                    period_s, rt60_s / 2)
    # 3. one period of every track (each chirp at its start); the files repeat it a whole number of times
    n_periods = int(np.ceil(loop_s / period_s - 1e-9))
    try:
        period = np.stack([emission_track(c, fs_hz, period_s, 1) for c in chirps], axis=1)
    except ValueError as exc:  # (a period of a fractional number of samples)
        raise ConfigError(f"chirps: {exc}") from None
    period *= level / np.max(np.abs(period), axis=0)
    # 4. the files, and the dataset.toml the recording will need
    ds = Dataset(name=out.name, dimension=dimension, speakers=[Speaker(id=i, chirp=c) for i, c in zip(ids, chirps)],
                 audio=Audio(path=Path("audio.flac"), file="audio.flac"),
                 emission=Emission(period_s=period_s, first_s=None, clock="stable"))
    with atomic_dir(out) as tmp:
        for name, block in [(PLAY_ALL, period)] + [(f"play_{sid}.wav", period[:, j]) for j, sid in enumerate(ids)]:
            with sf.SoundFile(str(tmp / name), "w", fs_hz, block.shape[1] if block.ndim == 2 else 1,
                              subtype="PCM_24") as f:
                for _ in range(n_periods):  # (a period at a time: memory of one period, however long the loop)
                    f.write(block)
        # (the folder's name in a comment: no line break may end the comment early)
        where = str(out).encode("unicode_escape").decode("ascii")
        (tmp / "dataset.toml").write_text(_HEADER.format(play_all=PLAY_ALL, name=where) + "\n"
                                          + tomli_w.dumps(dataset_toml(ds)), encoding="utf-8")
    log.info("%s: %d speakers, %d periods of %.3g s at %d Hz, worst cross-talk %.1f dB", out, n_speakers,
             n_periods, period_s, fs_hz, worst_db)
    return Kit(out, ids, chirps, worst_db, n_periods)
