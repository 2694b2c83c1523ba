"""The dataset format (version 1): typed in-memory dataset, validating loader, atomic writer.

See ``docs/dataset-format.md`` for the layout. Loading validates everything it
reads; every problem is a :class:`~fgslam.errors.DatasetError` whose message
names the file, the line or key, and what was expected.
"""

from __future__ import annotations

import copy
import math
import re
import shutil
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.ndimage
import soundfile as sf
import tomli_w

from fgslam.errors import AudioError, DatasetError
from fgslam.tools.atomic import write_text
from fgslam.tools.csvtable import FLOAT, INT, STR, Table, read_table, write_table

FORMAT = "fgslam-dataset"
VERSION = 1
DEFAULT_SPEED_OF_SOUND_MPS = 343.0
CLOCKS = ("stable", "unknown")
CHIRP_KINDS = ("lfm", "file")
AXES = ("x_m", "y_m", "z_m")

ARRIVALS = "arrivals.csv"
TDOA = "tdoa.csv"
ODOMETRY = "odometry.csv"
GT_TRAJECTORY = "groundtruth/trajectory.csv"
GT_SPEAKERS = "groundtruth/speakers.csv"
GT_ARRIVALS = "groundtruth/arrivals.csv"
TOML_NAME = "dataset.toml"


# --------------------------------------------------------------------------- types
@dataclass
class Chirp:
    """The waveform one speaker plays each round.

    ``kind = "lfm"``: a linear sweep from ``f0_hz`` to ``f1_hz`` over ``duration_s``
    with a Tukey window of fraction ``taper``. ``kind = "file"``: the mono
    waveform in ``file`` (relative to the dataset folder), at the recording's rate.
    """

    kind: str = "lfm"
    f0_hz: float = 17000.0
    f1_hz: float = 18500.0
    duration_s: float = 0.010
    taper: float = 0.2
    amplitude: float = 1.0
    file: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Speaker:
    """One emitter. ``position`` is None when unknown (to be mapped)."""

    id: str
    position: np.ndarray | None = None
    position_sigma_m: float = 0.0
    latency_s: float | None = None
    chirp: Chirp | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Emission:
    """All speakers emit together every ``period_s``; ``first_s`` is a rough start."""

    period_s: float
    first_s: float | None = None
    clock: str = "stable"
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class StartPrior:
    """Prior on the first receiver position (map frame)."""

    position: np.ndarray
    sigma_m: float


@dataclass
class OdometryNoise:
    """Noise description of ``odometry.csv``; None where not given."""

    sigma_per_m: float | None = None
    sigma_yaw_per_m: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def check_finite(samples: np.ndarray, first: int = 0, fs_hz: float | None = None, name: str | None = None) -> None:
    """``AudioError`` naming the first NaN or inf of ``samples`` (N,): its index ``first + i``, its time where
    ``fs_hz`` is given, and the file ``name`` where given; nothing when every sample is finite."""
    bad = ~np.isfinite(samples)
    if bad.any():
        i = int(np.argmax(bad))
        at = f"sample {first + i}" + ("" if fs_hz is None else f" ({(first + i) / fs_hz:.3f} s)")
        raise AudioError(("" if name is None else f"{name}: ") + f"{at} is {samples[i]}, expected finite audio samples")


@dataclass
class Audio:
    """Lazy access to one channel of the microphone recording.

    Nothing is read until asked; :meth:`blocks` reads a long file in bounded memory.
    """

    path: Path
    channel: int = 0
    file: str = "audio.flac"

    @property
    def fs_hz(self) -> int:
        return int(self._info().samplerate)

    @property
    def frames(self) -> int:
        return int(self._info().frames)

    @property
    def channels(self) -> int:
        return int(self._info().channels)

    @property
    def duration_s(self) -> float:
        return self.frames / self.fs_hz

    def _info(self):
        if not hasattr(self, "_cached_info"):
            try:
                self._cached_info = sf.info(str(self.path))
            except (sf.LibsndfileError, RuntimeError, OSError) as exc:
                raise AudioError(f"{self.file}: unreadable audio ({_one_line(exc)}), "
                                 "expected a file soundfile can read (WAV, FLAC, OGG, ...)") from None
        return self._cached_info

    def read(self, start: int = 0, frames: int = -1) -> np.ndarray:
        """Read ``frames`` samples of the microphone channel from sample ``start``.

        Returns
        -------
        ndarray, (frames,) float64
        """
        try:
            data = sf.read(str(self.path), start=start, frames=frames, dtype="float64", always_2d=True)[0]
        except (sf.LibsndfileError, RuntimeError, OSError) as exc:
            raise self._unreadable(exc) from None
        return data[:, self.channel]

    def blocks(self, blocksize: int, start: int = 0, reuse: bool = False) -> Iterator[np.ndarray]:
        """Yield consecutive blocks of ``blocksize`` samples (the last may be shorter).

        ``reuse``: every block is a view of one buffer that the next block overwrites (no copy
        per block), for a caller that is done with a block when it asks for the next one.
        """
        out = np.empty((blocksize, self.channels)) if reuse else None
        try:
            for block in sf.blocks(str(self.path), blocksize=None if reuse else blocksize, start=start,
                                   dtype="float64", always_2d=True, out=out):
                yield block[:, self.channel]
        except (sf.LibsndfileError, RuntimeError) as exc:
            raise self._unreadable(exc) from None

    def _unreadable(self, exc: Exception) -> AudioError:
        return AudioError(f"{self.file}: unreadable audio ({_one_line(exc)}), expected a complete audio file "
                          "(truncated or corrupt?)")


@dataclass
class Arrivals:
    """Per-round arrival times. ``speaker`` indexes :attr:`Dataset.speakers`.

    All arrays are (N,), sorted by (round, speaker).
    """

    round: np.ndarray
    speaker: np.ndarray
    t_s: np.ndarray
    snr_db: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class Tdoa:
    """Pairwise range differences: ``range_diff_m = |p - s_b| - |p - s_a|``. (N,) each."""

    t_s: np.ndarray
    speaker_a: np.ndarray
    speaker_b: np.ndarray
    range_diff_m: np.ndarray
    sigma_m: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class Track:
    """Timed positions: ``t_s`` (N,), ``position_m`` (N, dimension), optional ``yaw_rad`` (N,)."""

    t_s: np.ndarray
    position_m: np.ndarray
    yaw_rad: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class GroundTruth:
    """Truth for scoring only; never read by an estimator."""

    trajectory: Track | None = None
    speakers: dict[str, np.ndarray] | None = None
    arrivals: Arrivals | None = None


@dataclass
class Dataset:
    """One dataset folder in memory."""

    name: str
    dimension: int
    speakers: list[Speaker]
    speed_of_sound_mps: float = DEFAULT_SPEED_OF_SOUND_MPS
    audio: Audio | None = None
    emission: Emission | None = None
    start: StartPrior | None = None
    odometry_noise: OdometryNoise | None = None
    arrivals: Arrivals | None = None
    tdoa: Tdoa | None = None
    odometry: Track | None = None
    truth: GroundTruth = field(default_factory=GroundTruth)
    root: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def speaker_ids(self) -> list[str]:
        return [s.id for s in self.speakers]

    def speaker_index(self, speaker_id: str) -> int:
        """Index of ``speaker_id`` in :attr:`speakers`."""
        return self.speaker_ids.index(speaker_id)

    @property
    def n_rounds(self) -> int | None:
        """Number of emission rounds the recording covers (from audio or arrivals)."""
        if self.emission is not None and self.audio is not None:
            first = self.emission.first_s or 0.0
            return max(0, int(math.floor((self.audio.duration_s - first) / self.emission.period_s)) + 1)
        if self.arrivals is not None and len(self.arrivals):
            return int(self.arrivals.round.max()) + 1
        return None


# --------------------------------------------------------------------------- loading
_TOP_KEYS = {"format", "version", "name", "dimension", "speed_of_sound_mps", "audio", "emission",
             "speakers", "start", "odometry"}


#: a speaker id is any text (the format: "unique text id") that a CSV row can hold as it is: no comma, quote,
#: control character or outer blank, and no '#' first (a comment line); it names no file as it is (file_stem)
SPEAKER_ID = re.compile(r"(?!#)[^,\"\x00-\x1f\x7f]+")


def file_stem(speaker_id: str, index: int) -> str:
    """A file name stem for a speaker's files: its id where that is a safe name, else a safe variant ending in
    ``index`` (a number unique among the files written together): ids are text, and a file name must not climb
    out of its folder."""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", speaker_id)[:64].lstrip(".")
    return speaker_id if safe == speaker_id and safe else f"{safe or 'speaker'}_{index}"


def input_files(ds: Dataset) -> set[Path]:
    """The files of ``ds`` that a run reads (resolved paths): a run must not write over any of them."""
    names = [TOML_NAME, TDOA, ODOMETRY, GT_TRAJECTORY, GT_SPEAKERS, GT_ARRIVALS]
    names += [str(ds.audio.file)] if ds.audio is not None else []
    names += [str(s.chirp.file) for s in ds.speakers if s.chirp is not None and s.chirp.kind == "file"]
    return {(ds.root / n).resolve() for n in names}


def is_safe_name(name: str) -> bool:
    """True when ``name`` can name a results folder: no path separators, no '..', no outer blanks."""
    return not any(bad in name for bad in ("/", "\\", "..")) and name.strip() == name


def load_dataset(root: str | Path) -> Dataset:
    """Load and validate the dataset folder ``root``.

    Raises
    ------
    DatasetError
        For any departure from the format, naming the file, line or key.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder, expected a dataset folder holding {TOML_NAME}")
    toml_path = root / TOML_NAME
    if not toml_path.is_file():
        raise DatasetError(f"{TOML_NAME}: not found in {root}, expected the dataset description")
    try:
        doc = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise DatasetError(f"{TOML_NAME}: malformed TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{TOML_NAME}: cannot read ({_one_line(exc)})") from None
    k = _Keys(doc, TOML_NAME)

    fmt = k.get("format", str)
    if fmt != FORMAT:
        raise DatasetError(f"{TOML_NAME}: key 'format' = '{fmt}', expected '{FORMAT}'")
    version = k.get("version", int)
    if version > VERSION:
        raise DatasetError(f"{TOML_NAME}: key 'version' = {version} is newer than this fgslam reads "
                           f"(up to {VERSION}); upgrade fgslam")
    if version < 1:
        raise DatasetError(f"{TOML_NAME}: key 'version' = {version}, expected 1")
    dimension = k.get("dimension", int)
    if dimension not in (2, 3):
        raise DatasetError(f"{TOML_NAME}: key 'dimension' = {dimension}, expected 2 or 3")
    name = k.get("name", str, default=root.resolve().name)
    if not name or not is_safe_name(name):
        raise DatasetError(f"{TOML_NAME}: key 'name' = {name!r}, expected a name without '/', '\\', '..' "
                           "or outer blanks (it names result folders)")
    ds = Dataset(
        name=name,
        dimension=dimension,
        speakers=[],
        speed_of_sound_mps=k.positive("speed_of_sound_mps", default=DEFAULT_SPEED_OF_SOUND_MPS),
        root=root,
        extra={key: v for key, v in doc.items() if key not in _TOP_KEYS},
    )
    ds.speakers = _load_speakers(k, dimension)

    if "audio" in doc:
        a = k.table("audio")
        audio_file = a.get("file", str)
        if not audio_file.strip():
            raise DatasetError(f"{TOML_NAME}: key 'audio.file' is empty, expected the recording's file name")
        ds.audio = Audio(path=root / audio_file, channel=a.get("channel", int, default=0), file=audio_file)
        if ds.audio.channel < 0:
            raise DatasetError(f"{TOML_NAME}: key 'audio.channel' = {ds.audio.channel}, "
                               "expected a 0-based channel number")
    if "emission" in doc:
        e = k.table("emission")
        clock = e.get("clock", str, default="stable")
        if clock not in CLOCKS:
            raise DatasetError(f"{TOML_NAME}: key 'emission.clock' = '{clock}', expected one of "
                               + ", ".join(f"'{c}'" for c in CLOCKS))
        first = e.get("first_s", float, default=None)
        ds.emission = Emission(period_s=e.positive("period_s"), first_s=first, clock=clock,
                               extra=e.rest({"period_s", "first_s", "clock"}))
    if "start" in doc:
        s = k.table("start")
        ds.start = StartPrior(position=s.vector("position", dimension), sigma_m=s.non_negative("sigma_m"))
    if "odometry" in doc:
        o = k.table("odometry")
        ds.odometry_noise = OdometryNoise(
            sigma_per_m=o.non_negative("sigma_per_m", default=None),
            sigma_yaw_per_m=o.non_negative("sigma_yaw_per_m", default=None),
            extra=o.rest({"sigma_per_m", "sigma_yaw_per_m"}))

    ids = ds.speaker_ids
    axes = AXES[:dimension]
    forbid_z = {"z_m": "the dataset is 2D (dimension = 2)"} if dimension == 2 else None
    if (root / ARRIVALS).is_file():
        ds.arrivals = _load_arrivals(root / ARRIVALS, ARRIVALS, ids, with_snr=True, emission=ds.emission)
    if (root / TDOA).is_file():
        ds.tdoa = _load_tdoa(root / TDOA, ids)
    if (root / ODOMETRY).is_file():
        ds.odometry = _load_track(root / ODOMETRY, ODOMETRY, axes, forbid_z, with_yaw=True)
    if (root / GT_TRAJECTORY).is_file():
        ds.truth.trajectory = _load_track(root / GT_TRAJECTORY, GT_TRAJECTORY, axes, forbid_z, with_yaw=False)
    if (root / GT_SPEAKERS).is_file():
        ds.truth.speakers = _load_gt_speakers(root / GT_SPEAKERS, ids, axes, forbid_z)
    if (root / GT_ARRIVALS).is_file():
        ds.truth.arrivals = _load_arrivals(root / GT_ARRIVALS, GT_ARRIVALS, ids, with_snr=False,
                                           emission=ds.emission)

    if ds.audio is None and ds.arrivals is None and ds.tdoa is None:
        raise DatasetError(f"{root}: no measurements, expected an audio file ([audio] in {TOML_NAME}), "
                           f"{ARRIVALS} or {TDOA}")
    if ds.audio is not None:
        _check_audio(ds)
    if (ds.audio is not None or ds.arrivals is not None) and ds.emission is None:
        raise DatasetError(f"{TOML_NAME}: missing table [emission], required with audio or {ARRIVALS}")
    return ds


def _load_speakers(k: "_Keys", dimension: int) -> list[Speaker]:
    entries = k.get("speakers", list, default=[])
    if not entries:
        raise DatasetError(f"{TOML_NAME}: no [[speakers]] tables, expected at least one speaker")
    speakers: list[Speaker] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"speakers[{i}]"
        if not isinstance(entry, dict):
            raise DatasetError(f"{TOML_NAME}: key '{where}' is not a table, expected [[speakers]] tables")
        s = _Keys(entry, TOML_NAME, prefix=where + ".")
        sid = s.get("id", str)
        if not SPEAKER_ID.fullmatch(sid) or sid.strip() != sid:
            raise DatasetError(f"{TOML_NAME}: key '{where}.id' = {sid!r}, expected a text id that a CSV row holds as "
                               "it is: no comma, quote, control character or outer blank, no '#' first")
        if sid in seen:
            raise DatasetError(f"{TOML_NAME}: key '{where}.id' = '{sid}' is a duplicate speaker id")
        seen.add(sid)
        if "position_sigma_m" in entry and "position" not in entry:
            raise DatasetError(f"{TOML_NAME}: key '{where}.position_sigma_m' without '{where}.position', expected "
                               "the uncertainty of a known position beside it")
        chirp = None
        if "chirp" in entry:
            chirp = _load_chirp(s.table("chirp"), f"{where}.chirp")
        speakers.append(Speaker(
            id=sid,
            position=s.vector("position", dimension) if "position" in entry else None,
            position_sigma_m=s.non_negative("position_sigma_m", default=0.0),
            latency_s=s.get("latency_s", float, default=None),
            chirp=chirp,
            extra=s.rest({"id", "position", "position_sigma_m", "latency_s", "chirp"})))
    return speakers


def _load_chirp(c: "_Keys", where: str) -> Chirp:
    kind = c.get("kind", str)
    if kind not in CHIRP_KINDS:
        raise DatasetError(f"{TOML_NAME}: key '{where}.kind' = '{kind}', expected 'lfm' or 'file'")
    if kind == "file":
        return Chirp(kind="file", file=c.get("file", str), amplitude=c.positive("amplitude", default=1.0),
                     f0_hz=math.nan, f1_hz=math.nan, duration_s=math.nan, taper=math.nan,
                     extra=c.rest({"kind", "file", "amplitude"}))
    taper = c.non_negative("taper", default=0.2)
    if taper > 1:
        raise DatasetError(f"{TOML_NAME}: key '{where}.taper' = {taper}, expected a fraction in 0..1")
    f0_hz, f1_hz = c.positive("f0_hz"), c.positive("f1_hz")
    if f0_hz == f1_hz:  # a tone: no bandwidth, no arrival time
        raise DatasetError(f"{TOML_NAME}: keys '{where}.f0_hz' and '{where}.f1_hz' are both {f0_hz:g} Hz, "
                           "expected a sweep (two different frequencies)")
    return Chirp(kind="lfm", f0_hz=f0_hz, f1_hz=f1_hz,
                 duration_s=c.positive("duration_s"), taper=taper,
                 amplitude=c.positive("amplitude", default=1.0),
                 extra=c.rest({"kind", "f0_hz", "f1_hz", "duration_s", "taper", "amplitude"}))


def _check_audio(ds: Dataset) -> None:
    audio = ds.audio
    assert audio is not None
    if not audio.path.is_file():
        raise AudioError(f"{audio.file}: not found, expected the recording named by key 'audio.file'")
    if audio.channel >= audio.channels:
        raise AudioError(f"{TOML_NAME}: key 'audio.channel' = {audio.channel}, but {audio.file} has "
                         f"{audio.channels} channel(s) (expected 0..{audio.channels - 1})")
    if audio.frames == 0:
        raise AudioError(f"{audio.file}: no samples, expected a recording")
    fs = audio.fs_hz
    for i, spk in enumerate(ds.speakers):
        where = f"speakers[{i}].chirp"
        if spk.chirp is None:
            raise DatasetError(f"{TOML_NAME}: missing table [{where}] for speaker '{spk.id}', "
                               "required for audio datasets")
        if spk.chirp.kind == "lfm":
            top = max(spk.chirp.f0_hz, spk.chirp.f1_hz)
            if top >= fs / 2:
                raise AudioError(f"{TOML_NAME}: key '{where}' sweeps up to {top:g} Hz, above the Nyquist "
                                 f"frequency {fs / 2:g} Hz of {audio.file} ({fs} Hz)")
        else:
            path = (ds.root or Path(".")) / spk.chirp.file
            try:
                info = sf.info(str(path))
            except (sf.LibsndfileError, RuntimeError, OSError) as exc:
                raise AudioError(f"{spk.chirp.file}: unreadable chirp file for speaker '{spk.id}' "
                                 f"({_one_line(exc)})") from None
            if int(info.samplerate) != fs:
                raise AudioError(f"{spk.chirp.file}: sample rate {info.samplerate} Hz, expected the "
                                 f"recording's {fs} Hz")


def _speaker_indices(table: Table, col: str, ids: list[str]) -> np.ndarray:
    lookup = {sid: i for i, sid in enumerate(ids)}
    out = np.empty(len(table), dtype=np.int64)
    for r, sid in enumerate(table.columns[col]):
        idx = lookup.get(sid)
        if idx is None:
            raise table.fail(r, f"unknown speaker id '{sid}' in column '{col}', expected one of "
                             + ", ".join(ids))
        out[r] = idx
    return out


def _load_arrivals(path: Path, name: str, ids: list[str], with_snr: bool,
                   emission: Emission | None = None) -> Arrivals:
    kinds = {"round": INT, "speaker": STR, "t_s": FLOAT}
    if with_snr:
        kinds["snr_db"] = FLOAT
    t = read_table(path, name, kinds, ["round", "speaker", "t_s"])
    spk = _speaker_indices(t, "speaker", ids)
    rnd = t.columns["round"]
    key = rnd * len(ids) + spk
    order = np.argsort(key, kind="stable")
    dup = np.nonzero(np.diff(key[order]) == 0)[0]
    if len(dup):
        r = order[dup[0] + 1]
        raise t.fail(r, f"round {rnd[r]} speaker '{ids[spk[r]]}' appears twice, expected one arrival "
                     "per round and speaker")
    if emission is not None:
        _check_schedule(t, rnd, t.columns["t_s"], order, emission.period_s)
    return Arrivals(round=rnd[order], speaker=spk[order], t_s=t.columns["t_s"][order],
                    snr_db=t.columns["snr_db"][order] if "snr_db" in t.columns else None,
                    extra={c: v[order] for c, v in t.extra.items()})


#: arrivals compared with their neighbours in round order: drift over this many rows is negligible
SCHEDULE_WINDOW = 101


def _check_schedule(t: Table, rnd: np.ndarray, t_s: np.ndarray, order: np.ndarray, period_s: float) -> None:
    """Refuse an arrival whose time does not fit its round number.

    ``t_s - round * period_s`` is the round's emission offset plus the flight
    time; it changes slowly (clock drift, motion). A row more than half a period
    from the median of its neighbours in round order has a wrong round or time.
    """
    e = (t_s - rnd * period_s)[order]
    if len(e) < 3:
        return
    local = scipy.ndimage.median_filter(e, size=min(SCHEDULE_WINDOW, len(e) - 1 | 1), mode="mirror")
    bad = np.nonzero(np.abs(e - local) > period_s / 2)[0]
    if len(bad):
        r = order[bad[0]]
        expected = rnd[r] * period_s + local[bad[0]]
        raise t.fail(r, f"round {rnd[r]} at t_s = {float(t_s[r])!r} does not fit the emission schedule "
                     f"(period_s = {period_s:g}: expected about {expected:.3f} s from the neighbouring rounds)")


def _check_time(t: Table, strict: bool) -> None:
    ts = t.columns["t_s"]
    bad = np.nonzero(np.diff(ts) <= 0 if strict else np.diff(ts) < 0)[0]
    if len(bad):
        r = bad[0] + 1
        word = "increasing" if strict else "non-decreasing"
        raise t.fail(r, f"t_s = {float(ts[r])!r} after {float(ts[r - 1])!r}, expected {word} time")


def _load_tdoa(path: Path, ids: list[str]) -> Tdoa:
    t = read_table(path, TDOA, {"t_s": FLOAT, "speaker_a": STR, "speaker_b": STR,
                                "range_diff_m": FLOAT, "sigma_m": FLOAT},
                   ["t_s", "speaker_a", "speaker_b", "range_diff_m"])
    _check_time(t, strict=False)
    a = _speaker_indices(t, "speaker_a", ids)
    b = _speaker_indices(t, "speaker_b", ids)
    same = np.nonzero(a == b)[0]
    if len(same):
        raise t.fail(same[0], f"speaker_a = speaker_b = '{ids[a[same[0]]]}', expected two different speakers")
    sigma = t.columns.get("sigma_m")
    if sigma is not None and np.any(sigma <= 0):
        bad = int(np.nonzero(sigma <= 0)[0][0])
        raise t.fail(bad, f"sigma_m = {float(sigma[bad])!r}, expected a positive number")
    return Tdoa(t_s=t.columns["t_s"], speaker_a=a, speaker_b=b, range_diff_m=t.columns["range_diff_m"],
                sigma_m=sigma, extra=t.extra)


def _load_track(path: Path, name: str, axes: tuple[str, ...], forbid: dict | None, with_yaw: bool) -> Track:
    kinds = {"t_s": FLOAT, **{a: FLOAT for a in axes}}
    if with_yaw:
        kinds["yaw_rad"] = FLOAT
    t = read_table(path, name, kinds, ["t_s", *axes], forbidden=forbid)
    _check_time(t, strict=True)
    return Track(t_s=t.columns["t_s"], position_m=np.column_stack([t.columns[a] for a in axes]),
                 yaw_rad=t.columns.get("yaw_rad"), extra=t.extra)


def _load_gt_speakers(path: Path, ids: list[str], axes: tuple[str, ...], forbid: dict | None) -> dict:
    t = read_table(path, GT_SPEAKERS, {"speaker": STR, **{a: FLOAT for a in axes}}, ["speaker", *axes],
                   forbidden=forbid)
    idx = _speaker_indices(t, "speaker", ids)
    out: dict[str, np.ndarray] = {}
    for r, i in enumerate(idx):
        if ids[i] in out:
            raise t.fail(r, f"speaker '{ids[i]}' appears twice, expected one row per speaker")
        out[ids[i]] = np.array([t.columns[a][r] for a in axes])
    return out


class _Keys:
    """Typed access to one TOML table, with errors naming the dotted key."""

    def __init__(self, doc: dict, file: str, prefix: str = ""):
        self.doc, self.file, self.prefix = doc, file, prefix

    def _fail(self, key: str, msg: str) -> DatasetError:
        return DatasetError(f"{self.file}: key '{self.prefix}{key}' {msg}")

    _MISSING = object()

    def get(self, key: str, typ: type, default: Any = _MISSING) -> Any:
        if key not in self.doc:
            if default is _Keys._MISSING:
                raise self._fail(key, f"is missing, expected {_type_name(typ)}")
            return default
        v = self.doc[key]
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise self._fail(key, f"= {v!r}, expected {_type_name(typ)}")
        if typ is float and not math.isfinite(v):
            raise self._fail(key, f"= {v!r}, expected a finite number")
        return v

    def positive(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, float, default)
        if v is not None and v is not default and v <= 0:
            raise self._fail(key, f"= {v!r}, expected a positive number")
        return v

    def non_negative(self, key: str, default: Any = _MISSING) -> Any:
        v = self.get(key, float, default)
        if v is not None and v is not default and v < 0:
            raise self._fail(key, f"= {v!r}, expected a number >= 0")
        return v

    def vector(self, key: str, dimension: int) -> np.ndarray:
        v = self.get(key, list)
        if len(v) != dimension or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise self._fail(key, f"= {v!r}, expected {dimension} numbers (dimension = {dimension})")
        arr = np.array(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise self._fail(key, f"= {v!r}, expected finite numbers")
        return arr

    def table(self, key: str) -> "_Keys":
        v = self.get(key, dict)
        return _Keys(v, self.file, prefix=f"{self.prefix}{key}.")

    def rest(self, known: set[str]) -> dict:
        return {k: v for k, v in self.doc.items() if k not in known}


def _type_name(typ: type) -> str:
    return {str: "text", int: "an integer", float: "a number", list: "an array",
            dict: "a table"}.get(typ, typ.__name__)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or exc.__class__.__name__


# --------------------------------------------------------------------------- writing
def dataset_toml(ds: Dataset) -> dict:
    """The ``dataset.toml`` document of ``ds`` (unknown keys kept)."""
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": ds.name, "dimension": ds.dimension,
                           "speed_of_sound_mps": float(ds.speed_of_sound_mps)}
    if ds.audio is not None:
        doc["audio"] = {"file": ds.audio.file, "channel": ds.audio.channel}
    if ds.emission is not None:
        e = ds.emission
        doc["emission"] = {"period_s": float(e.period_s), "clock": e.clock, **e.extra}
        if e.first_s is not None:
            doc["emission"]["first_s"] = float(e.first_s)
    if ds.start is not None:
        doc["start"] = {"position": [float(x) for x in ds.start.position], "sigma_m": float(ds.start.sigma_m)}
    if ds.odometry_noise is not None:
        o = ds.odometry_noise
        doc["odometry"] = {k: float(v) for k, v in (("sigma_per_m", o.sigma_per_m),
                                                     ("sigma_yaw_per_m", o.sigma_yaw_per_m)) if v is not None}
        doc["odometry"].update(o.extra)
    speakers = []
    for s in ds.speakers:
        d: dict[str, Any] = {"id": s.id}
        if s.position is not None:
            d["position"] = [float(x) for x in s.position]
        if s.position_sigma_m:
            d["position_sigma_m"] = float(s.position_sigma_m)
        if s.latency_s is not None:
            d["latency_s"] = float(s.latency_s)
        if s.chirp is not None:
            c = s.chirp
            if c.kind == "file":
                d["chirp"] = {"kind": "file", "file": c.file, "amplitude": float(c.amplitude)}
            else:
                d["chirp"] = {"kind": "lfm", "f0_hz": float(c.f0_hz), "f1_hz": float(c.f1_hz),
                              "duration_s": float(c.duration_s), "taper": float(c.taper),
                              "amplitude": float(c.amplitude)}
            d["chirp"].update(c.extra)
        d.update(s.extra)
        speakers.append(d)
    doc["speakers"] = speakers
    for key, value in ds.extra.items():
        doc.setdefault(key, value)
    return doc


def save_dataset(ds: Dataset, root: str | Path) -> None:
    """Write ``ds`` into the folder ``root``, each file atomically.

    The audio file (and chirp files) are copied when they live elsewhere.
    ``dataset.toml`` is written last, so a folder with a description is complete.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    ids = ds.speaker_ids
    axes = AXES[:ds.dimension]
    if ds.audio is not None:
        target = root / ds.audio.file
        if ds.audio.path.resolve() != target.resolve():
            _copy_atomic(ds.audio.path, target)
    for s in ds.speakers:
        if s.chirp is not None and s.chirp.kind == "file" and ds.root is not None:
            src, dst = ds.root / s.chirp.file, root / s.chirp.file
            if src.resolve() != dst.resolve():
                _copy_atomic(src, dst)
    if ds.arrivals is not None:
        save_arrivals(ds.arrivals, ids, root / ARRIVALS)
    if ds.tdoa is not None:
        t = ds.tdoa
        cols = {"t_s": t.t_s, "speaker_a": _ids(ids, t.speaker_a), "speaker_b": _ids(ids, t.speaker_b),
                "range_diff_m": t.range_diff_m}
        if t.sigma_m is not None:
            cols["sigma_m"] = t.sigma_m
        write_table(root / TDOA, {**cols, **t.extra})
    if ds.odometry is not None:
        save_track(ds.odometry, root / ODOMETRY)
    if ds.truth.trajectory is not None:
        save_track(ds.truth.trajectory, root / GT_TRAJECTORY)
    if ds.truth.speakers is not None:
        sids = list(ds.truth.speakers)
        pos = np.array([ds.truth.speakers[s] for s in sids])
        write_table(root / GT_SPEAKERS, {"speaker": np.array(sids, dtype=object),
                                         **{a: pos[:, i] for i, a in enumerate(axes)}})
    if ds.truth.arrivals is not None:
        save_arrivals(ds.truth.arrivals, ids, root / GT_ARRIVALS)
    write_text(root / TOML_NAME, tomli_w.dumps(dataset_toml(ds)))


def save_arrivals(arr: Arrivals, ids: list[str], path: str | Path) -> None:
    """Write an ``arrivals.csv`` (atomically)."""
    cols = {"round": arr.round, "speaker": _ids(ids, arr.speaker), "t_s": arr.t_s}
    if arr.snr_db is not None:
        cols["snr_db"] = arr.snr_db
    write_table(path, {**cols, **arr.extra})


def save_track(track: Track, path: str | Path) -> None:
    """Write a timed-position CSV (odometry or ground-truth trajectory), atomically."""
    cols = {"t_s": track.t_s, **{a: track.position_m[:, i] for i, a in enumerate(AXES[:track.position_m.shape[1]])}}
    if track.yaw_rad is not None:
        cols["yaw_rad"] = track.yaw_rad
    write_table(path, {**cols, **track.extra})


def _ids(ids: list[str], idx: np.ndarray) -> np.ndarray:
    return np.array(ids, dtype=object)[np.asarray(idx, dtype=np.int64)]


def _copy_atomic(src: Path, dst: Path) -> None:
    from fgslam.tools.atomic import atomic_path

    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def replace(ds: Dataset, **changes: Any) -> Dataset:
    """A shallow copy of ``ds`` with some fields changed."""
    out = copy.copy(ds)
    for key, value in changes.items():
        setattr(out, key, value)
    return out
