"""Comparison report, results layout and Dask sweeps.

The report's numbers must be exactly those of each run's metrics.json (as
formatted in the table); a sweep runs on a LocalCluster on loopback and keeps
failed runs as rows.
"""

from __future__ import annotations

import datetime as dt
import json
from html.parser import HTMLParser
from pathlib import Path

import pytest

from fgslam.compare import compare
from fgslam.sweep import aggregate, load_sweep, run_sweep
from fgslam.tools.layout import new_run_dir, point_latest
from fgslam.tools.report import COLUMNS, headline, write_sweep

DATA = Path(__file__).resolve().parents[1] / "data"
BACKENDS = ["batch", "isam2", "pf"]


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.rows, self._row, self._cell, self.stack = [], [], None, None, []

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def handle_starttag(self, tag, attrs):
        if tag not in self.VOID:
            self.stack.append(tag)
        if tag == "img":
            self.images.append(dict(attrs))
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes <{self.stack[-1] if self.stack else None}>"
        self.stack.pop()
        if tag in ("td", "th"):
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr":
            self.rows.append(self._row)

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    done = compare([DATA / "room2d"], BACKENDS, out_dir=out, progress=False)
    assert done.failed == []
    return out, done.html_path, done.md_path


def test_report_parses_has_figures_and_numbers_match_metrics(report):
    out, html_path, md_path = report
    page = _Page()
    page.feed(html_path.read_text())
    page.close()
    assert not page.stack, "unclosed tags"
    figures = [img for img in page.images if img["src"].startswith("data:image/png;base64,")]
    alts = {img["alt"] for img in figures}
    assert {"Trajectory and map", "Errors", "Frontend diagnostics"} <= alts
    assert any(a.startswith("pf:") for a in alts), "grid-map heat maps of the pf run"
    table = {row[0]: row[1:] for row in page.rows if row and row[0] in BACKENDS}
    assert set(table) == set(BACKENDS)
    md = md_path.read_text()
    for backend in BACKENDS:
        metrics = json.loads((out / "room2d" / backend / "metrics.json").read_text())
        from fgslam.tools.report import RunRecord

        values = headline(RunRecord(dataset=None, backend=backend, run_dir=out, metrics=metrics))
        expected = ["–" if values[k] is None else f.format(values[k]) for k, _, f in COLUMNS]
        assert table[backend] == expected
        assert "| " + " | ".join([backend] + expected) + " |" in md
        assert values["rmse_m"] == metrics["trajectory"]["rmse_m"]
    assert "lowest trajectory RMSE" in md


def test_results_layout_and_latest_link(tmp_path):
    now = dt.datetime(2026, 12, 13, 10, 20, 30)
    a = new_run_dir("room2d", tmp_path, now=now)
    b = new_run_dir("room2d", tmp_path, now=now)
    assert a.name == "2026-12-13_10-20-30" and b.name == "2026-12-13_10-20-30_2"
    link = point_latest(a)
    assert link.resolve() == a.resolve()
    point_latest(b)
    assert (tmp_path / "room2d" / "latest").resolve() == b.resolve()


def test_sweep_2x2_on_local_cluster(tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("""
[sweep]
backends = ["batch"]
seeds = [1]
[base]
duration_s = 10.0
rt60_s = 0.2
[grid]
snr_db = [10.0, 20.0]
speakers = [1, 4]
""")
    spec = load_sweep(sweep)
    rows = run_sweep(spec, n_workers=2, progress=False)
    assert len(rows) == 4
    by = {(r["snr_db"], r["speakers"]): r for r in rows}
    for snr in (10.0, 20.0):
        assert by[(snr, 1)]["error"], "one speaker cannot be localised: the run fails, the sweep goes on"
        good = by[(snr, 4)]
        assert not good["error"], good["error"]
        assert good["rmse_m"] < 0.10
    agg = aggregate(rows, spec)
    written = write_sweep(rows, agg, spec.grid, spec.backends, tmp_path / "out")
    assert {p.name for p in written} == {"sweep.csv", "summary.md", "sweep_snr_db.png", "sweep_speakers.png"}
    assert "Failed runs" in (tmp_path / "out" / "summary.md").read_text()


def test_bad_sweep_file_refused(tmp_path):
    from fgslam.errors import ConfigError

    sweep = tmp_path / "bad.toml"
    sweep.write_text("[grid]\nrt60_s = [0.3, 'wet']\n")
    with pytest.raises(ConfigError, match="rt60_s = 'wet', expected a number"):
        load_sweep(sweep)
    sweep.write_text("[sweep]\nbackends = ['magic']\n")
    with pytest.raises(ConfigError, match="backend 'magic' unknown"):
        load_sweep(sweep)


def test_compare_failed_run_and_two_datasets_of_one_name(tmp_path, capsys):
    """A run that fails is a row of the report, the others go on, and the exit code is 1; two datasets
    of one name get a section (and a folder) each, each with its own speakers."""
    from fgslam.backend.synthetic import SyntheticConfig, make_dataset
    from fgslam.cli.main import main
    from fgslam.tools.dataset import save_dataset

    for n, name in ((1, "one"), (4, "four")):  # same seed: both are named synthetic-2d-seed2
        save_dataset(make_dataset(SyntheticConfig(seed=2, duration_s=8.0, n_speakers=n))[0], tmp_path / name)
    out = tmp_path / "report"
    assert main(["-q", "compare", str(tmp_path / "one"), str(tmp_path / "four"), "--backends", "batch",
                 "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "1 of 2 runs failed: batch on synthetic-2d-seed2 " in err and "Traceback" not in err
    md = (out / "summary.md").read_text()
    assert "## synthetic-2d-seed2\n" in md and "## synthetic-2d-seed2_2\n" in md
    assert "batch failed (dataset 'synthetic-2d-seed2': fewer than 2 speakers" in md
    metrics = json.loads((out / "synthetic-2d-seed2_2" / "batch" / "metrics.json").read_text())
    assert metrics["speaker_error"]["max_m"] < 0.05  # the 4-speaker dataset solved (10 us arrival noise)
