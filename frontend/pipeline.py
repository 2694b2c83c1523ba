"""Batch frontend: a recording in, per-round direct-path arrival times per speaker out.

The algorithm (one module per stage):

1. chirp bank -- each speaker's waveform from its chirp spec (:mod:`frontend.chirps`);
2. matched filter -- overlap-save, in-band, complex baseband, decimated envelope (:mod:`frontend.matched`);
3. round association -- fold to acquire the schedule, then track each speaker (:mod:`frontend.rounds`);
4. first-path picking -- earliest peak above CFAR, cross-talk and side-lobe bounds (:mod:`frontend.picking`);
5. sub-sample timing -- bias-corrected parabola on the envelope (:mod:`frontend.matched`).

Batch detection drives the streaming core (:class:`frontend.stream.StreamingDetector`)
over large blocks, so batch and streaming results are identical.
"""

from __future__ import annotations

import logging
import operator

import numpy as np
from tqdm import tqdm

from fgslam.errors import AudioError
from fgslam.tools.dataset import Arrivals, Dataset
from frontend.config import FrontendConfig
from frontend.stream import Arrival, StreamingDetector

__all__ = ["FrontendConfig", "detect", "to_arrivals"]

log = logging.getLogger(__name__)

#: peak magnitude below which a recording counts as silent (about -120 dBFS)
SILENCE_LEVEL = 1e-6


def detect(ds: Dataset, cfg: FrontendConfig | None = None, progress: bool = True) -> Arrivals:
    """Detect every speaker's direct-path arrival in every emission round of ``ds``'s recording.

    Parameters
    ----------
    ds : Dataset
        With audio, ``[emission]`` and a chirp per speaker.
    cfg : FrontendConfig, optional
    progress : bool
        Show a progress bar over the audio.

    Returns
    -------
    Arrivals
        Sorted by (round, speaker); ``snr_db`` set; ``extra`` holds ``quality`` (0..1)
        and ``first_rel_db`` (first path over the strongest peak, dB).

    Raises
    ------
    AudioError
        No audio, silent or clipped recording, or no chirp found (e.g. wrong channel).
    """
    cfg = cfg or FrontendConfig()
    if ds.audio is None:
        raise AudioError("dataset.toml: no [audio] table, expected a recording to detect arrivals in")
    audio = ds.audio
    det = StreamingDetector(ds, audio.fs_hz, cfg)
    found: list[Arrival] = []
    with tqdm(total=audio.frames, unit="sample", unit_scale=True, disable=not progress,
              desc=f"detect {audio.file}", leave=False) as bar:
        for block in audio.blocks(cfg.block_size, reuse=True):  # (push copies each block)
            try:
                found += det.push(block)
            except AudioError as exc:  # (the detector does not know the file)
                raise AudioError(f"{audio.file}: {exc}") from None
            bar.update(len(block))
    found += det.flush()
    check_recording(det, audio.file, audio.channel, audio.channels)
    if not found:
        raise AudioError(f"{audio.file}: no chirp of any speaker found in channel {audio.channel} "
                         f"(of {audio.channels}); check key 'audio.channel' and the chirp specs")
    arr = to_arrivals(found)
    log.info("%s: %d arrivals in %d rounds (%.1f %% of rounds x speakers)", audio.file, len(arr),
             len(np.unique(arr.round)),
             100.0 * len(arr) / max(1, len(ds.speakers) * (arr.round.max() - arr.round.min() + 1)))
    return arr


def check_recording(det: StreamingDetector, file: str, channel: int = 0, channels: int = 1) -> None:
    """Refuse silent and clipped recordings (one-line :class:`AudioError`)."""
    if det.peak_abs < SILENCE_LEVEL:
        raise AudioError(f"{file}: channel {channel} (of {channels}) is silent (peak {det.peak_abs:.1e}), "
                         "expected a recording of the chirps; check key 'audio.channel'")
    fraction = det.clipped / max(1, det.samples_seen)
    if fraction > det.cfg.max_clipped_fraction:
        raise AudioError(f"{file}: clipped, {100 * fraction:.2f} % of samples at full scale (more than "
                         f"{100 * det.cfg.max_clipped_fraction:g} %), expected an unclipped recording; "
                         "lower the input gain")


def to_arrivals(found: list[Arrival]) -> Arrivals:
    """Pack detector output into :class:`Arrivals`, sorted by (round, speaker)."""
    rows = sorted(found, key=operator.itemgetter(0, 1))  # (round, speaker)
    cols = dict(zip(Arrival._fields, zip(*rows))) if rows else dict.fromkeys(Arrival._fields, ())
    col = lambda name, dtype: np.array(cols[name], dtype=dtype)  # noqa: E731
    return Arrivals(round=col("round", np.int64), speaker=col("speaker", np.int64), t_s=col("t_s", np.float64),
                    snr_db=col("snr_db", np.float64),
                    extra={"quality": col("quality", np.float64), "first_rel_db": col("rel_db", np.float64)})
