"""``iloco report``: a self-contained HTML page of a real run and of a real comparison.

The run folders come from ``iloco compare`` (imu and fused through
:func:`iloco.run.run_source`) over a short simulated session; every figure on the page must
equal what :mod:`iloco.eval` computes from the folder's trajectory files.
"""

import base64
import json
import re
import shutil
from html.parser import HTMLParser

import pytest
from typer.testing import CliRunner

from iloco.cli import app
from iloco.compare import compare_modes
from iloco.eval import evaluate
from iloco.eval.drift import DriftRow, drift_table
from iloco.recording import SessionReader
from iloco.report import NotARunFolder, _spans, _stats_table, write_report
from iloco.run import up_axis
from iloco.sources.registry import open_source
from iloco.trajectory_io import read_tum

runner = CliRunner()

#: 4.5 s at 10 frames/s, quarter-size pictures: short enough to run two modes quickly.
SESSION = dict(duration=4.5, fps=10.0, colour_size=(320, 180), depth_size=(160, 90))
#: 3 and 4 s lie inside the run (after its 2 s alignment window), 10 s is past its end.
TIMES = (3.0, 4.0, 10.0)
#: imu and fused (whose front end is the VO): the cheapest pair that shows every section.
MODES = ("imu", "fused")
VOID = {"img", "meta", "br", "hr", "input", "link", "source", "wbr", "col"}


class Page(HTMLParser):
    """Tables (by class and data-mode), images and every attribute; checks tag nesting."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.tables: list[dict] = []
        self.images: list[str] = []
        self.attributes: list[tuple[str, str, str]] = []
        self.tags: set[str] = set()
        self._cell: list[str] | None = None
        self._row: list[str] | None = None
        self._open_tables: list[dict] = []

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        a = dict(attrs)
        for k, v in attrs:
            self.attributes.append((tag, k, v or ""))
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag not in VOID:
            self.stack.append(tag)
        if tag == "table":
            table = {"class": a.get("class"), "mode": a.get("data-mode"), "rows": []}
            self._open_tables.append(table)
            self.tables.append(table)
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
            return
        self.stack.pop()
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self._open_tables:
            self._open_tables[-1]["rows"].append(self._row)
            self._row = None
        elif tag == "table":
            self._open_tables.pop()

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def parse(path) -> tuple[str, Page]:
    text = path.read_text(encoding="utf-8")
    page = Page()
    page.feed(text)
    page.close()
    assert not page.errors, page.errors[:5]
    assert page.stack == [], f"unclosed tags {page.stack}"
    return text, page


def figure6_tables(page: Page, cls: str = "figure6") -> dict[str, list[list[str]]]:
    return {t["mode"]: t["rows"][1:] for t in page.tables if t["class"] == cls}


def expected_rows(table) -> list[list[str]]:
    return [[f"{r.time:g}", str(r.runs), *r.cells()] for r in table.rows]


def assert_self_contained(text: str, page: Page) -> None:
    assert page.images, "no figure on the page"
    for src in page.images:
        assert src.startswith("data:image/png;base64,"), src[:60]
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png.startswith(b"\x89PNG") and len(png) > 2000
    for tag, name, value in page.attributes:
        assert not re.match(r"\s*(https?:)?//", value), f"<{tag} {name}={value[:60]}>"
    assert not {"script", "link", "iframe", "object", "embed"} & page.tags
    assert "@import" not in text and "url(" not in text


@pytest.fixture(scope="module")
def compared(simulated, tmp_path_factory):
    """A comparison folder (imu, fused), each mode a run folder of run_source."""
    session = simulated("room-loop", **SESSION)
    out = tmp_path_factory.mktemp("report-compare")
    compare_modes(lambda: open_source(session), MODES, out)
    return session, out


def test_run_report_figure6_equals_eval(compared, tmp_path):
    """The fused run folder's page: Figure-6 tables (final and online) and ATE as iloco.eval's."""
    session, out = compared
    run = out / "fused"
    html_path = tmp_path / "fused.html"
    result = runner.invoke(app, ["report", str(run), "--out", str(html_path), "--times", "3,4,10"])
    assert result.exit_code == 0, result.output
    assert str(html_path) in result.output.replace("\n", "")
    text, page = parse(html_path)
    assert_self_contained(text, page)

    up = up_axis(SessionReader(session).metadata)
    reference = read_tum(run / "reference.tum")
    tables = figure6_tables(page)
    assert set(tables) == {"fused", "fused (online)"}
    for label, name in (("fused", "trajectory.tum"), ("fused (online)", "trajectory_online.tum")):
        estimate = read_tum(run / name)
        expected = drift_table([(reference, estimate)], TIMES, up=up)
        assert tables[label] == expected_rows(expected), label
        # Inside the run the rows hold numbers; past its end they are empty.
        assert [r.runs for r in expected.rows] == [1, 1, 0]
        assert tables[label][0][2] and tables[label][2][2:] == ["", ""]
    ate = next(t for t in page.tables if t["class"] == "ate")["rows"]
    ev = evaluate(reference, read_tum(run / "trajectory.tum"), up=up)
    rmse = ev.as_dict()["ate"]["rmse"]
    assert ate[1][0] == "fused" and ate[1][4] == f"{rmse:.4f}"
    assert ate[2][0] == "fused (online)"
    # Trajectory from above, error over time, RPE, tracking and two timing figures.
    assert len(page.images) >= 6
    for heading in (
        "Figure 7",
        "Error over time",
        "Relative pose error",
        "Timing",
        "Camera–IMU time offset",
        "Loop closures",
    ):
        assert heading in text, heading
    assert "no loop closure yet" in text
    offset = next(t for t in page.tables if t["class"] == "offset")["rows"]
    summary = json.loads((run / "run.json").read_text())["fused"]
    applied = [r for r in offset if r[0] == "applied"][0]
    assert applied[1] == f"{1e3 * summary['time_offset_applied_s']:.2f}"


def test_compare_report_has_every_mode(compared):
    """The comparison's page (default place and times): every mode's Figure-6 table, equal
    to figure6.json, the ATE of compare.json, and each mode's own sections."""
    _, out = compared
    result = runner.invoke(app, ["report", str(out)])
    assert result.exit_code == 0, result.output
    text, page = parse(out / "report.html")
    assert_self_contained(text, page)
    tables = figure6_tables(page)
    figure6 = json.loads((out / "figure6.json").read_text())
    # The overview's table per mode, then again in each mode's own section.
    for mode in MODES:
        rows = [
            [f"{r['time']:g}", str(r["runs"]), *DriftRow(**r).cells()]
            for r in figure6["modes"][mode]["rows"]
        ]
        assert tables[mode] == rows, mode
        assert f"Mode {mode}" in text
    # 4.5 s of run: every row of the paper's 10..60 s is past its end, and the page says so.
    assert all(row[1] == "0" for row in tables["fused"])
    assert "past the end of the run" in text
    assert "figure6.json agrees" in text
    side = figure6_tables(page, "figure6-all")
    assert len(side[None]) == 6
    summary = json.loads((out / "compare.json").read_text())
    ate = {r[0]: r[1] for r in next(t for t in page.tables if t["class"] == "ate")["rows"][1:]}
    for mode in MODES:
        assert ate[mode] == f"{summary['modes'][mode]['ate_rmse_m']:.4f}"


def test_report_without_reference_with_live_keys(compared, tmp_path):
    """No reference: the page says so (no exception); a live session's drops, latency and
    loop records from run.json are shown."""
    _, out = compared
    run = tmp_path / "session"
    shutil.copytree(out / "fused", run)
    (run / "reference.tum").unlink()
    (run / "metrics.json").unlink()
    summary = json.loads((run / "run.json").read_text())
    # The page's clock starts at the first pose of either trajectory.
    t0 = min(
        float(read_tum(run / n).timestamps[0]) for n in ("trajectory.tum", "trajectory_online.tum")
    )
    summary["latency_ms"] = {
        "frame": {"count": 60, "p50": 12.5, "p95": 41.25, "p99": 60.0, "max": 70.0}
    }
    summary["live"] = {"frames_in": 90, "frames_dropped": 7, "imu_dropped": 0}
    summary["loops"] = [{"t": t0 + 2.5, "i": 3, "j": 20}]
    (run / "run.json").write_text(json.dumps(summary))
    path = write_report(run)
    assert path == run / "report.html"
    text, page = parse(path)
    assert_self_contained(text, page)
    assert "no reference trajectory" in text
    assert not figure6_tables(page)
    assert "41.2" in text and "frames_dropped" in text  # p95 printed to 0.1 ms, the drops
    assert "at 2.50 s after the start" in text
    assert "no loop closure yet" not in text
    assert "Timing" in text and "not a live session" not in text


def test_not_a_run_folder_is_a_clear_error(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(NotARunFolder, match="not a run folder"):
        write_report(tmp_path)
    result = runner.invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2
    assert "not a run folder" in result.output and "iloco run" in result.output
    result = runner.invoke(app, ["report", str(tmp_path / "missing")])
    assert result.exit_code == 2 and "does not exist" in result.output
    assert not (tmp_path / "report.html").exists()


def test_unreadable_trajectory_is_stated(tmp_path):
    """A run folder whose files are broken still gives a page that says what is wrong."""
    (tmp_path / "trajectory.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0\n")
    (tmp_path / "run.json").write_text("{not json")
    text, _ = parse(write_report(tmp_path))
    assert "trajectory.tum could not be read" in text and "trajectory.tum:2:" in text
    assert "run.json could not be read" in text
    assert "no reference trajectory" in text


def test_spans_split_at_gaps():
    times = [0.0, 0.1, 0.2, 1.0, 1.1]
    assert _spans(times, 0.3) == [(0.0, pytest.approx(0.2)), (1.0, pytest.approx(0.1))]
    assert _spans([5.0], 0.3) == [(5.0, 1e-3)]
    assert _spans([], 0.3) == []


def test_stats_table_of_percentiles():
    html = _stats_table({"frame": {"p50": 1.25, "p95": 3.0}, "imu": {"p50": 0.5}})
    assert "<th>p95</th>" in html and "1.2" in html and "—" in html
    assert _stats_table({"frames_in": 3}) == ""


def test_report_help_has_examples():
    result = runner.invoke(app, ["report", "--help"], terminal_width=120)
    assert result.exit_code == 0
    assert "Examples" in result.output and "iloco report" in result.output
