"""Reports read at a glance: every plot there, events marked where they
happened, report.html one self-contained file whose images decode and whose
tables hold the expected rows; several logs overlaid."""

from __future__ import annotations

import base64
import io
import shutil
import subprocess
from html.parser import HTMLParser

import matplotlib.image as mpimg
import numpy as np
import pytest

from engine.mcap_log import read_run
from hvsc.cli import main
from hvsc.plots import run_events

SCENARIO = """duration_s = 2.0
[disturbance]
torque_step_time_s = 1.2
torque_step_nm = [300.0, 0.0, 0.0]
[fault]
leg = 2
time_s = 0.8
valve = "float"
"""


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    scen = d / "fault.toml"
    scen.write_text(SCENARIO)
    assert main(["run", str(scen), "--out", str(d / "out"), "--no-progress"]) == 0
    return d / "out"


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a.get("src") or "")
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)


def test_events_come_from_the_log_at_the_times_they_happened(fault_run):
    ev = run_events(read_run(fault_run / "run.mcap"))
    kinds = {(e.kind, round(e.t, 3)) for e in ev}
    assert ("fault", 0.8) in kinds and ("disturbance", 1.2) in kinds
    lost = [e for e in ev if e.kind == "lost"]
    assert [e.label for e in lost] == ["drive 2 lost"] and abs(lost[0].t - 0.8) < 2e-3
    assert any(e.kind == "mode" and e.label == "three legs" for e in ev)


def test_html_is_self_contained_images_decode_tables_hold_their_rows(fault_run):
    page = _Page()
    page.feed((fault_run / "report.html").read_text())
    names = {p.stem for p in fault_run.glob("*.png")}
    assert {
        "tracking",
        "error",
        "forces",
        "pressures",
        "sliding_surface",
        "valves",
        "structure",
        "cycle_time",
    } <= names
    assert len(page.images) == len(names)
    for src in page.images:
        assert src.startswith("data:image/png;base64,")  # nothing to fetch beside the page
        img = mpimg.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])), format="png")
        assert img.shape[0] > 200 and img.shape[1] > 400 and np.ptp(img) > 0  # not blank
    by_head = {t[0][0]: t for t in page.tables if t and t[0]}
    assert [r[0] for r in by_head["axis"][1:4]] == ["psi", "theta", "phi"]
    targets = by_head["target"]
    assert any(r[1].endswith(" %") for r in targets[1:])
    assert "`" not in "".join(page.text)  # no Markdown leaking into the page


def test_two_logs_are_overlaid_one_colour_per_run(fault_run, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(fault_run, other)
    assert (
        main(
            [
                "report",
                str(fault_run / "run.mcap"),
                str(other / "run.mcap"),
                "--out",
                str(tmp_path / "cmp"),
            ]
        )
        == 0
    )
    for name in ("compare_response", "compare_error"):
        img = mpimg.imread(tmp_path / "cmp" / f"{name}.png")
        assert img.shape[1] > 400
    page = _Page()
    page.feed((tmp_path / "cmp" / "report.html").read_text())
    run_rows = [t for t in page.tables if t and t[0] and t[0][0] == "run"][0][1:]
    assert len(run_rows) == 2 and all("vsc / fault" in r[0] for r in run_rows)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="headless Chromium not installed")
def test_chromium_renders_the_report(fault_run, tmp_path):
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1200,3000",
            (fault_run / "report.html").as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    img = mpimg.imread(shot)
    assert img.shape[0] >= 3000 and np.ptp(img) > 0
