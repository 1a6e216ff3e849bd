"""Real-time mode on the virtual bus (threads); figures are reported, not asserted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.hil_params import HilParams
from engine.mcap_log import RunLogWriter, read_run
from hil.realtime import run_realtime


@pytest.mark.slow
def test_realtime_threads_run_and_report_timing(hil_scenario, tmp_path):
    sc = dataclasses.replace(hil_scenario, duration_s=1.0)
    with RunLogWriter(tmp_path / "rt.mcap") as log:
        r = run_realtime(sc, HilParams(), "virtual:rt", log=log)
    s = r.summary()
    assert s["cycles"] == 500
    for key in ("jitter_median_us", "jitter_p99_us", "jitter_max_us", "sync_to_tpdo_median_us",
                "overruns"):  # fmt: skip
        assert np.isfinite(s[key])
    assert 0 < s["sync_to_tpdo_median_us"] < 2000  # TPDOs came back within the cycle
    # (How well the wall-clock schedule was kept is a figure of bench/realtime.py,
    # not a test's: on a loaded machine the median period came out 2.35 ms.)
    log = read_run(tmp_path / "rt.mcap")
    assert len(log.field("/platform/state", "t")) == 500
    assert np.all(np.isfinite(log.field("/platform/state", "q")))


@pytest.mark.slow
def test_an_interrupted_realtime_run_logs_what_it_ran_on_the_wall_clock(tmp_path, monkeypatch):
    """SIGINT (a real signal) 0.3 s into a 30 s real-time run on the virtual
    bus: exit 130; hil.json, frames.log and the MCAP hold the cycles run;
    t = 0 is the first SYNC on the wall clock: the log's epoch plus the first
    SYNC's t is when it was sent (time.time(), taken beside the send: inside
    the wall-clock bracket the test takes around that send)."""
    import json
    import os
    import signal
    import threading
    import time

    from hil import realtime
    from hvsc.cli import main

    rebase, sent_at = realtime._Master.rebase, []
    send = realtime._Master.send

    def rebase_then_interrupt(self, t0):  # type: ignore[no-untyped-def]
        rebase(self, t0)
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()

    def send_noting_sync(self, cob_id, data):  # type: ignore[no-untyped-def]
        before = time.time()
        send(self, cob_id, data)
        if cob_id == 0x080 and not sent_at:
            sent_at.extend((before, time.time()))

    monkeypatch.setattr(realtime._Master, "rebase", rebase_then_interrupt)
    monkeypatch.setattr(realtime._Master, "send", send_noting_sync)
    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 30\n")
    args = ["hil", str(scen), "--mode", "realtime", "--rate", "100", "--out", str(tmp_path / "o")]
    assert main([*args, "--no-progress"]) == 130
    summary = json.loads((tmp_path / "o" / "hil.json").read_text())
    lines = (tmp_path / "o" / "frames.log").read_text().splitlines()
    assert 5 <= summary["cycles"] < 3000 and summary["stopped_at_s"] < 30
    assert summary["candump_frames"] == len(lines) == summary["frames"]
    assert sum(1 for x in lines if " 080#" in x) in (summary["cycles"], summary["cycles"] + 1)
    run = read_run(tmp_path / "o" / "run.mcap")
    assert len(run.channels["/can/frames"]["id"]) == summary["frames"]
    assert len(run.field("/platform/state", "t")) == summary["cycles"]
    first_sync = next(x for x in lines if " 080#" in x)
    # Bracketed, not a tolerance: a loaded machine may pre-empt the sender
    # between the two clock readings, never move the stamp outside them.
    slack_s = 1e-6  # candump's microsecond rounding
    assert sent_at[0] - slack_s <= float(first_sync.split()[0].strip("()")) <= sent_at[1] + slack_s
    epoch_s = int(run.metadata["clock"]["start_epoch_ns"]) / 1e9
    fr = run.channels["/can/frames"]
    t_sync = float(fr["t"][np.flatnonzero(fr["id"] == 0x080)[0]])
    assert sent_at[0] - slack_s <= epoch_s + t_sync <= sent_at[1] + slack_s
    # The report shows the run's cycle timing, cyclictest's way, as hil.json has it.
    md = (tmp_path / "o" / "report.md").read_text()
    figs = " / ".join(f"{summary[f'cycle_latency_{q}_us']:.0f}" for q in ("p50", "p99", "max"))
    assert "### Real-time cycle" in md
    assert f"| cycle-start latency p50 / p99 / max [us] | {figs} |" in md
    assert 0 <= summary["cycle_latency_p50_us"] <= summary["cycle_latency_max_us"]
    # Overruns per minute of the run's schedule, which spans at least its
    # cycles' periods (more when an overrun skipped a period under load);
    # relative slack for the schedule's float sum (222.2222222236 against
    # 222.2222222222 was seen under load).
    bound = 60 * summary["overruns"] / (summary["cycles"] * 0.01)
    assert summary["overruns_per_min"] <= bound * (1 + 1e-9)
    assert (summary["overruns_per_min"] > 0) == (summary["overruns"] > 0)


SILENT_MASTER = """duration_s = 2.0
[disturbance]
torque_step_nm = [0, 0, 0]
[[hil.faults]]
kind = "silent"
node = 0
start_s = 1.0
"""


def silent_master_checks(holds, frames, final_states, rate_hz: float) -> None:  # type: ignore[no-untyped-def]
    """What a silent master at 1 s leaves, on the drives' own clocks: every
    drive ends in a fail-safe (see below); one in HOLD (spool centred) went
    there for the last time at the latest its setpoint timeout after 1 s
    (plus a few of its 10 ms ticks: slack for a loaded machine); a drive
    ACTIVE at 1 s holds for a missing setpoint (the first to expire: shorter
    than the heartbeat's) after the configured time, and the master, silent
    but listening, hears its EMCY. (On an emulated machine a drive may
    already hold before 1 s: a stalled master's setpoints came late.)
    ``holds``: (node, t, why[, since]); ``frames``: (cob_id, t, data, node, fate);
    ``final_states``: per drive."""
    from hil import protocol as p
    from hil.realtime import SETPOINT_CYCLES

    timeout_s = max(p.SETPOINT_TIMEOUT_MS, 1000 * SETPOINT_CYCLES / rate_hz) / 1000
    # Every drive in a fail-safe: HOLD, FAULT (its fault reaction: at 100 Hz
    # the loop can fault a drive before 1 s), or DISABLED, spool centred: a
    # faulted drive the master had reset and was re-configuring when it fell
    # silent is never enabled again.
    safe = {p.STATE_HOLD, p.STATE_FAULT, p.STATE_DISABLED}
    assert set(final_states) <= safe, final_states
    held = [n for n, state in enumerate(final_states, start=1) if state == p.STATE_HOLD]
    last = {n: (t, why) for n, t, why, *_ in holds if n in held}  # time order: the last of each
    assert sorted(last) == held, holds
    late = {n: tw for n, tw in last.items() if tw[0] >= 1.0 - 1.0 / rate_hz}
    assert late, holds  # at least one drive was following setpoints at 1 s
    for n, (t, _why) in last.items():
        assert t <= 1.0 + timeout_s + 0.25, (n, t)
    for n, (t, why) in late.items():
        assert why == "setpoint timeout", (n, why)
        assert 1.0 + timeout_s - 1.5 / rate_hz <= t, (n, t)
    emcy = {cob - p.EMCY_BASE for cob, t, data, _, _ in frames
            if p.EMCY_BASE < cob <= p.EMCY_BASE + 4 and t > 1.0
            and int.from_bytes(data[:2], "little") == p.EMCY_SETPOINT_TIMEOUT}  # fmt: skip
    assert emcy >= set(late)
    assert not any(node == 0 and fate == "ok" and t > 1.0 + 1e-3 for _, t, _, node, fate in frames)


def frames_of(records):  # type: ignore[no-untyped-def]
    return [(x.cob_id, x.t_end, x.data, x.node, x.fate) for x in records]


@pytest.mark.slow
def test_a_silent_master_leaves_every_drive_in_its_fail_safe_on_the_wall_clock(tmp_path):
    """Real time on the virtual bus (threads), 100 Hz: the master falls silent at 1 s."""
    import dataclasses as dc

    from engine.scenario import load_scenario

    path = tmp_path / "silent.toml"
    path.write_text(SILENT_MASTER)
    sc, base = load_scenario(path)
    r = run_realtime(sc, dc.replace(sc.hil, rate_hz=100), "virtual:silent", base_dir=str(base))
    silent_master_checks(r.drive_holds, frames_of(r.records), r.drive_final_states, 100.0)


MASTER_BUS_OFF = """duration_s = 2.0
[disturbance]
torque_step_nm = [0, 0, 0]
[[hil.faults]]
kind = "bus_off"
node = 0
start_s = 1.0
end_s = 1.5
"""


@pytest.mark.slow
def test_a_master_bus_off_in_real_time_neither_sends_nor_hears_and_the_drives_hold(tmp_path):
    """Real time on the virtual bus (threads), 100 Hz: the master is bus-off
    from 1.0 to 1.5 s. None of its frames goes out then, and every frame the
    drives send is recorded unheard (fate bus_off, never handed to the
    link); each drive ACTIVE at 1.0 s holds for the missing setpoints, on
    its own clock its setpoint timeout after the last setpoint it took (a
    few 10 ms ticks of slack on a loaded machine); SYNC goes out again after
    1.5 s."""
    import dataclasses as dc

    from engine.scenario import load_scenario
    from hil import protocol as p
    from hil.realtime import SETPOINT_CYCLES

    path = tmp_path / "bus_off.toml"
    path.write_text(MASTER_BUS_OFF)
    sc, base = load_scenario(path)
    r = run_realtime(sc, dc.replace(sc.hil, rate_hz=100), "virtual:busoff", base_dir=str(base))
    window = [x for x in r.records if 1.0 + 1e-3 <= x.t_end < 1.5 - 1e-3]
    assert not any(x.node == 0 and x.fate == "ok" for x in window)
    assert any(x.node == 0 and x.cob_id == p.SYNC_ID and x.fate == "bus_off" for x in window)
    heard_off = [x for x in window if x.node in (1, 2, 3, 4)]
    assert heard_off and all(x.fate == "bus_off" for x in heard_off)
    assert any(x.node == 0 and x.cob_id == p.SYNC_ID and x.fate == "ok" and x.t_end >= 1.5
               for x in r.records)  # fmt: skip
    timeout_s = max(p.SETPOINT_TIMEOUT_MS, 1000 * SETPOINT_CYCLES / 100) / 1000
    held = {n for n, t, why, since in r.drive_holds
            if why == "setpoint timeout" and 1.0 - 0.02 <= since < 1.0 + 0.02}  # fmt: skip
    assert held, r.drive_holds  # at least one drive was following setpoints at 1 s
    for n, t, why, since in r.drive_holds:
        if why == "setpoint timeout" and t >= 0.0:  # (in start-up 0x2000 is being written)
            assert timeout_s - 1e-9 <= t - since <= timeout_s + 0.05, (n, t, since)


@pytest.mark.parametrize("fd", [False, True])
def test_the_drive_sides_acceptance_filter_passes_exactly_what_the_drives_consume(fd):
    """Every 11-bit identifier, standard and extended, sent on a virtual bus
    (python-can filters it as the kernel would): only the drives' own
    identifiers (what their canopen network subscribes; on a CAN FD bus,
    ``fd``, the one setpoint frame 0x200 for the four RPDO1s) come through,
    and only as standard frames."""
    import can

    from hil.drive_side import DriveSide, acceptance_filters

    rx = can.Bus(interface="virtual", channel="acc", receive_own_messages=False)
    tx = can.Bus(interface="virtual", channel="acc")
    try:
        rx.set_filters(acceptance_filters((1, 2, 3, 4), fd))
        for ident in range(0x800):
            for ext in (False, True):
                tx.send(can.Message(arbitration_id=ident, is_extended_id=ext, data=b"\0"))
        got = []
        while (m := rx.recv(0.5)) is not None:  # (with 0, recv stops at a filtered one)
            got.append((m.arbitration_id, m.is_extended_id))
    finally:
        rx.shutdown()
        tx.shutdown()
    setpoints = {0x200} if fd else set(range(0x201, 0x205))
    wanted = {0x000, 0x080, 0x77F, *setpoints, *range(0x601, 0x605)}
    assert sorted(got) == sorted((i, False) for i in wanted)
    # what the drive emulators subscribe to, from their canopen network
    from engine.scenario import load_scenario

    sc, base = load_scenario(None)
    side = DriveSide("virtual:acc2", sc, str(base), fd)
    try:
        # less canopen's own LSS master (0x7E4: slave answers), which no drive uses
        assert set(side.net.subscribers) - {0x7E4} == wanted
    finally:
        side.raw.shutdown()


def test_the_wall_clock_offset_ignores_a_pre_empted_reading(monkeypatch):
    """A true offset of 1000 s between the clocks; the first sample is
    pre-empted for 5 ms between its readings, the others are not: the offset
    is the tight sample's, to its bracket; one pair alone is 2.5 ms off."""
    from hil import realtime

    true_offset_s, stall_s = 1000.0, 5e-3

    def offset_from(samples: int) -> float:
        perf = iter(float(k) for k in range(100))
        wall: list[float] = []

        def fake_time() -> float:
            # A sample reads wall, perf, wall; its perf reading is k, the
            # true wall time then is 1000 + k.
            sample, second = divmod(len(wall), 2)
            late = stall_s if sample == 0 else 1e-7
            wall.append(true_offset_s + sample + (late if second else 0.0))
            return wall[-1]

        monkeypatch.setattr(realtime.time, "time", fake_time)
        monkeypatch.setattr(realtime.time, "perf_counter", lambda: next(perf))
        return realtime.wall_minus_perf_s(samples=samples)

    assert abs(offset_from(4) - true_offset_s) <= 1e-7
    assert offset_from(1) - true_offset_s == pytest.approx(0.5 * stall_s)


def test_frames_queued_after_the_last_cycle_are_recorded_unread_and_logged(hil_scenario, tmp_path):
    """The master's socket after the run's last cycle: what another node sent
    meanwhile (a TPDO, an NMT command) is recorded in order with its fate
    ``unread`` and its bus stamp, not handed to the link (its counts and
    events stay as the run left them), and frames.log holds it (before,
    the drives' answers to the final SYNC, and in the VM three cycles'
    TPDOs of a drive process reading behind, were on vcan0 but not in
    frames.log)."""
    import can

    from hil import protocol as p
    from hil.framelog import write_candump
    from hil.realtime import _Master

    master = _Master(can.Bus(interface="virtual", channel="unread"), hil_scenario, HilParams())
    other = can.Bus(interface="virtual", channel="unread")
    try:
        sent = [(p.TPDO1_BASE + 2, p.pack_tpdo1(0x0637, 0.01, 0.0)), (p.NMT_ID, bytes([2, 3]))]
        for cob, data in sent:
            other.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        counts, events = dict(master.link.stats.frames), list(master.link.stats.events)
        master.record_unread()
        master.record_unread()  # (nothing more queued: nothing more recorded)
    finally:
        other.shutdown()
        master.raw.shutdown()
    assert [(r.cob_id, r.data, r.fate) for r in master.records] == [
        (cob, data, "unread") for cob, data in sent
    ]
    assert master.records[0].t_end <= master.records[1].t_end
    assert dict(master.link.stats.frames) == counts and master.link.stats.events == events
    assert master.link.stats.counters.get("foreign_nmt") is None
    assert write_candump(master.records, tmp_path / "frames.log", "vcan0") == 2
    lines = (tmp_path / "frames.log").read_text().splitlines()
    assert [x.split()[2] for x in lines] == [f"{c:03X}#{d.hex().upper()}" for c, d in sent]


@settings(max_examples=10, deadline=None)
@given(
    queued=st.lists(
        st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)), max_size=20
    )
)
def test_a_node_that_keeps_sending_does_not_hold_the_runs_end(hil_scenario, queued):
    """Another node flooding the bus as the run ends (cangen -g 0 goes on):
    the master's read of what is left in its socket takes the frames the bus
    delivered before it and stops at the first one stamped after (before, it
    read for as long as the flood lasted: a run that never ended)."""
    import time

    import can

    from hil.realtime import _Master

    class Flood:
        """A socket with ``queued`` waiting (stamped before the call) and a
        new frame from another node at every read after them, for ever."""

        def __init__(self) -> None:
            before = time.time() - 1e-3
            self.waiting = [
                can.Message(arbitration_id=c, data=d, is_extended_id=False, timestamp=before)
                for c, d in queued
            ]
            self.reads = 0

        def recv(self, timeout: float) -> can.Message:
            self.reads += 1
            if self.waiting:
                return self.waiting.pop(0)
            return can.Message(arbitration_id=0x001, data=b"\xff" * 8, timestamp=time.time())

    master = _Master(can.Bus(interface="virtual", channel="flood"), hil_scenario, HilParams())
    master.raw.shutdown()
    flood = Flood()
    master.raw = flood  # type: ignore[assignment]
    master.record_unread()
    assert [(r.cob_id, r.data, r.fate) for r in master.records] == [
        (c, d, "unread") for c, d in queued
    ]
    assert flood.reads == len(queued) + 1
