"""The shipped Foxglove layout names only what the logs hold."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from engine.mcap_log import read_run
from hvsc.cli import main

LAYOUT = Path(__file__).resolve().parents[2] / "examples" / "foxglove" / "layout.json"
PATH = re.compile(r"^(/[A-Za-z0-9_/]+)\.([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


@pytest.fixture(scope="module")
def layout():
    return json.loads(LAYOUT.read_text())


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    run_out, hil_out = tmp_path_factory.mktemp("run"), tmp_path_factory.mktemp("hil")
    scen = tmp_path_factory.mktemp("sc") / "short.toml"
    scen.write_text("duration_s = 0.3\n")
    assert main(["run", str(scen), "--out", str(run_out), "--no-progress"]) == 0
    assert main(["hil", "--duration", "0.3", "--out", str(hil_out), "--no-progress"]) == 0
    return read_run(run_out / "run.mcap"), read_run(hil_out / "run.mcap")


def _panels(node):
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def _message_paths(layout):
    for panel, cfg in layout["configById"].items():
        for p in cfg.get("paths", []):
            yield panel, p["value"]


def test_every_panel_is_placed_once(layout):
    placed = _panels(layout["layout"])
    assert sorted(placed) == sorted(layout["configById"])
    kinds = {p.split("!")[0] for p in placed}
    assert {"3D", "Plot", "StateTransitions"} <= kinds


def test_every_topic_and_field_the_layout_names_is_in_the_logs(layout, logs):
    run, hil = logs
    for panel, value in _message_paths(layout):
        m = PATH.match(value)
        assert m, f"{panel}: {value!r} is not topic.field[index]"
        topic, name, index = m.group(1), m.group(2), m.group(3)
        logs_with_it = [hil] if topic.startswith("/can/") else [run, hil]
        for log in logs_with_it:
            assert topic in log.schemas, f"{panel}: {topic} not in {log.path}"
            prop = log.schemas[topic]["properties"][name]
            values = log.field(topic, name)
            assert len(values) > 0
            if index is not None:
                assert prop["type"] == "array" and int(index) < prop["maxItems"]
    scene_topics = layout["configById"]["3D!platform"]["topics"]
    for log in (run, hil):
        assert set(scene_topics) <= set(log.scene)
        for topic in scene_topics:
            assert log.scene[topic], f"no {topic} messages in {log.path}"


def test_bus_channel_accounts_for_every_frame(logs):
    _, hil = logs
    bus, frames = hil.channels["/can/bus"], hil.channels["/can/frames"]
    t_frames = frames["t"]
    start = bus["t"] - bus["interval_s"]
    counted = sum(((t_frames >= a) & (t_frames < b)).sum() for a, b in zip(start, bus["t"],
                                                                          strict=True))  # fmt: skip
    assert bus["frames"].sum() == counted
    classes = sum(bus[k] for k in bus if k.endswith("_frames") and k != "frames")
    fates = sum(bus[k] for k in bus if k.endswith("_fate"))
    assert (classes == bus["frames"]).all() and (fates == bus["frames"]).all()
    assert (bus["sync_frames"] > 0).all() and (bus["tpdo_frames"] > 0).all()
    assert ((bus["load_pct"] > 0) & (bus["load_pct"] < 100)).all()
