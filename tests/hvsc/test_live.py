"""The live view (hvsc.live) through a real Foxglove WebSocket client.

The waits below are guards against a hung server (generous, never a speed
assertion); what is asserted is what the client received against the log.
"""

from __future__ import annotations

import dataclasses
import json
import threading

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from engine.closed_loop import EVENTS_TOPIC, run_closed_loop
from engine.mcap_log import CHANNELS, RunLogWriter, read_run
from engine.metrics import compute_metrics
from engine.scenario import DisturbanceConfig
from engine.scene import ENTITIES, PLATFORM_TF, SCENE_CHANNELS, SceneSpec
from hvsc.live import LiveView, live_address
from plant.kinematics import leg_lengths

from .foxglove_client import FoxgloveClient

GUARD_S = 120.0
EPOCH_NS = 1_800_000_000_000_000_000
TAU = [300.0, -200.0, 100.0]


def _scenario(default_scenario, duration_s=1.2):
    # No scenario torque step inside the run: the live one is the only one.
    return dataclasses.replace(default_scenario, duration_s=duration_s)


class _WaitingView(LiveView):
    """At 0.4 s the loop waits until the client's torque step has reached
    the server: a loaded machine cannot let the run end before it."""

    waited = False

    def after_block(self, rows, a, b, control):
        if not self.waited and control.t >= 0.4:
            self.waited = True
            _wait(lambda: not self.requests.empty(), GUARD_S)
        super().after_block(rows, a, b, control)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory, default_scenario):
    sc = _scenario(default_scenario)
    path = tmp_path_factory.mktemp("live") / "run.mcap"
    view = _WaitingView("127.0.0.1", 0, sc, EPOCH_NS)
    url = f"ws://127.0.0.1:{view.port}"
    n_channels = len(view.channels)
    main = FoxgloveClient(url).start()
    slow = FoxgloveClient(url, read=False).start()
    gone = FoxgloveClient(url).start()
    assert view.wait_for_subscriptions(3 * n_channels, GUARD_S)
    gone.ws.close()  # a client that leaves before the run starts sending
    main.set_parameter("vsc.boundary_layer_rad_s", [0.08, 0.08, 0.08])
    main.set_parameter("vsc.lambda_per_s", [1e9, 60.0, 60.0])  # out of range: refused
    assert main.subscribed.wait(GUARD_S)
    main.call("/drive_fault", {"leg": 9, "fail_safe": "melt"}, call_id=8)  # refused at once

    def step_later():  # while the run goes: after 20 states (0.4 s)
        if _wait(lambda: sum(m.topic == "/platform/state" for m in main.messages) >= 20, GUARD_S):
            main.call("/torque_step", {"tau_nm": TAU}, call_id=7)

    stepper = threading.Thread(target=step_later, daemon=True)
    stepper.start()
    try:
        with RunLogWriter(path, epoch_ns=EPOCH_NS) as log:
            log.add_scene(SceneSpec.from_scenario(sc))
            result = run_closed_loop(sc, log=log, live=view, show_progress=False)
        complete = _wait(lambda: len(main.messages) >= _expected(path), GUARD_S)
        _wait(lambda: 7 in main.responses, GUARD_S)
    finally:
        view.close()
        for c in (main, slow):
            c.close()
    return sc, path, result, main, complete


def _wait(cond, timeout_s):
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _expected(path):
    """Messages the live view sends for a log: every channel at 50 Hz."""
    log = read_run(path)
    n = len(log.scene[ENTITIES])
    return (
        n * (len(CHANNELS) + 3)
        + len(log.scene.get("/scene/structure", []))
        + len(log.channels.get(EVENTS_TOPIC, {}).get("t", []))
    )


def _raw(path):
    out = {}
    with open(path, "rb") as fh:
        for _, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            out[(ch.topic, m.log_time)] = m.data
    return out


def test_client_receives_the_logged_messages(live_run):
    sc, path, _, client, complete = live_run
    assert complete, "the client did not receive every message"
    logged = _raw(path)
    topics = {m.topic for m in client.messages}
    assert topics >= set(CHANNELS) | set(SCENE_CHANNELS) | {EVENTS_TOPIC}
    for m in client.messages:
        assert orjson.loads(m.data) == orjson.loads(logged[(m.topic, m.log_time)]), m.topic
    # 50 Hz of every row channel over 1.2 s.
    assert sum(m.topic == "/platform/state" for m in client.messages) == 60
    schemas = {c["topic"]: c for c in client.channels.values()}
    assert schemas[ENTITIES]["schemaName"] == "foxglove.SceneUpdate"
    assert schemas[PLATFORM_TF]["schemaName"] == "foxglove.FrameTransform"
    assert all(c["encoding"] == "json" for c in schemas.values())


def test_live_scene_matches_the_live_state(live_run):
    sc, _, _, client, _ = live_run
    state = {m.log_time: orjson.loads(m.data) for m in client.messages
             if m.topic == "/platform/state"}  # fmt: skip
    scenes = [m for m in client.messages if m.topic == ENTITIES]
    assert len(scenes) == len(state)
    for m in scenes:
        (legs,) = orjson.loads(m.data)["entities"]
        ends = np.array([[[p["x"], p["y"], p["z"]] for p in ln["points"]] for ln in legs["lines"]])
        lengths = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
        q = state[m.log_time]["q"]
        np.testing.assert_allclose(lengths, leg_lengths(sc.plant.geometry, q), atol=2e-5)


def test_live_changes_are_logged_applied_and_refused_out_of_range(live_run, default_scenario):
    sc, path, result, client, _ = live_run
    log = read_run(path)
    ev = log.channels[EVENTS_TOPIC]
    details = [json.loads(d) for d in ev["detail"]]
    kinds = list(ev["kind"])
    assert kinds.count("parameter") == 1  # the out-of-range Lambda never reached the loop
    assert kinds.count("torque_step") == 1 and "drive_fault" not in kinds
    assert not any("refused" in d for d in details)
    assert 8 not in client.responses and 7 in client.responses  # the bad fault call failed
    failures = [t for t in client.texts if t["op"] == "serviceCallFailure"]
    assert [f["callId"] for f in failures] == [8]
    values = [t for t in client.texts if t["op"] == "parameterValues"]
    assert any(p["name"] == "vsc.boundary_layer_rad_s" and p["value"] == [0.08] * 3
               for v in values for p in v["parameters"])  # fmt: skip
    # The boundary layer was set before the start (it applies at t = 0); the
    # torque step came while the run went and took effect at its logged
    # time: the run is the offline run of a scenario with both, to the bit.
    t_step = float(ev["t"][kinds.index("torque_step")])
    assert float(ev["t"][kinds.index("parameter")]) == 0.0
    assert 0.3 < t_step < sc.duration_s
    t = log.field("/controller/torque", "t")
    tau_ext = log.field("/controller/torque", "tau_ext")
    on = t >= t_step - 1e-9
    np.testing.assert_array_equal(tau_ext[on], np.tile(TAU, (on.sum(), 1)))
    assert not tau_ext[~on].any()
    offline = dataclasses.replace(
        sc, disturbance=DisturbanceConfig(torque_step_time_s=t_step, torque_step_nm=tuple(TAU)),
        vsc=dataclasses.replace(sc.vsc, boundary_layer_rad_s=(0.08, 0.08, 0.08)),
    )  # fmt: skip
    rows = run_closed_loop(offline, show_progress=False).rows
    np.testing.assert_array_equal(result.rows.x, rows.x)
    # ... and the report lists the changes.
    events = compute_metrics(log)["live_events"]
    assert [e["kind"] for e in events] == kinds
    assert events[0]["detail"] == {"name": "boundary_layer_rad_s", "value": [0.08] * 3}


def _log_scenario(log, scenario):  # type: ignore[no-untyped-def]
    """The run's metadata as hvsc run logs it: the scenario the metrics judge by."""
    from pathlib import Path

    from engine.closed_loop import make_controller
    from hvsc.run_cmd import run_metadata

    for name, data in run_metadata(scenario, Path("none.toml"), make_controller(scenario)).items():
        log.add_metadata(name, data)


def test_a_live_drive_fault_is_judged_as_the_scenarios(tmp_path, default_scenario):
    """A client fails drive 2 (float) during a direct run: the run is, to the
    bit, the offline run with that fault in its scenario at the logged time,
    and its report judges it alike: the same fault and safety sections (the
    floating leg's chambers at tank exempt from the 0.5 MPa margin, so both
    safe), the only difference where the fault came from."""
    from engine.scenario import FaultConfig

    sc = _scenario(default_scenario, 1.0)
    view = _WaitingView("127.0.0.1", 0, sc, EPOCH_NS)
    client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()

    def fail_later():  # while the run goes: after 20 states (0.4 s)
        if _wait(lambda: sum(m.topic == "/platform/state" for m in client.messages) >= 20,
                 GUARD_S):  # fmt: skip
            client.call("/drive_fault", {"leg": 2, "fail_safe": "float"}, call_id=1)

    try:
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        assert _wait(lambda: "/drive_fault" in client.services, GUARD_S)
        threading.Thread(target=fail_later, daemon=True).start()
        with RunLogWriter(tmp_path / "live.mcap", epoch_ns=EPOCH_NS) as log:
            _log_scenario(log, sc)
            live = run_closed_loop(sc, log=log, live=view, show_progress=False)
    finally:
        view.close()
        client.close()
    m_live = compute_metrics(read_run(tmp_path / "live.mcap"))
    (event,) = m_live["live_events"]
    assert event["kind"] == "drive_fault" and "refused" not in event["detail"]
    t_fault = event["t_s"]
    assert 0.4 <= t_fault < sc.duration_s
    offline = dataclasses.replace(sc, fault=FaultConfig(leg=2, time_s=t_fault, valve="float"))
    with RunLogWriter(tmp_path / "offline.mcap", epoch_ns=EPOCH_NS) as log:
        _log_scenario(log, offline)
        rows = run_closed_loop(offline, log=log, show_progress=False).rows
    np.testing.assert_array_equal(live.rows.x, rows.x)
    m_off = compute_metrics(read_run(tmp_path / "offline.mcap"))
    assert m_live["fault"] == {**m_off["fault"], "source": "live"}
    assert m_off["fault"]["source"] == "scenario" and m_off["fault"]["time_s"] == t_fault
    assert m_live["safety"] == m_off["safety"] and m_live["safety"]["safe"]
    assert m_live["safety"]["failed_leg_chamber_min_mpa"] < 0.5  # judged active: unsafe


def test_live_view_without_changes_leaves_the_run_unchanged(default_scenario):
    sc = _scenario(default_scenario, 0.3)
    view = LiveView("127.0.0.1", 0, sc, EPOCH_NS, pace=False)
    try:
        live = run_closed_loop(sc, live=view, show_progress=False).rows
    finally:
        view.close()
    plain = run_closed_loop(sc, show_progress=False).rows
    np.testing.assert_array_equal(live.x, plain.x)
    np.testing.assert_array_equal(live.u, plain.u)


def test_a_client_that_stops_reading_never_stalls_the_run(default_scenario):
    """A client that subscribed and never reads again, with a backlog of 8
    messages and 25 samples of 12 channels sent: the server drops what does
    not fit (never blocks the loop); the run ends and is the offline run."""
    sc = _scenario(default_scenario, 0.5)
    view = LiveView("127.0.0.1", 0, sc, EPOCH_NS, backlog=8, record=True)
    slow = FoxgloveClient(f"ws://127.0.0.1:{view.port}", read=False).start()
    try:
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        live = run_closed_loop(sc, live=view, show_progress=False).rows
    finally:
        view.close()
        slow.close()
    assert len(view.published) == 25 * (len(CHANNELS) + 3) + 1  # + the structure at t = 0
    assert len(slow.messages) < len(view.published)
    plain = run_closed_loop(sc, show_progress=False).rows
    np.testing.assert_array_equal(live.x, plain.x)


@pytest.mark.parametrize("text", ["", "host:", "x:99999", ":-1", "a:b"])
def test_bad_live_addresses_are_refused(text):
    import argparse

    with pytest.raises(argparse.ArgumentTypeError):
        live_address(text)


def test_live_address_defaults_to_loopback():
    assert live_address("8765") == ("127.0.0.1", 8765)
    assert live_address("0.0.0.0:9000") == ("0.0.0.0", 9000)


def test_cli_runs_live_and_refuses_live_fast_realtime_hil(tmp_path, capsys):
    from hvsc.cli import main

    scen = tmp_path / "short.toml"
    scen.write_text("duration_s = 0.2\n")
    out = tmp_path / "run"
    assert main(["run", str(scen), "--out", str(out), "--live", "127.0.0.1:0", "--live-fast"]) == 0
    err = capsys.readouterr().err
    assert "live on ws://127.0.0.1:" in err and "as fast as possible" in err
    log = read_run(out / "run.mcap")
    assert log.metadata["live"]["paced"] == "False"
    hil = ["hil", "--mode", "realtime", "--live", "9", "--out", str(tmp_path / "h")]
    # Live over SocketCAN is a live run like any (its drive process's history
    # in shared memory: tests/hvsc/test_live_realtime.py): only the bus check
    # refuses a CAN interface this machine does not have.
    assert main([*hil, "--bus", "socketcan:hvsc-no-such0"]) == 2
    err = capsys.readouterr().err
    assert "no CAN interface 'hvsc-no-such0'" in err and "--live" not in err
    assert main([*hil, "--live-fast"]) == 2
    assert "paced by its own clock" in capsys.readouterr().err


def test_hil_lockstep_runs_live(tmp_path, capsys):
    from hvsc.cli import main

    out = tmp_path / "hil"
    args = ["hil", "--duration", "0.2", "--out", str(out), "--no-progress"]
    assert main([*args, "--live", "127.0.0.1:0", "--live-fast"]) == 0
    assert "hvsc hil: live on ws://127.0.0.1:" in capsys.readouterr().err
    log = read_run(out / "run.mcap")
    assert log.metadata["live"]["paced"] == "False"
    assert len(log.channels["/can/frames"]["t"]) > 0 and log.scene[ENTITIES]


class _NmtView(LiveView):
    """Changes wait for the first block at 0.3 s or later (until then the
    view only publishes), and that block (only that one: the run drains the
    view's events, so a wait on every later block took GUARD_S each, and a
    CI run sat in it for 20 minutes) waits until the client's call has
    reached the server: when it applies is simulation time, not the load.
    Unpaced, and every block's row is sent (not one per 20 ms of wall time
    within a CPU budget): what the client gets does not depend on the load,
    and the frames since the last row are fewer than MAX_LIVE_FRAMES."""

    def _fast_turn(self):
        return True

    waited = False

    def after_block(self, rows, a, b, control):
        if control.t < 0.3:
            self._publish(rows, a, b)  # (not paced: pace=False)
            return
        if not self.waited:  # the first such block only: the run takes its events away
            _wait(lambda: not self.requests.empty() or self.events, GUARD_S)
            self.waited = True
        super().after_block(rows, a, b, control)


def test_nmt_stop_over_a_live_hil_run_stops_the_drive(tmp_path, default_scenario):
    """A client stops drive 2 with the ``nmt`` service in a lockstep run: the
    log has the event, the NMT frame on the wire at its time, no PDO of the
    drive and a heartbeat that is not operational until the master has
    brought it back; the client saw the raw frames live; the run is the
    offline run with the same NMT as a scenario fault at the logged time."""
    from engine.hil_params import BusFault, HilParams
    from hil import protocol as p
    from hil.framelog import BUS_TOPIC, FRAMES_TOPIC
    from hil.run import run_lockstep, with_rate

    sc = dataclasses.replace(default_scenario, duration_s=0.6, disturbance=DisturbanceConfig())
    sc = with_rate(sc, HilParams().rate_hz)  # the loop's period, as hvsc hil gives the view
    path = tmp_path / "hil.mcap"
    # A backlog the run cannot fill: a client behind on a loaded machine loses no frame.
    view = _NmtView("127.0.0.1", 0, sc, EPOCH_NS, pace=False, hil=True, backlog=1_000_000)
    client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()
    try:
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        _wait(lambda: "/nmt" in client.services, GUARD_S)
        client.call("/nmt", {"command": "explode", "node": 9}, call_id=3)  # refused at once
        client.call("/nmt", {"command": "stop", "node": 2}, call_id=4)
        with RunLogWriter(path, epoch_ns=EPOCH_NS) as log:
            live = run_lockstep(sc, HilParams(), log=log, live=view, show_progress=False)
        _wait(lambda: 4 in client.responses, GUARD_S)
    finally:
        view.close()
        client.close()
    log = read_run(path)
    ev = log.channels[EVENTS_TOPIC]
    assert list(ev["kind"]) == ["nmt"]
    assert json.loads(ev["detail"][0]) == {"command": "stop", "node": 2}
    t_nmt = float(ev["t"][0])
    assert 0.3 <= t_nmt < sc.duration_s
    assert [f["callId"] for f in client.texts if f["op"] == "serviceCallFailure"] == [3]
    frames = log.channels["/can/frames"]
    t, ids, data = frames["t"], frames["id"], list(frames["data"])
    nmt = np.flatnonzero((ids == p.NMT_ID) & (t >= 0))  # start-up's are before 0
    assert [data[k] for k in nmt] == ["0202", "8002", "0102"]  # ours, the master's recovery
    stop, restart = t[nmt[0]], t[nmt[2]]
    assert frames["node"][nmt[0]] != 0 and t_nmt <= stop < t_nmt + 2e-3
    # Drive 2 stops its PDOs until the master has brought it back (pre-operational,
    # reconfigured, started), and its heartbeat says it is not operational meanwhile.
    tpdo = t[ids == p.TPDO1_BASE + 2]
    assert not ((tpdo > stop) & (tpdo < restart)).any()
    assert (tpdo < stop).sum() >= 150 and (tpdo > restart).any()  # every cycle before
    hb = [d for tk, i, d in zip(t, ids, data, strict=True)
          if i == p.HEARTBEAT_BASE + 2 and stop < tk < restart]  # fmt: skip
    assert hb and f"{p.NMT_OPERATIONAL:02x}" not in hb
    # The raw frames live on the log's own channel: each message is the log's
    # message of that frame (same log time, same decoded JSON), the NMT among them.
    _same_frames_as_the_log(client, path, FRAMES_TOPIC)
    sent = [orjson.loads(m.data) for m in client.messages if m.topic == FRAMES_TOPIC]
    assert any(m["t"] == stop and m["id"] == 0 and m["data"] == "0202" for m in sent)
    # The bus live, as the log writes /can/bus: one message per row sent, the
    # intervals back to back from t = 0, each counting the log's frames that
    # ended in it (the TPDOs by the protocol's identifiers), its load the
    # run's measured one over the time they cover.
    bus = [orjson.loads(m.data) for m in client.messages if m.topic == BUS_TOPIC]
    assert len(bus) >= 5  # 7: the rows sent 0.1 s apart, the first at 0
    tpdo_ids = [b + n for b in (p.TPDO1_BASE, p.TPDO2_BASE) for n in (1, 2, 3, 4)]
    t0 = 0.0
    for m in bus:
        assert m["t"] - m["interval_s"] == pytest.approx(t0, abs=1e-12)
        inside = (t >= t0) & (t < m["t"])
        assert m["frames"] == inside.sum()
        assert m["tpdo_frames"] == np.isin(ids[inside], tpdo_ids).sum()
        assert m["nmt_frames"] == (ids[inside] == p.NMT_ID).sum()
        t0 = m["t"]
    busy = sum(m["load_pct"] * m["interval_s"] for m in bus) / t0
    assert busy == pytest.approx(live.summary()["bus_load_measured_pct"], rel=0.1)
    # Every frame from t = 0 to the last row sent went out live (fewer than
    # MAX_LIVE_FRAMES per row).
    t_last = max(orjson.loads(m.data)["t"] for m in client.messages if m.topic == "/platform/state")
    assert view.frames_dropped == 0
    assert sorted(m["t"] for m in sent if m["t"] < t_last) == sorted(t[(t >= 0) & (t < t_last)])
    fault = BusFault(kind="nmt", command=0x02, target=2, start_s=t_nmt)
    offline = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    np.testing.assert_array_equal(live.run.rows.x, offline.run.rows.x)


def test_a_live_drive_fault_over_a_lockstep_hil_run_is_the_scenarios(tmp_path, default_scenario):
    """A client fails drive 2 in a lockstep run (and asks drive 4, built to
    block, to float: refused, with the reason): the drive faults on its own,
    the master learns it from the bus; the run is, to the bit, the offline
    run with that [fault] at the logged time, and is judged alike."""
    from engine.hil_params import HilParams
    from engine.scenario import FaultConfig
    from hil.run import run_lockstep, with_rate

    sc = dataclasses.replace(default_scenario, duration_s=0.6, disturbance=DisturbanceConfig())
    sc = with_rate(sc, HilParams().rate_hz)
    view = _NmtView("127.0.0.1", 0, sc, EPOCH_NS, pace=False, hil=True)
    client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()
    try:
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        assert _wait(lambda: "/drive_fault" in client.services, GUARD_S)
        client.call("/drive_fault", {"leg": 4, "fail_safe": "float"}, call_id=1)
        client.call("/drive_fault", {"leg": 2, "fail_safe": "float"}, call_id=2)
        assert _wait(lambda: len(client.responses) == 2, GUARD_S)
        with RunLogWriter(tmp_path / "live.mcap", epoch_ns=EPOCH_NS) as log:
            _log_scenario(log, sc)
            live = run_lockstep(sc, HilParams(), log=log, live=view, show_progress=False)
    finally:
        view.close()
        client.close()
    m_live = compute_metrics(read_run(tmp_path / "live.mcap"))
    refused, taken = sorted(m_live["live_events"], key=lambda e: e["detail"]["leg"], reverse=True)
    assert "built to block" in refused["detail"]["refused"] and "refused" not in taken["detail"]
    t_fault = taken["t_s"]
    assert 0.3 <= t_fault < sc.duration_s
    offline_sc = dataclasses.replace(sc, fault=FaultConfig(leg=2, time_s=t_fault, valve="float"))
    with RunLogWriter(tmp_path / "offline.mcap", epoch_ns=EPOCH_NS) as log:
        _log_scenario(log, offline_sc)
        offline = run_lockstep(offline_sc, HilParams(), log=log, show_progress=False)
    np.testing.assert_array_equal(live.run.rows.x, offline.run.rows.x)
    assert live.summary()["emcy"] == offline.summary()["emcy"] != []  # the drive's own report
    m_off = compute_metrics(read_run(tmp_path / "offline.mcap"))
    assert m_live["fault"] == {**m_off["fault"], "source": "live"}
    assert m_live["safety"] == m_off["safety"]


def test_nmt_over_a_live_real_time_hil_run(tmp_path, default_scenario):
    """The real-time mode live (on the wall clock, so only what the log
    says is asserted): a client sees the state and the raw frames, its NMT
    stop goes out on the master's socket after the logged event and drive 2
    answers no SYNC from then until the master has restarted it (a torque
    step and a drive fault: tests/hvsc/test_live_realtime.py)."""
    from engine.hil_params import HilParams
    from hil import protocol as p
    from hil.framelog import BUS_TOPIC, FRAMES_TOPIC
    from hil.realtime import run_realtime
    from hil.run import with_rate

    sc = dataclasses.replace(default_scenario, duration_s=1.0, disturbance=DisturbanceConfig())
    sc = with_rate(sc, HilParams().rate_hz)
    path = tmp_path / "rt.mcap"
    view = LiveView("127.0.0.1", 0, sc, EPOCH_NS, hil=True)
    client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()

    def stop_later():
        if _wait(lambda: sum(m.topic == "/platform/state" for m in client.messages) >= 5, GUARD_S):
            client.call("/nmt", {"command": "stop", "node": 2}, call_id=2)

    caller = threading.Thread(target=stop_later, daemon=True)
    try:
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        caller.start()
        with RunLogWriter(path, epoch_ns=EPOCH_NS) as log:
            run_realtime(sc, HilParams(), "virtual", log=log, live=view)
            log.add_channel(EVENTS_TOPIC, {"type": "object"})
            log.write_messages(view.take_events(float("inf")))
    finally:
        view.close()
        client.close()
    log = read_run(path)
    ev = log.channels[EVENTS_TOPIC]
    if "nmt" not in list(ev["kind"]):
        pytest.skip("the run ended before the client's call arrived (a loaded machine)")
    t_nmt = float(ev["t"][list(ev["kind"]).index("nmt")])
    frames = log.channels["/can/frames"]
    t, ids, data = frames["t"], frames["id"], list(frames["data"])
    sent = [k for k in np.flatnonzero((ids == p.NMT_ID) & (t >= 0)) if data[k] == "0202"]
    assert len(sent) == 1 and t[sent[0]] >= t_nmt - sc.period_s
    stop = t[sent[0]]
    starts = [t[k] for k in np.flatnonzero(ids == p.NMT_ID) if data[k] == "0102" and t[k] > stop]
    restart = starts[0] if starts else np.inf
    tpdo = t[ids == p.TPDO1_BASE + 2]
    assert (tpdo < stop).any()
    # A drive answers each SYNC with one TPDO1 and, stopped, none: so up to
    # its restart it sent at most one per SYNC that went out before the stop.
    # (Counted in bus order, not by the wall clock: on a loaded machine a
    # drive thread answers a SYNC from before the stop a few ms late.)
    syncs_before_stop = np.count_nonzero((ids == p.SYNC_ID) & (t < stop))
    assert np.count_nonzero(tpdo < restart) <= syncs_before_stop
    assert any(m.topic == FRAMES_TOPIC for m in client.messages)
    _same_frames_as_the_log(client, path, FRAMES_TOPIC)
    # The bus live: intervals back to back from t = 0, counting no frame the
    # log does not have in them (one recorded late counts in the next).
    bus = [orjson.loads(m.data) for m in client.messages if m.topic == BUS_TOPIC]
    assert bus and bus[0]["t"] == pytest.approx(bus[0]["interval_s"], abs=1e-12)
    for prev, cur in zip(bus, bus[1:], strict=False):
        assert cur["t"] - cur["interval_s"] == pytest.approx(prev["t"], abs=1e-12)
    assert 0 < sum(m["frames"] for m in bus) <= np.count_nonzero((t >= 0) & (t < bus[-1]["t"]))
    assert sum(m["tpdo_frames"] for m in bus) > 0


def _same_frames_as_the_log(client, path, topic):
    """Each live message on ``topic`` is a message of the log's: the same log
    time and the same decoded JSON (a frame's end time is unique on a bus)."""
    logged = {}
    for (tp, ns), data in _raw(path).items():
        if tp == topic:
            logged[ns] = orjson.loads(data)
    live = [m for m in client.messages if m.topic == topic]
    assert live
    for m in live:
        assert orjson.loads(m.data) == logged[m.log_time]
