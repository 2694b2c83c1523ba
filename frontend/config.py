"""The ``[frontend]`` configuration section (defaults in code)."""

from __future__ import annotations

from dataclasses import dataclass

from fgslam.config import check_ranges
from fgslam.errors import ConfigError


@dataclass
class FrontendConfig:
    """Parameters of the audio frontend; times in s, levels in dB."""

    #: overlap-save FFT length, samples (a fast length >= 2 chirp lengths); the streaming detector does not
    #: wait for a full segment (it correlates the partial one), so this sets speed, not latency
    nfft: int = 8192
    #: decimated baseband rate over the widest chirp band (the decimation D is the largest power of two
    #: that keeps it): 3 since 13 Dec 2026 (4 before), so the 4-speaker 30 ms bank (1.96 kHz in band) is
    #: decimated by 8, not 4: batch 190-223x -> 248-270x, the same accuracy (docs/frontend.md, "Chirp length")
    oversample: float = 3.0
    #: matched filter weighted by (share of the bin's chirp power that is this speaker's) ** this; 0 = plain
    crosstalk_weight: float = 1.0
    #: refine the first path by a joint fit of it and its strongest later neighbours (reflections)
    multipath_fit: bool = True
    #: paths in that fit, the first path included
    multipath_max_paths: int = 4
    #: a later path (or a neighbour's cross-talk) whose side-lobe power at the first path is this far
    #: below it is left out of the fit (cancellation), dB
    negligible_db: float = -60.0
    #: rounds of subtracting the neighbouring speakers' fitted paths from each filter output and fitting
    #: again (0 = off)
    crosstalk_iterations: int = 1
    #: final first-path delay from a fit to the rising half of its main lobe (against unresolved echoes)
    leading_edge: bool = False
    #: resolve a reflection inside the first path's main lobe when two paths explain this much more
    #: power than one, in units of the noise power (dB); None = off
    split_gain_db: float | None = None
    #: CFAR: a peak must exceed the noise-floor median by this much (matched-filter output power)
    threshold_db: float = 13.0
    #: the noise floor is the median envelope power over this span before a search window
    floor_window_s: float = 0.020
    #: CFAR bound near a tracked speaker's predicted arrival (track-before-detect)
    track_threshold_db: float = 9.0
    #: half width of that expected region
    track_halfwidth_s: float = 0.0005
    #: a pick later than the prediction by more than this (+ growth per missed round) is an echo: dropped
    late_gate_s: float = 0.001
    late_gate_growth_s: float = 0.0003
    #: a pick earlier than the track by more than the late gate moves the track at once when this much
    #: over the blind threshold, else only when confirmed by a consistent early pick within this many rounds
    #: (0 = always at once: confirmation lost more echo-locked rounds than it saved false jumps, see
    #: docs/frontend.md)
    jump_extra_db: float = 0.0
    jump_confirm_rounds: int = 4
    #: ... and never (however consistent) when its pick is less than this over the cross-talk bound (the
    #: other speakers' leakage + ``crosstalk_margin_db``): a neighbouring band's speaker arriving within a
    #: chirp pulled tracks early, and the true arrivals that followed were dropped as late
    jump_crosstalk_db: float = 10.0
    #: the direct path is searched this long before the strongest peak of a window
    first_path_window_s: float = 0.010
    #: ... and may be this much weaker than the strongest peak
    first_path_rel_db: float = 15.0
    #: earlier peaks are looked for after removing this many strongest paths (CLEAN; 0 = off) ...
    clean_paths: int = 3
    #: ... and must then exceed the removed paths' raw side-lobe envelope by this much (negative)
    clean_margin_db: float = -6.0
    #: without CLEAN, an earlier peak must exceed a later, stronger peak's side lobe by this much
    sidelobe_margin_db: float = 6.0
    #: a peak must exceed the other speakers' measured cross-talk by this much
    crosstalk_margin_db: float = 6.0
    #: half width of a tracked speaker's search window
    search_half_width_s: float = 0.008
    #: window widening per missed round
    search_growth_s: float = 0.002
    #: a round is processed once the envelope covers this long after each speaker's predicted arrival
    #: (i.e. this much audio after the end of its chirp: its main lobe, the late gate and the nearest
    #: reflections for the multi-path fit); a speaker missed last round (or untracked) waits for its whole
    #: search window plus a chirp length, as does every speaker with a value over ~20 ms (e.g. 1.0).
    #: Sets the streaming latency (see docs/frontend.md, accuracy against this tail)
    lookahead_s: float = 0.004
    #: all arrivals of one round lie within this span (room diagonal / c + latencies); capped at 0.45 period
    max_spread_s: float = 0.060
    #: periods folded to acquire the schedule
    acquisition_periods: int = 4
    #: the folded envelope's peak must exceed its median by this much
    acquisition_threshold_db: float = 10.0
    #: extra CFAR margin when (re)acquiring one speaker in a wide window
    reacquire_extra_db: float = 3.0
    #: a tracked speaker missed this many rounds in a row is searched widely again
    lost_after_rounds: int = 8
    #: alpha-beta tracker gains (arrival time, per-round rate)
    alpha: float = 0.7
    beta: float = 0.3
    #: fastest receiver (or speaker) motion; bounds a track's change of arrival time per round
    max_speed_mps: float = 2.0
    #: samples at or above this magnitude (full scale 1) count as clipped
    clip_level: float = 0.999
    #: refuse recordings with more clipped samples than this fraction
    max_clipped_fraction: float = 0.001
    #: samples read per block in batch mode
    block_size: int = 1 << 16

    def __post_init__(self) -> None:
        # times and speeds that must be positive, counts that must be at least 1 (or 0 where 0 means off)
        check_ranges("frontend", self,
                     positive=("floor_window_s", "track_halfwidth_s", "late_gate_s", "first_path_window_s",
                               "search_half_width_s", "max_spread_s", "max_speed_mps", "clip_level"),
                     non_negative=("late_gate_growth_s", "search_growth_s", "crosstalk_weight"),
                     at_least=(("multipath_max_paths", 1), ("acquisition_periods", 1), ("lost_after_rounds", 1),
                               ("jump_confirm_rounds", 0), ("crosstalk_iterations", 0), ("clean_paths", 0),
                               ("nfft", 256), ("block_size", 64)))
        if not 0 < self.alpha <= 1:
            raise ConfigError(f"[frontend] alpha = {self.alpha!r}, expected a number in (0, 1]")
        for name in ("beta", "max_clipped_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"[frontend] {name} = {getattr(self, name)!r}, expected a number in [0, 1]")
        if not self.oversample >= 1.0:
            raise ConfigError(f"[frontend] oversample = {self.oversample!r}, expected >= 1 (the decimated "
                              "baseband rate over the widest chirp band)")
        if not self.lookahead_s >= 0:
            raise ConfigError(f"[frontend] lookahead_s = {self.lookahead_s!r}, expected >= 0 s "
                              "(a value over ~20 ms waits for whole search windows)")


def min_period_s(chirp_s: float, cfg: FrontendConfig | None = None) -> float:
    """The shortest emission period the detector works with for chirps of ``chirp_s`` (s).

    Twice the chirp (a round's segment holds its chirps and what follows them; a chirp of 0.09 s
    among 0.01 s ones crashed at a 0.12 s period), and the chirp plus the windows before each
    arrival (``floor_window_s`` + ``first_path_window_s``): 10 ms chirps at a 0.02 / 0.03 / 0.04 /
    0.05 s period gave 22 / 57 / 97 / 100 % detection (4 speakers, RT60 0.3 s, 14 Dec 2026), and
    periods of about a chirp left the detector stuck in acquisition.
    """
    cfg = cfg or FrontendConfig()
    return max(2 * chirp_s, chirp_s + cfg.floor_window_s + cfg.first_path_window_s)
