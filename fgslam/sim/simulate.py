"""``simulate``: one scenario in, one complete dataset folder out.

Truth conventions written by the simulator (all on the recording clock):

* round k is emitted at ``first_s + clock_offset_s + k * period_s * (1 + drift_ppm 1e-6)``;
  speaker j's chirp leaves it ``latency_j`` later;
* the true arrival (``groundtruth/arrivals.csv``) is the time at which the
  chirp's start, by the direct path, reaches the moving microphone:
  ``t = emit + latency_j + |x(t) - s_j| / c`` (solved by fixed-point iteration);
* ``groundtruth/simulation.toml`` keeps the scenario and the emitter truth
  (clock offset, drift, latencies) that the dataset format has no place for.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import soundfile as sf
import tomli_w
from tqdm import tqdm

from fgslam.config import to_plain
from fgslam.errors import FgslamError
from fgslam.sim.acoustics import Renderer, band_noise, image_sources, room_noise
from fgslam.sim.motion import odometry, smooth_loop, walk
from fgslam.sim.scenario import Scenario
from fgslam.tools.atomic import atomic_dir, check_new_dir
from fgslam.tools.dataset import (Arrivals, Audio, Dataset, Emission, GroundTruth, OdometryNoise, Speaker,
                                  StartPrior, Track, save_dataset)
from frontend.chirps import design_bank

log = logging.getLogger(__name__)


def bank_digest(max_speakers: int = 8) -> str:
    """Short digest of the default chirp banks for 1..``max_speakers`` speakers.

    It changes whenever the bank design does, so caches of simulated datasets
    (the benchmarks') can carry it in their path and never mix two designs.
    """
    banks = [design_bank(n) for n in range(1, max_speakers + 1)]
    return hashlib.sha1(repr(banks).encode()).hexdigest()[:8]


def place_speakers(sc: Scenario, rng: np.random.Generator) -> np.ndarray:
    """Speakers spread evenly along the walls (jittered), (J, 3) m.

    In 3D their heights alternate low and high (``speaker_heights_m``) so that the vertical is observable.
    """
    if sc.speaker_positions:
        return np.array(sc.speaker_positions, dtype=float)
    lx, ly, lz = sc.room_m
    m = sc.speaker_margin_m
    w, h = lx - 2 * m, ly - 2 * m
    perimeter = 2 * (w + h)
    step = perimeter / sc.speakers
    heights = sc.speaker_heights_m or [0.4, lz - 0.4]
    out = []
    for j in range(sc.speakers):
        s = (j + 0.5) * step + rng.uniform(-0.15, 0.15) * step
        s %= perimeter
        if s < w:
            x, y = m + s, m
        elif s < w + h:
            x, y = lx - m, m + s - w
        elif s < 2 * w + h:
            x, y = lx - m - (s - w - h), ly - m
        else:
            x, y = m, ly - m - (s - 2 * w - h)
        z = sc.height_m if sc.dimension == 2 else heights[j % len(heights)] + rng.uniform(-0.1, 0.1)
        out.append([x, y, z])
    return np.array(out)


def _mic_path(sc: Scenario, rng: np.random.Generator):
    lx, ly, lz = sc.room_m
    m = sc.path_margin_m
    if sc.dimension == 2:
        curve = smooth_loop(rng, np.array([m, m]), np.array([lx - m, ly - m]))
        curve = np.column_stack([curve, np.full(len(curve), sc.height_m)])
    else:
        curve = smooth_loop(rng, np.array([m, m, 0.8]), np.array([lx - m, ly - m, min(lz - 0.6, 2.0)]))
    return lambda t_s: walk(curve, sc.speed_mps, np.atleast_1d(t_s))


def simulate(sc: Scenario, out: str | Path, progress: bool = True) -> Path:
    """Simulate the recording of scenario ``sc`` into the new dataset folder ``out``.

    The folder is written under a temporary name and renamed when complete.

    Raises
    ------
    FgslamError
        If ``out`` exists and is not empty.
    """
    out = Path(out)
    check_new_dir(out)
    rng = np.random.default_rng(sc.seed)
    c = sc.speed_of_sound_mps
    dim = sc.dimension
    fs = sc.fs_hz
    n_samples = int(round(sc.duration_s * fs))

    # 1. room, speakers and their chirps
    speakers_m = place_speakers(sc, rng)
    chirps = design_bank(sc.speakers, tuple(sc.band_hz), sc.chirp_s, sc.taper)
    ids = [f"S{j}" for j in range(sc.speakers)]

    # 2. the microphone's path (truth)
    path = _mic_path(sc, rng)
    t_truth = np.arange(0.0, sc.duration_s, 1.0 / sc.truth_rate_hz)

    # 3. emission schedule: clock offset and drift, per-speaker latency, dropped chirps
    offset_s = sc.clock_offset_s if sc.clock_offset_s is not None else rng.uniform(-0.25, 0.25) * sc.period_s
    latency_s = rng.uniform(0, sc.latency_ms * 1e-3, size=sc.speakers)
    k = np.arange(int(np.ceil(sc.duration_s / sc.period_s)) + 1)
    emit_s = sc.first_s + offset_s + k * sc.period_s * (1 + sc.clock_drift_ppm * 1e-6)
    emitted = rng.uniform(size=(len(k), sc.speakers)) >= sc.drop_rate

    # 4. direct-path arrivals at the moving microphone (fixed point: t = e + |x(t) - s| / c)
    leave_s = emit_s[:, None] + latency_s[None, :]
    arrive_s = leave_s.copy()
    for _ in range(4):
        mic = path(arrive_s.ravel()).reshape(len(k), sc.speakers, 3)
        arrive_s = leave_s + np.linalg.norm(mic - speakers_m[None], axis=2) / c
    tail_s = sc.chirp_s + 1e-3
    complete = (emit_s >= 0) & np.all(arrive_s + tail_s <= sc.duration_s, axis=1)
    rounds = np.nonzero(complete)[0]

    # 5. audio: every chirp through the room, then in-band noise and loud out-of-band noise
    images = image_sources(sc.room_m, speakers_m, sc.rt60_s, fs, sc.max_image_order)
    centre = np.asarray(sc.room_m) / 2
    axes = [np.append(centre[:2] - s[:2], 0.0) if np.linalg.norm(centre[:2] - s[:2]) > 0 else np.array([1.0, 0, 0])
            for s in speakers_m]  # each speaker faces the room's centre, horizontally
    renderers = [Renderer(ch, im, fs, c, ax, sc.speaker_directivity) for ch, im, ax in zip(chirps, images, axes)]
    audio = np.zeros(n_samples)
    direct_power = []
    for r in tqdm(rounds, desc="simulate", unit="round", disable=not progress, leave=False):
        for j in range(sc.speakers):
            if emitted[r, j]:
                mic = path(arrive_s[r, j])[0]
                renderers[j].add(audio, leave_s[r, j], mic)
                direct_power.append(renderers[j].direct_gain(mic, speakers_m[j]) ** 2
                                    * np.mean(renderers[j].samples ** 2))
    if not direct_power:
        raise FgslamError("scenario: no chirp fits in the recording, expected duration_s > first_s + a round")
    p_sig = float(np.mean(direct_power))
    audio += band_noise(rng, n_samples, fs, tuple(sc.band_hz), p_sig / 10 ** (sc.snr_db / 10))
    audio += room_noise(rng, n_samples, fs, p_sig * 10 ** (sc.oob_noise_db / 10))
    audio *= 0.5 / np.max(np.abs(audio))

    # 6. odometry in its own frame
    odo = None
    if sc.odometry:
        t_odo = np.arange(0.0, sc.duration_s, 1.0 / sc.odometry_rate_hz)
        odo_m, yaw = odometry(rng, path(t_odo)[:, :dim] if dim == 3 else path(t_odo)[:, :2],
                              sc.odo_scale_error, sc.odo_heading_rw_rad_per_sqrt_m, sc.odo_heading_bias_rad_per_m)
        odo = Track(t_s=t_odo, position_m=odo_m, yaw_rad=yaw)

    # 7. the dataset
    rr, jj = np.nonzero(emitted[rounds])
    truth_arrivals = Arrivals(round=rounds[rr], speaker=jj, t_s=arrive_s[rounds[rr], jj])
    start_m = path(0.0)[0, :dim]
    ds = Dataset(
        name=sc.name or out.name, dimension=dim, speed_of_sound_mps=c,
        speakers=[Speaker(id=ids[j], position=speakers_m[j, :dim] if j < sc.known_speakers else None,
                          chirp=chirps[j]) for j in range(sc.speakers)],
        audio=Audio(path=Path("audio.flac"), file="audio.flac"),
        emission=Emission(period_s=sc.period_s, first_s=sc.first_s, clock="stable"),
        start=StartPrior(start_m, sc.start_prior_sigma_m) if sc.start_prior_sigma_m > 0 else None,
        odometry_noise=OdometryNoise(sigma_per_m=abs(sc.odo_scale_error) + 0.01,
                                     sigma_yaw_per_m=sc.odo_heading_bias_rad_per_m + sc.odo_heading_rw_rad_per_sqrt_m)
        if sc.odometry else None,
        odometry=odo,
        truth=GroundTruth(trajectory=Track(t_s=t_truth, position_m=path(t_truth)[:, :dim]),
                          speakers={ids[j]: speakers_m[j, :dim] for j in range(sc.speakers)},
                          arrivals=truth_arrivals),
    )
    truth_doc = {"scenario": to_plain(sc),
                 "truth": {"clock_offset_s": float(offset_s), "clock_drift_ppm": float(sc.clock_drift_ppm),
                           "first_emission_s": float(emit_s[0]),
                           "latency_s": {ids[j]: float(latency_s[j]) for j in range(sc.speakers)},
                           "speaker_xyz_m": {ids[j]: [float(x) for x in speakers_m[j]] for j in range(sc.speakers)}}}
    with atomic_dir(out) as tmp:
        ds.audio.path = tmp / "audio.flac"
        sf.write(str(ds.audio.path), audio, fs, format="FLAC", subtype=sc.subtype)
        save_dataset(ds, tmp)
        (tmp / "groundtruth" / "simulation.toml").write_text(tomli_w.dumps(truth_doc), encoding="utf-8")
    log.info("simulated %s: %.1f s, %d rounds, %d speakers, RT60 %.2f s, SNR %.0f dB",
             out, sc.duration_s, len(rounds), sc.speakers, sc.rt60_s, sc.snr_db)
    return out
