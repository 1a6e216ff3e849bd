"""Reports read at a glance: every plot there, events marked where they
happened, report.html one self-contained file whose images decode and whose
tables hold the expected rows; several logs overlaid."""

from __future__ import annotations

import base64
import io
import itertools
import json
import shutil
from html.parser import HTMLParser

import matplotlib.image as mpimg
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.mcap_log import read_run
from hvsc.cli import main
from hvsc.plots import run_events

from .chromium import Browser, chromium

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
    # the drive is lost to the controller once diagnosed (default 2 ms), within a cycle
    from engine.scenario import FaultConfig

    t_known = 0.8 + FaultConfig().diagnosis_delay_s
    assert [e.label for e in lost] == ["drive 2 lost"] and abs(lost[0].t - t_known) < 1.5e-3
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


def test_a_short_log_says_how_much_of_the_scenario_it_holds(fault_run, tmp_path):
    """A log cut at 60 % and recovered is a whole file again but holds only
    part of the 2 s scenario: the report says how much and meets no target
    on more than that; the whole run's log holds all of it."""
    whole = json.loads((fault_run / "metrics.json").read_text())["log"]
    assert not whole["truncated"] and whole["coverage_pct"] == pytest.approx(100.0)
    cut = tmp_path / "cut.mcap"
    data = (fault_run / "run.mcap").read_bytes()
    cut.write_bytes(data[: int(0.6 * len(data))])
    assert main(["report", "--recover", str(cut), "--out", str(tmp_path / "r")]) == 0
    t = read_run(cut).field("/platform/state", "t")
    lg = json.loads((tmp_path / "r" / "metrics.json").read_text())["log"]
    assert lg["truncated"] and not lg["file_cut"]  # whole again, still short
    assert lg["logged_s"] == pytest.approx(t[-1] + 1e-3) and t[-1] < 1.9
    assert lg["coverage_pct"] == pytest.approx(100 * (t[-1] + 1e-3) / 2.0)
    page = _Page()
    page.feed((tmp_path / "r" / "report.html").read_text())
    targets = next(t for t in page.tables if t and t[0] and t[0][0] == "target")
    assert targets[1][0] == "the whole scenario logged" and targets[1][2] == "no"
    assert f"of 2.000 s ({lg['coverage_pct']:.1f} %)" in targets[1][1]
    assert all(
        r[2] in ("no", f"yes, on the first {lg['logged_s']:.3f} s only") for r in targets[1:]
    )
    assert "ends early" in "".join(page.text)


@settings(max_examples=12, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.0, 2.0), st.sampled_from(["fault", "mode", "lost", "recovered"]),
                  st.text("abcdefgh ", min_size=1, max_size=60)),
        min_size=1, max_size=30,
    )
)  # fmt: skip
def test_event_labels_neither_overlap_nor_collapse_the_panels(events):
    """Any number of events, at any spacing, with labels of any length: the
    panels keep their size (no "axes sizes collapsed to zero") and no two
    drawn labels overlap."""
    import warnings

    import matplotlib.pyplot as plt

    from hvsc.plots import Event, figure, mark_events

    ev = sorted((Event(t, kind, label) for t, kind, label in events), key=lambda e: e.t)
    fig, axs = figure(3, 1.7)
    for ax in axs[:, 0]:
        ax.plot([0.0, 2.0], [0.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the layout's collapse warning fails the test
        mark_events(axs[:, 0], ev)
        fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    for ax in axs[:, 0]:
        assert ax.get_window_extent().height > 100  # px at 100 dpi, of 170 asked
    boxes = [t.get_window_extent(renderer) for t in axs[0, 0].texts]
    assert boxes
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b)
    plt.close(fig)


def test_zero_counts_get_no_bar_on_the_log_axis(tmp_path):
    from engine.mcap_log import RunLog
    from hvsc.run_plots import frame_classes

    classes = {"ok": 1200, "corrupted": 0, "late": 3, "unknown": 0}
    summary = {"json": json.dumps({"frames_by_class": classes})}
    log = RunLog(tmp_path / "x.mcap", channels={}, metadata={"hil_summary": summary}, schemas={})
    fig = frame_classes(log, [], None, {})
    ax = fig.axes[0]
    heights = {
        t.get_text(): p.get_height() for t, p in zip(ax.get_xticklabels(), ax.patches, strict=True)
    }
    assert heights["ok"] == 1200 and heights["late"] == 3
    assert all(np.isnan(heights[k]) for k in ("corrupted", "unknown"))
    assert sorted(t.get_text() for t in ax.texts) == ["0", "0", "1200", "3"]


def test_the_sliding_surface_title_has_the_integral_term(fault_run):
    from hvsc.run_plots import surface_title

    gains = {"lambda_per_s": [60.0] * 3, "integral_per_s2": [900.0] * 3,
             "integral_limit_rad_s": 1e-4}  # fmt: skip
    title = surface_title(gains)
    assert "s = edot + Lambda e + Lambda_I int e" in title and "Lambda_I = 900, 900, 900" in title
    assert surface_title({"lambda_per_s": [5.0] * 3}).startswith(
        "Sliding variable s = edot + Lambda e ("
    )


def test_the_latency_plot_measures_from_the_point_hil_json_does(tmp_path):
    """The plot's per-cycle latencies (from the logged frames) and hil.json's
    median / p99 / max (from the link's own clock) agree to their 0.1 us
    rounding: both from the SYNC's issue at the cycle start."""
    from hvsc.run_plots import sync_to_tpdo_us

    out = tmp_path / "hil"
    assert main(["hil", "--duration", "0.3", "--out", str(out), "--no-progress"]) == 0
    lat = sync_to_tpdo_us(read_run(out / "run.mcap"))
    hj = json.loads((out / "hil.json").read_text())
    got = {k: v for k, v in _flat(hj).items() if k.endswith(("sync_to_tpdo_median_us",
           "sync_to_tpdo_p99_us", "sync_to_tpdo_max_us"))}  # fmt: skip
    assert len(got) == 3 and lat.size >= 140  # 0.3 s at the [hil] 500 Hz
    for key, value in got.items():
        mine = {"median": np.median(lat), "p99": np.percentile(lat, 99), "max": lat.max()}
        assert mine[key.split("_")[-2]] == pytest.approx(value, abs=0.06), key


def _flat(d, prefix=""):  # type: ignore[no-untyped-def]
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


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


PAGE_FACTS = """JSON.stringify({
  images: [...document.images].map(i => ({ok: i.complete && i.naturalWidth > 0,
    width: i.getBoundingClientRect().width, natural: i.naturalWidth})),
  page: document.documentElement.scrollWidth, view: document.documentElement.clientWidth,
  tables: [...document.querySelectorAll("table")].map(t => t.getBoundingClientRect().right),
  font: Math.min(...[...document.querySelectorAll("td, th, p")].map(
    e => parseFloat(getComputedStyle(e).fontSize))),
})"""


def _facts(browser, page):  # type: ignore[no-untyped-def]
    browser.events.clear()
    browser.open(page.as_uri())
    return json.loads(browser.evaluate(PAGE_FACTS)), browser.errors()


@pytest.mark.skipif(
    chromium() is None, reason="headless Chromium not installed (make test installs it)"
)
def test_chromium_shows_every_image_without_errors_at_laptop_width(fault_run, tmp_path):
    """report.html (one run) and a comparison of two runs, in a real
    browser at 1366 x 768: every image decoded and shown, no console error,
    nothing wider than the window, text at 12 px or more. A page with a
    broken image and a console error shows that the checks can fail."""
    assert main(["report", str(fault_run / "run.mcap"), str(fault_run / "run.mcap"),
                 "--out", str(tmp_path / "cmp")]) == 0  # fmt: skip
    bad = tmp_path / "bad.html"
    bad.write_text("<img src='missing.png'><script>console.error('boom')</script>")
    browser = Browser(tmp_path / "profile", 1366, 768)
    try:
        facts, errors = _facts(browser, bad)
        assert not facts["images"][0]["ok"] and any("boom" in e for e in errors)
        for page in (fault_run / "report.html", tmp_path / "cmp" / "report.html"):
            facts, errors = _facts(browser, page)
            assert errors == [], page
            assert len(facts["images"]) >= 8 and all(i["ok"] for i in facts["images"]), page
            assert all(0 < i["width"] <= facts["view"] for i in facts["images"]), page
            assert facts["page"] <= facts["view"], page  # no sideways scrolling
            assert facts["tables"] and max(facts["tables"]) <= facts["view"], page
            assert facts["font"] >= 12, page
    finally:
        browser.close()


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 600), seed=st.integers(0, 2**31))
def test_the_master_events_table_lists_the_first_rows_and_counts_the_rest(n, seed):
    """hil.json's events (any number, a fuzzed bus logs thousands): the
    report lists the first MAX_EVENT_ROWS in order and says how many it
    left to hil.json; no events, no section."""
    from types import SimpleNamespace

    from hvsc.report import MAX_EVENT_ROWS, hil_sections

    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 10.0, n))
    what = ["lost", "back", "restart", "intruding RPDO", "fault reset"]
    events = [{"t": float(ti), "node": int(rng.integers(0, 5)), "what": what[int(rng.integers(5))]}
              for ti in t]  # fmt: skip
    log = SimpleNamespace(metadata={"hil_summary": {"json": json.dumps({"events": events})}})
    got = dict(hil_sections(log))  # type: ignore[arg-type]
    if n == 0:
        assert "Master's events" not in got
        return
    header, *rows = got["Master's events"]
    assert header == ["t [s]", "node", "event"]
    listed = min(n, MAX_EVENT_ROWS)
    expect = [[f"{e['t']:.3f}", str(e["node"]), e["what"]] for e in events[:listed]]
    assert rows[:listed] == expect
    assert rows[listed:] == (
        [] if n <= MAX_EVENT_ROWS else [["...", "", f"{n - listed} more in hil.json"]]
    )
