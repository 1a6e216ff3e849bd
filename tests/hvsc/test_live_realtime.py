"""The live services of a real-time HIL run (hvsc.live on hil.realtime), by a
real Foxglove WebSocket client: a torque step and a drive fault go to the
drive side (its machine's torque, its drive's internal fault), never to the
master; each is an event in the MCAP and the report, and the run's verdict
judges the fault as a scenario's.

The run is on the wall clock, on a shared machine: only what the log and
the drive side record is asserted, never a wall-clock figure (at 500 Hz, a
loaded machine overruns cycles and may lose drives; the changes apply at
their SYNC whatever the load). The waits are guards against a hung
server.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from typing import Any

import numpy as np
import pytest

from engine.closed_loop import EVENTS_TOPIC
from engine.mcap_log import read_run
from engine.metrics import compute_metrics
from hil import protocol as p
from hvsc.report import sections

from .foxglove_client import FoxgloveClient
from .test_live import GUARD_S, TAU, _same_frames_as_the_log, _wait

RATE_HZ = 500.0
"""The default [hil] rate (below it the default VSC drives chambers to their
vapour pressure even in a direct run: no verdict to follow)."""
SCENARIO = "duration_s = 2.5\n[disturbance]\ntorque_step_nm = [0, 0, 0]\n"


def _states(client: FoxgloveClient) -> int:
    return sum(m.topic == "/platform/state" for m in client.messages)


def _call_while_running(client: FoxgloveClient) -> threading.Thread:
    """From 0.3 s of run (15 states at 50 Hz): a torque step, and a fault of
    leg 4 that floats (drive 4 is built to block: refused); from 0.6 s a
    fault of leg 2 (built to float, as asked)."""

    def calls() -> None:
        if _wait(lambda: _states(client) >= 15, GUARD_S):
            client.call("/torque_step", {"tau_nm": TAU}, call_id=1)
            client.call("/drive_fault", {"leg": 4, "fail_safe": "float"}, call_id=2)
        if _wait(lambda: _states(client) >= 30, GUARD_S):
            client.call("/drive_fault", {"leg": 2, "fail_safe": "float"}, call_id=3)

    thread = threading.Thread(target=calls, daemon=True)
    thread.start()
    return thread


def _check_changes(path, summary, client, period_s):  # type: ignore[no-untyped-def]
    """What the log, hil.json and the client hold of the three calls; returns
    (t of the torque step, t of the fault) as logged."""
    log = read_run(path)
    ev = log.channels[EVENTS_TOPIC]
    kinds, details = list(ev["kind"]), [json.loads(d) for d in ev["detail"]]
    assert sorted(kinds) == ["drive_fault", "drive_fault", "torque_step"], (
        "a call reached the server after the 2.5 s run ended"
    )
    refused = [d for d in details if "refused" in d]
    assert len(refused) == 1 and refused[0]["leg"] == 4
    assert "built to block" in refused[0]["refused"]
    t_step = float(ev["t"][kinds.index("torque_step")])
    t_fault = next(float(t) for t, k, d in zip(ev["t"], kinds, details, strict=True)
                   if k == "drive_fault" and "refused" not in d)  # fmt: skip
    assert 0.0 < t_step < t_fault < 2.5
    # The drive side applied each at the SYNC of the time asked (its own record).
    applied = summary["live_changes_at_drives"]
    assert [c["kind"] for c in applied] == ["torque_step", "drive_fault"]
    assert applied[0]["t_applied"] == pytest.approx(t_step, abs=1e-9)
    assert applied[1]["t_applied"] == pytest.approx(t_fault, abs=1e-9) and applied[1]["leg"] == 2
    # The plant's torque (the drive side's inputs, as logged): the step's
    # torque from its time on (within one cycle), none before.
    t = log.field("/controller/torque", "t")
    tau = log.field("/controller/torque", "tau_ext")
    on = np.flatnonzero(np.any(tau != 0.0, axis=1))
    assert on.size and t_step - 1e-9 <= t[on[0]] <= t_step + period_s + 1e-9
    np.testing.assert_array_equal(tau[on[0] :], np.tile(TAU, (len(t) - on[0], 1)))
    # The fault at the drive: its bypass open from the fault's row (within
    # one cycle) to the end (latched: every reset refused), its internal
    # fault's EMCY on the bus after the SYNC of that time and not before;
    # the drive ends in FAULT, lost for good. The master learnt it from the bus.
    leg2 = log.channels["/cylinder/2"]
    k_f = int(np.flatnonzero(leg2["t"] >= t_fault - 1e-9)[0])
    assert leg2["t"][k_f] <= t_fault + period_s + 1e-9
    assert np.all(leg2["bypass"][k_f:] == 1.0)
    frames = log.channels["/can/frames"]
    ft, ids, data = frames["t"], frames["id"], list(frames["data"])
    syncs = ft[(ids == p.SYNC_ID) & (ft >= 0)]
    internal = p.EMCY_INTERNAL.to_bytes(2, "little").hex()
    emcy = np.array([tk for tk, i, d in zip(ft, ids, data, strict=True)
                     if i == p.EMCY_BASE + 2 and d.startswith(internal)])  # fmt: skip
    assert emcy.size and emcy.min() > syncs[k_f]
    assert summary["drive_final_states"][1] == p.STATE_FAULT
    assert 2 in summary["unrecovered_drives"]
    # The verdict judges leg 2 as a failed leg from the fault's time (the
    # scenario has no fault): its chambers at tank are exempt from the
    # 0.5 MPa margin; recomputed here from the logged pressures.
    m = compute_metrics(log)
    assert m["fault"] == {"leg": 2, "time_s": t_fault, "fail_safe": "float", "load_holding": False,
                          "uncontrollable_axes": [], "source": "live"}  # fmt: skip
    low = {i: np.minimum(c["p_A"], c["p_B"]) / 1e6
           for i in (1, 2, 3, 4) if (c := log.channels[f"/cylinder/{i}"])}  # fmt: skip
    after = leg2["t"] >= t_fault - 1e-12
    failed = float(low[2][after].min())
    active = min(float(low[2][~after].min()), *(float(low[i].min()) for i in (1, 3, 4)))
    assert m["safety"]["failed_leg_chamber_min_mpa"] == failed
    assert m["safety"]["active_chamber_min_mpa"] == active
    assert failed < 0.5  # floating: judged as an active leg, this run would be unsafe on it
    # Chamber pressures as a direct run logs them: a void is at the vapour pressure.
    vapour_mpa = (
        json.loads(log.metadata["scenario"]["json"])["plant"]["cylinder"]["vapour_pressure_pa"]
        / 1e6
    )
    assert min(float(v.min()) for v in low.values()) >= vapour_mpa
    assert m["disturbance"]["time_s"] == t_step and m["disturbance"]["source"] == "live"
    # ... and the report lists the changes and the fault.
    report = dict(sections(m))
    assert [r[1] for r in report["Live changes"][1:]] == kinds  # (after its header)
    assert ["drive fault (live)", f"leg 2 at {t_fault:g} s, fail-safe float"] in report[
        "Fault and safety"
    ]
    # The client saw it live: the events, and rows as the log has them (the
    # plant's state, pressures and bypass, and torque from the drive side's
    # history), the raw frames among them.
    assert sorted(json.loads(m.data)["kind"] for m in client.messages
                  if m.topic == EVENTS_TOPIC) == sorted(kinds)  # fmt: skip
    for topic in ("/platform/state", "/cylinder/2", "/controller/torque", "/can/frames"):
        _same_frames_as_the_log(client, path, topic)
    return t_step, t_fault


def _hil_live(tmp_path, monkeypatch, bus: str):  # type: ignore[no-untyped-def]
    """``hvsc hil --mode realtime --live`` on ``bus`` with a client making the
    calls above: (exit status, output folder, client)."""
    from hvsc import hil_cmd
    from hvsc.cli import main

    # The report's plots take minutes here; the verdict's metrics decide the
    # exit status (the report's sections are checked from them).
    monkeypatch.setattr(hil_cmd, "write_report", lambda logs, out: compute_metrics(logs[0]))
    seen: dict[str, Any] = {}
    start_live = hil_cmd.start_live

    def start_live_with_client(*args, **kwargs):  # type: ignore[no-untyped-def]
        view = start_live(*args, **kwargs)
        client = FoxgloveClient(f"ws://127.0.0.1:{view.port}").start()
        seen["client"] = client
        assert view.wait_for_subscriptions(len(view.channels), GUARD_S)
        assert _wait(lambda: "/drive_fault" in client.services, GUARD_S)
        _call_while_running(client)
        return view

    monkeypatch.setattr(hil_cmd, "start_live", start_live_with_client)
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    out = tmp_path / "rt"
    try:
        status = main(["hil", str(scen), "--mode", "realtime", "--rate", f"{RATE_HZ:g}",
                       "--bus", bus, "--live", "127.0.0.1:0", "--out", str(out),
                       "--no-progress"])  # fmt: skip
    finally:
        if "client" in seen:
            seen["client"].close()
    return status, out, seen["client"]


def test_live_torque_step_and_drive_fault_in_a_real_time_hil_run(tmp_path, monkeypatch):
    """On the virtual bus (the drive side a thread of the master's process):
    a client's torque step and drive fault take effect at their cycles; the
    run exits 1, as a run whose drive is lost for good does."""
    status, out, client = _hil_live(tmp_path, monkeypatch, "virtual:live-rt")
    assert status == 1  # drive 2 is lost for good (or the load made it unsafe): never 0
    summary = json.loads((out / "hil.json").read_text())
    _check_changes(out / "run.mcap", summary, client, 1.0 / RATE_HZ)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def test_live_changes_reach_a_drive_process(tmp_path, monkeypatch):
    """The SocketCAN code path without a CAN interface: the drive side in
    its own process (hil.drive_side), here over a UDP bus on this host that
    behaves to its sockets as SocketCAN does (hil.buses.HostUdpBus; the
    command line takes it for this test only). The view reads the drive
    process's history from shared memory and hands the changes over its
    pipe: the same checks as over the virtual bus, and the shared memory is
    gone after the run."""
    from multiprocessing import shared_memory

    from hil import buses

    made: list[str] = []

    class Noted(shared_memory.SharedMemory):
        def __init__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            super().__init__(*args, **kwargs)
            made.append(self.name)

    monkeypatch.setattr(shared_memory, "SharedMemory", Noted)
    check = buses.check_bus_spec
    monkeypatch.setattr(buses, "check_bus_spec",
                        lambda spec: None if spec.startswith("udp:") else check(spec))  # fmt: skip
    status, out, client = _hil_live(tmp_path, monkeypatch, f"udp:{_free_udp_port()}")
    assert status == 1
    # The drive process's history comes through its report pipe: it leaves
    # no file of its own but its output, if it printed any.
    assert not {p.name for p in out.iterdir()} & {"drive_history.npz", "drive_history.ready"}
    summary = json.loads((out / "hil.json").read_text())
    _check_changes(out / "run.mcap", summary, client, 1.0 / RATE_HZ)
    assert len(made) == 1 and not os.path.exists(f"/dev/shm/{made[0]}")  # freed
