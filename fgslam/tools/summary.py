"""Human-readable summaries of datasets."""

from __future__ import annotations

from fgslam.tools.dataset import (ARRIVALS, GT_ARRIVALS, GT_SPEAKERS, GT_TRAJECTORY, ODOMETRY, TDOA, Dataset)


def _fmt_pos(p) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in p) + ") m"


def dataset_summary(ds: Dataset) -> str:
    """Multi-line description: duration, speakers, rounds and files present."""
    # the speed of sound matters only to arrival times (not to range differences such as UWB TDOA)
    sound = f", c = {ds.speed_of_sound_mps:g} m/s" if ds.audio is not None or ds.arrivals is not None else ""
    lines = [f"dataset   {ds.name}  ({ds.dimension}D{sound})"]
    if ds.audio is not None:
        a = ds.audio
        lines.append(f"audio     {a.file}: {a.duration_s:.2f} s at {a.fs_hz} Hz, channel {a.channel} of {a.channels}")
    if ds.emission is not None:
        e = ds.emission
        first = "unknown" if e.first_s is None else f"{e.first_s:.4f} s"
        lines.append(f"emission  every {e.period_s:g} s, first {first}, clock {e.clock}, rounds {ds.n_rounds}")
    lines.append(f"speakers  {len(ds.speakers)}")
    for s in ds.speakers:
        where = _fmt_pos(s.position) if s.position is not None else "unknown position"
        chirp = ""
        if s.chirp is not None:
            c = s.chirp
            chirp = (f"  chirp lfm {c.f0_hz:.0f}->{c.f1_hz:.0f} Hz, {c.duration_s * 1e3:g} ms" if c.kind == "lfm"
                     else f"  chirp file {c.file}")
        lat = f"  latency {s.latency_s * 1e3:g} ms" if s.latency_s is not None else ""
        lines.append(f"  {s.id:<8}{where}{lat}{chirp}")
    if ds.start is not None:
        lines.append(f"start     {_fmt_pos(ds.start.position)} +- {ds.start.sigma_m:g} m")
    files = []
    for name, obj in ((ARRIVALS, ds.arrivals), (TDOA, ds.tdoa), (ODOMETRY, ds.odometry),
                      (GT_TRAJECTORY, ds.truth.trajectory), (GT_SPEAKERS, ds.truth.speakers),
                      (GT_ARRIVALS, ds.truth.arrivals)):
        if obj is not None:
            files.append(f"  {name:<28}{len(obj)} rows")
    lines.append("files" if files else "files     (no CSV files)")
    lines.extend(files)
    return "\n".join(lines)
