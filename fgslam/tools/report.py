"""Comparison report: one self-contained HTML page (figures embedded) and a Markdown summary.

The report is built only from what runs wrote (``trajectory.tum``,
``speakers.csv``, ``metrics.json``, heat-map PNGs, detected arrivals) and the
datasets, so its numbers are exactly those of each run's ``metrics.json``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from fgslam.core.metrics import interpolate_track  # noqa: E402
from fgslam.core.residuals import round_residuals_m  # noqa: E402
from fgslam.tools.atomic import write_text  # noqa: E402
from fgslam.tools.csvtable import FLOAT, STR, read_table  # noqa: E402
from fgslam.tools.dataset import ARRIVALS, AXES, Dataset, load_dataset  # noqa: E402
from fgslam.tools.layout import unique_name  # noqa: E402
from fgslam.tools.results import METRICS, SPEAKERS, TRAJECTORY, read_tum  # noqa: E402

log = logging.getLogger(__name__)
REPORT_HTML, REPORT_MD = "report.html", "summary.md"
#: per-update iSAM2 timings, as the backends store them in metrics.json "info"
UPDATE_TIMES_KEY = "update_times_s"


@dataclass
class RunRecord:
    """One backend's run on one dataset, as read back from its run folder."""

    dataset: Dataset
    backend: str
    run_dir: Path
    metrics: dict = field(default_factory=dict)
    t_s: np.ndarray | None = None
    position_m: np.ndarray | None = None
    speakers: dict[str, np.ndarray] = field(default_factory=dict)
    sigma_m: dict[str, np.ndarray] = field(default_factory=dict)
    error: str | None = None


def load_run(ds: Dataset, backend: str, run_dir: str | Path, error: str | None = None) -> RunRecord:
    """Read a run folder back (a failed run keeps its error message instead)."""
    run_dir = Path(run_dir)
    rec = RunRecord(ds, backend, run_dir, error=error)
    if error is not None:
        return rec
    rec.metrics = json.loads((run_dir / METRICS).read_text())
    t, xyz = read_tum(run_dir / TRAJECTORY)
    rec.t_s, rec.position_m = t, xyz[:, :ds.dimension]
    if (run_dir / SPEAKERS).is_file():
        axes = AXES[:ds.dimension]
        kinds = {"speaker": STR, **{a: FLOAT for a in axes}, **{f"sigma_{a}": FLOAT for a in axes}}
        tab = read_table(run_dir / SPEAKERS, SPEAKERS, kinds, ["speaker", *axes])
        for r, sid in enumerate(tab.columns["speaker"]):
            rec.speakers[sid] = np.array([tab.columns[a][r] for a in axes])
            if f"sigma_{axes[0]}" in tab.columns:
                rec.sigma_m[sid] = np.array([tab.columns[f"sigma_{a}"][r] for a in axes])
    return rec


# ------------------------------------------------------------------ numbers
def _get(d: dict, *path, default=None):
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return default
        d = d[key]
    return d


def headline(rec: RunRecord) -> dict[str, float | None]:
    """The numbers of the metrics table, straight from ``metrics.json``."""
    m = rec.metrics
    summary = _get(m, "info", "update_ms") or {}
    runtime = m.get("runtime_s", {})
    total = runtime.get("total") if isinstance(runtime, dict) else runtime
    if total is None and isinstance(runtime, dict) and runtime:
        total = float(sum(v for v in runtime.values() if isinstance(v, (int, float))))
    return {
        "speaker_median_m": _get(m, "speaker_error", "median_m"),
        "speaker_max_m": _get(m, "speaker_error", "max_m"),
        "rmse_m": _get(m, "trajectory", "rmse_m"),
        "rmse_aligned_m": _get(m, "trajectory_aligned", "rmse_m"),
        "runtime_s": total,
        "update_median_ms": summary.get("median"),
        "update_p95_ms": summary.get("p95"),
    }


COLUMNS = [("speaker_median_m", "speaker error median (m)", "{:.4f}"),
           ("speaker_max_m", "speaker error max (m)", "{:.4f}"),
           ("rmse_m", "trajectory RMSE (m)", "{:.4f}"),
           ("rmse_aligned_m", "RMSE after rigid alignment (m)", "{:.4f}"),
           ("runtime_s", "run time (s)", "{:.2f}"),
           ("update_median_ms", "iSAM2 update median (ms)", "{:.2f}"),
           ("update_p95_ms", "iSAM2 update p95 (ms)", "{:.2f}")]


def _fmt(value, fmt: str) -> str:
    return "–" if value is None else fmt.format(value)


def verdict(records: list[RunRecord]) -> str:
    """One sentence: which backend wins on this dataset, and by how much."""
    ok = [(r.backend, headline(r)) for r in records if r.error is None]
    parts = []
    for key, what in (("rmse_m", "trajectory RMSE"), ("speaker_median_m", "median speaker error")):
        vals = [(b, h[key]) for b, h in ok if h[key] is not None]
        if len(vals) < 2:
            continue
        vals.sort(key=lambda v: v[1])
        best, best_v = vals[0]
        # (within 5 %: on a par, not "1.0x lower")
        others = ", ".join(f"{b} {v * 100:.1f} cm ("
                           + ("on a par" if v <= 1.05 * best_v else f"{v / best_v:.1f}x" if best_v > 0 else "higher")
                           + ")" for b, v in vals[1:])
        parts.append(f"{best} has the lowest {what}: {best_v * 100:.1f} cm; {others}")
    failed = [f"{r.backend} failed ({r.error})" for r in records if r.error is not None]
    return "; ".join(parts + failed) or "no comparable results"


# ------------------------------------------------------------------ figures
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _errors_over_time(rec: RunRecord) -> tuple[np.ndarray, np.ndarray] | None:
    truth = rec.dataset.truth.trajectory
    if truth is None or rec.t_s is None:
        return None
    inside = (rec.t_s >= truth.t_s[0]) & (rec.t_s <= truth.t_s[-1])
    t = rec.t_s[inside]
    err = np.linalg.norm(rec.position_m[inside] - interpolate_track(t, truth.t_s, truth.position_m), axis=1)
    return t, err


def figure_map(records: list[RunRecord]) -> str:
    """Trajectories against truth, speaker estimates with 2-sigma ellipses, true speakers."""
    ds = records[0].dataset
    fig, ax = plt.subplots(figsize=(7, 5.5))
    if ds.truth.trajectory is not None:
        p = ds.truth.trajectory.position_m
        ax.plot(p[:, 0], p[:, 1], color="k", lw=2.5, alpha=0.35, label="truth")
    for i, rec in enumerate(r for r in records if r.error is None):
        color = f"C{i}"
        ax.plot(rec.position_m[:, 0], rec.position_m[:, 1], color=color, lw=1, label=rec.backend)
        for sid, pos in rec.speakers.items():
            ax.plot(*pos[:2], "o", color=color, ms=5)
            sig = rec.sigma_m.get(sid)
            if sig is not None and np.all(np.isfinite(sig[:2])):
                ax.add_patch(Ellipse(pos[:2], 4 * sig[0], 4 * sig[1], fill=False, color=color, lw=1))
    for sid, pos in (ds.truth.speakers or {}).items():
        ax.plot(*pos[:2], "k+", ms=12, mew=2)
        ax.annotate(sid, pos[:2], xytext=(5, 5), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("trajectory and speaker map (+ true speakers, ellipses 2 sigma)")
    ax.legend(loc="best", fontsize=8)
    return _png(fig)


def figure_errors(records: list[RunRecord]) -> str | None:
    """Position error over time and its cumulative distribution, per backend."""
    curves = [(r.backend, _errors_over_time(r)) for r in records if r.error is None]
    curves = [(b, c) for b, c in curves if c is not None and len(c[0])]
    if not curves:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    for i, (backend, (t, err)) in enumerate(curves):
        a1.plot(t, err * 100, lw=0.8, color=f"C{i}", label=backend)
        e = np.sort(err) * 100
        a2.plot(e, np.arange(1, len(e) + 1) / len(e), color=f"C{i}", label=backend)
    a1.set(xlabel="time (s)", ylabel="position error (cm)", title="error over time")
    a2.set(xlabel="position error (cm)", ylabel="share of poses", title="error CDF", xscale="log")
    a1.legend(fontsize=8)
    a2.grid(alpha=0.3)
    return _png(fig)


def figure_updates(records: list[RunRecord]) -> str | None:
    """iSAM2 update time over rounds."""
    runs = [(r.backend, _get(r.metrics, "info", UPDATE_TIMES_KEY)) for r in records if r.error is None]
    runs = [(b, np.asarray(u)) for b, u in runs if u]
    if not runs:
        return None
    fig, ax = plt.subplots(figsize=(11, 3.2))
    for i, (backend, upd) in enumerate(runs):
        ax.plot(upd * 1e3, lw=0.6, label=backend, color=f"C{i + 1}")
    ax.set(xlabel="update (round)", ylabel="update time (ms)", title="iSAM2 update time", yscale="log")
    ax.legend(fontsize=8)
    return _png(fig)


def _arrivals_for(rec: RunRecord):
    path = rec.run_dir / ARRIVALS
    if path.is_file():
        from fgslam.tools.dataset import _load_arrivals  # same validation as a dataset's arrivals.csv

        return _load_arrivals(path, str(path), rec.dataset.speaker_ids, with_snr=True)
    return rec.dataset.arrivals


def figure_frontend(records: list[RunRecord]) -> str | None:
    """Detection rate and SNR per speaker, and pseudo-range residuals against each solution."""
    ok = [r for r in records if r.error is None]
    arr = next((a for a in (_arrivals_for(r) for r in ok) if a is not None), None)
    if arr is None:
        return None
    ds = records[0].dataset
    ids = ds.speaker_ids
    n_rounds = ds.n_rounds or int(arr.round.max()) + 1
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(13, 3.6))
    rate = [np.sum(arr.speaker == j) / n_rounds * 100 for j in range(len(ids))]
    a1.bar(ids, rate, color="C0")
    a1.set(ylabel="detected rounds (%)", title="detection rate", ylim=(0, 105))
    if arr.snr_db is not None:
        a2.boxplot([arr.snr_db[arr.speaker == j] for j in range(len(ids))], tick_labels=ids, showfliers=False)
        a2.set(ylabel="SNR (dB)", title="arrival SNR")
    c = ds.speed_of_sound_mps
    for i, rec in enumerate(ok):
        spk = np.array([rec.speakers.get(s, np.full(ds.dimension, np.nan)) for s in ids])
        res = round_residuals_m(arr.round, arr.speaker, arr.t_s, c, rec.t_s, rec.position_m, spk)
        res = res[np.isfinite(res)] * 100
        if len(res):
            a3.hist(np.clip(res, -10, 10), bins=80, histtype="step", color=f"C{i}", label=rec.backend)
    a3.set(xlabel="pseudo-range residual (cm, clipped at 10)", ylabel="arrivals", title="residuals", yscale="log")
    if a3.get_legend_handles_labels()[0]:  # (no solution may place every speaker)
        a3.legend(fontsize=8)
    return _png(fig)


def heatmaps(records: list[RunRecord]) -> list[tuple[str, str]]:
    """Per-speaker grid-map heat maps written by the particle-filter backend (name, base64 PNG)."""
    out = []
    for rec in records:
        if rec.error is None:
            for png in sorted(rec.run_dir.glob("**/*.png")):
                out.append((f"{rec.backend}: {png.stem}", base64.b64encode(png.read_bytes()).decode("ascii")))
    return out


# ------------------------------------------------------------------ documents
def _table_rows(records: list[RunRecord]) -> list[list[str]]:
    rows = []
    for rec in records:
        if rec.error is not None:
            rows.append([rec.backend] + ["failed"] + [""] * (len(COLUMNS) - 1))
            continue
        h = headline(rec)
        rows.append([rec.backend] + [_fmt(h[k], f) for k, _, f in COLUMNS])
    return rows


def write_report(records: list[RunRecord], out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``report.html`` and ``summary.md`` for runs grouped by dataset."""
    out_dir = Path(out_dir)
    groups: dict[int, list[RunRecord]] = {}  # by dataset: two datasets may share a name
    for rec in records:
        groups.setdefault(id(rec.dataset), []).append(rec)
    by_ds: dict[str, list[RunRecord]] = {}
    for recs in groups.values():
        by_ds[unique_name(recs[0].dataset.name, by_ds)] = recs  # (as compare names their folders)
    header = ["backend"] + [title for _, title, _ in COLUMNS]
    md = ["# fgslam comparison", ""]
    body = []
    for name, recs in by_ds.items():
        rows = _table_rows(recs)
        summary = verdict(recs)
        md += [f"## {name}", "", summary, "", "| " + " | ".join(header) + " |",
               "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows] + [""]
        body.append(f"<h2>{html.escape(name)}</h2><p class='verdict'>{html.escape(summary)}</p>")
        body.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"
                    + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
                    + "</table>")
        for title, fig in (("Trajectory and map", figure_map(recs)), ("Errors", figure_errors(recs)),
                           ("iSAM2 update time", figure_updates(recs)),
                           ("Frontend diagnostics", figure_frontend(recs))):
            if fig:
                body.append(f"<h3>{title}</h3><img alt='{title}' src='data:image/png;base64,{fig}'>")
        maps = heatmaps(recs)
        if maps:
            body.append("<h3>Grid-map heat maps</h3><div class='maps'>" + "".join(
                f"<figure><img alt='{html.escape(t)}' src='data:image/png;base64,{b}'>"
                f"<figcaption>{html.escape(t)}</figcaption></figure>" for t, b in maps) + "</div>")
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>fgslam comparison</title><style>"
            "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
            "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}"
            "th{background:#eee}.verdict{font-weight:bold}img{max-width:100%}"
            ".maps{display:flex;flex-wrap:wrap}.maps figure{width:30%}"
            "</style></head><body><h1>fgslam comparison</h1>" + "".join(body) + "</body></html>\n")
    html_path, md_path = out_dir / REPORT_HTML, out_dir / REPORT_MD
    write_text(html_path, page)
    write_text(md_path, "\n".join(md))
    return html_path, md_path


def report_from_dirs(pairs: list[tuple[str | Path, str, str | Path]], out_dir: str | Path) -> tuple[Path, Path]:
    """Report for ``(dataset_dir, backend, run_dir)`` triples."""
    cache: dict[str, Dataset] = {}
    records = []
    for ds_dir, backend, run_dir in pairs:
        ds = cache.setdefault(str(ds_dir), load_dataset(ds_dir))
        records.append(load_run(ds, backend, run_dir))
    return write_report(records, out_dir)


# ------------------------------------------------------------------ sweeps
def write_sweep(rows: list[dict], agg: list[dict], grid: dict[str, list], backends: list[str],
                out_dir: str | Path) -> list[Path]:
    """Write a sweep's raw table (``sweep.csv``), its aggregate (``summary.md``) and one plot per parameter.

    Each plot shows, per backend, the median over seeds of the speaker and
    trajectory errors against the parameter, with the min-max spread shaded.
    """
    from fgslam.tools.csvtable import write_table

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in grid, k))
    write_table(out_dir / "sweep.csv", {k: np.array(["" if r.get(k) is None else r.get(k) for r in rows],
                                                    dtype=object) for k in keys})
    metric_cols = [("speaker_median_m", "speaker median (m)"), ("speaker_max_m", "speaker max (m)"),
                   ("rmse_m", "trajectory RMSE (m)"), ("runtime_s", "run time (s)")]
    header = list(grid) + ["backend", "runs", "failed"] + [t for _, t in metric_cols]
    lines = ["# fgslam sweep", "", f"{len(rows)} runs, {sum(1 for r in rows if r['error'])} failed. "
             "Median over seeds [min, max].", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for a in agg:
        cells = [str(a[k]) for k in grid] + [a["backend"], str(a["runs"]), str(a["failed"])]
        for m, _ in metric_cols:
            cells.append("–" if a[m] is None else f"{a[m]:.4f} [{a[m + '_min']:.4f}, {a[m + '_max']:.4f}]")
        lines.append("| " + " | ".join(cells) + " |")
    failures = [r for r in rows if r["error"]]
    if failures:
        lines += ["", "## Failed runs", ""] + [
            f"- {', '.join(f'{k}={r[k]}' for k in (*grid, 'seed'))}, {r['backend']}: {r['error']}" for r in failures]
    write_text(out_dir / "summary.md", "\n".join(lines) + "\n")
    written = [out_dir / "sweep.csv", out_dir / "summary.md"]
    for param in grid:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
        for ax, (metric, title) in zip(axes, (metric_cols[0], metric_cols[2])):
            for i, backend in enumerate(backends):
                xs, med, lo, hi = [], [], [], []
                for value in grid[param]:
                    vals = [r[metric] for r in rows if r["backend"] == backend and r.get(param) == value
                            and not r["error"] and r.get(metric) is not None]
                    if vals:
                        xs.append(value)
                        med.append(np.median(vals))
                        lo.append(np.min(vals))
                        hi.append(np.max(vals))
                if xs:
                    ax.plot(xs, np.array(med) * 100, "o-", color=f"C{i}", label=backend)
                    ax.fill_between(xs, np.array(lo) * 100, np.array(hi) * 100, color=f"C{i}", alpha=0.2)
            ax.set(xlabel=param, ylabel=title.replace("(m)", "(cm)"), title=f"{title} vs {param}")
            ax.set_yscale("log")
            ax.legend(fontsize=8)
        path = out_dir / f"sweep_{param}.png"
        from fgslam.tools.atomic import atomic_path

        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written
