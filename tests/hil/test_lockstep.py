"""Lockstep HIL over the virtual bus: equal to the direct link, deterministic,
drive state machine and start-up."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.base import REFERENCE
from engine.closed_loop import run_closed_loop
from engine.hil_params import HilParams
from hil import protocol as p
from hil.run import run_lockstep
from plant.sensors import MEASUREMENTS
from plant.state import LEGS, STATE


def errors(rows):
    return rows.x[:, STATE.slice("q")] - rows.ref[:, REFERENCE.slice("q")]


def test_lockstep_tracking_equals_direct_link_up_to_can_quantisation(hil_scenario):
    can_run = run_lockstep(hil_scenario, HilParams(), show_progress=False)
    # RPDOs are synchronous: a setpoint acts from the next SYNC, i.e. one cycle
    # late, which the direct link reproduces with its computation delay.
    direct = run_closed_loop(dataclasses.replace(hil_scenario, computation_delay=True),
                             show_progress=False)  # fmt: skip
    e_can, e_dir = errors(can_run.run.rows), errors(direct.rows)
    rms_can = np.sqrt(np.mean(e_can**2, axis=0))
    rms_dir = np.sqrt(np.mean(e_dir**2, axis=0))
    np.testing.assert_allclose(rms_can, rms_dir, rtol=0.02)
    # Pointwise the two differ only by what 1 kPa pressure and 1/16384 spool
    # counts change: measured 1.8e-5 rad (0.001 deg) with and without the
    # friction feed-forward; relative to the peak error it is 11 % without
    # and 27 % with it, because the feed-forward removes the error's spikes
    # at the velocity reversals (peak 1.7e-4 -> 6.6e-5 rad), not because the
    # two links part. Bound it in absolute terms.
    assert np.abs(e_can - e_dir).max() < 2.5e-5
    # The positions the controller saw over CAN are the true ones to within
    # the sensor's 1 um quantisation: the TPDO's 1 um unit adds nothing.
    rows = can_run.run.rows
    seen, true = rows.meas[5:, MEASUREMENTS.slice("x")], rows.legs[5:, LEGS.slice("position")]
    assert np.abs(seen - true).max() <= 0.5e-6 + 1e-12


def test_lockstep_is_deterministic(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=0.5)
    a = run_lockstep(sc, HilParams(), show_progress=False)
    b = run_lockstep(sc, HilParams(), show_progress=False)
    assert np.array_equal(a.run.rows.x, b.run.rows.x)
    assert [r.cob_id for r in a.segment.arbiter.records] == [
        r.cob_id for r in b.segment.arbiter.records
    ]


def test_startup_brings_every_drive_to_active(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=0.05)
    r = run_lockstep(sc, HilParams(), show_progress=False)
    assert set(r.info) == {1, 2, 3, 4}
    assert all(v["device_type"] == p.DEVICE_TYPE for v in r.info.values())
    assert all(d.state == p.STATE_ACTIVE for d in r.segment.drives)
    assert all(v["heartbeat_ms"] == 50 for v in r.info.values())
    assert np.all(r.run.rows.health == 1.0)
    s = r.summary()
    assert 50 < s["bus_load_measured_pct"] < 80
    assert 0 < s["sync_to_tpdo_median_us"] < 2000


def _heartbeat_before_the_start(monkeypatch, node: int) -> None:
    """Drive ``node`` sends a heartbeat right after its answer to the read-back
    of the last configured object, before the master's NMT start can reach it:
    the heartbeat says PRE-OPERATIONAL and is on the bus after the start. So
    it went in the VM, where the drive process reads the bus hundreds of ms
    behind and heartbeats every 50 ms (hil.drive_side)."""
    from hil.configuration import configured_objects
    from hil.drive import DriveEmulator

    last = list(configured_objects(node, p.HEARTBEAT_MS, p.SETPOINT_TIMEOUT_MS))[-1]
    answer = DriveEmulator._on_sdo_request

    def and_a_heartbeat(self, can_id, data, timestamp):  # type: ignore[no-untyped-def]
        answer(self, can_id, data, timestamp)
        mux = (int.from_bytes(bytes(data[1:3]), "little"), data[3])
        if self.id == node and data[0] == 0x40 and mux == last:  # the last read-back
            self.network.send_message(p.HEARTBEAT_BASE + node, bytes([self.node.nmt._state]))

    monkeypatch.setattr(DriveEmulator, "_on_sdo_request", and_a_heartbeat)


def test_a_heartbeat_sent_before_the_nmt_start_does_not_take_the_drive_down(
    hil_scenario, monkeypatch
):
    # Before: the master took it for a drive fallen out of OPERATIONAL, took
    # it down and configured it again, which ended with the same heartbeat;
    # its second restart within RESTART_CALM_S waited on a back-off that the
    # start-up never ran: "drive(s) [3]: configuration did not finish" (VM,
    # 2026-12-25; one VM start-up configured a drive five times so).
    from hil.configuration import configured_objects
    from hil.drive import DriveEmulator

    _heartbeat_before_the_start(monkeypatch, 3)
    sent = []
    answer = DriveEmulator._on_sdo_request

    def record(self, can_id, data, timestamp):  # type: ignore[no-untyped-def]
        sent.append((self.id, self.node.nmt._state, bytes(data)))
        answer(self, can_id, data, timestamp)

    monkeypatch.setattr(DriveEmulator, "_on_sdo_request", record)
    sc = dataclasses.replace(hil_scenario, duration_s=0.05)
    r = run_lockstep(sc, HilParams(), show_progress=False)
    link = r.segment.link
    assert link.stats.counters.get("heartbeat_before_start") == 1  # it came, and was seen
    events = [(n, e) for _, n, e in link.stats.events if n == 3]
    assert events.count((3, "configured and started")) == 1
    assert not any(e.startswith("down") for _, e in events)
    assert all(d.state == p.STATE_ACTIVE for d in r.segment.drives)
    assert np.all(r.run.rows.health == 1.0)
    # Configured once: the drive heard the three checks, each object's write
    # and its read-back once while pre-operational (0x1008's segments aside;
    # the run's audits come after, in OPERATIONAL).
    pre_op = [d for n, s, d in sent if n == 3 and s == p.NMT_PREOP_STATE and d[0] & 0xE0 != 0x60]
    assert len(pre_op) == 3 + 2 * len(configured_objects(3, p.HEARTBEAT_MS,
                                                         p.SETPOINT_TIMEOUT_MS))  # fmt: skip


def test_drive_fault_emcy_drops_the_leg(hil_scenario):
    from controller.base import MODE_THREE_LEGS, D
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(hil_scenario, fault=FaultConfig(leg=2, time_s=0.5))
    r = run_lockstep(sc, HilParams(), show_progress=False)
    st = r.segment.link.stats
    assert (0.5, 2, 0xFF00) in [(round(t, 3), n, c) for t, n, c in st.emcy]
    assert st.lost_at[2] - 0.5 <= 2 * sc.period_s  # detected within a cycle or two
    assert np.all(r.run.rows.diag[260:, D.mode] == MODE_THREE_LEGS)
    assert r.segment.drives[1].state == p.STATE_FAULT


@pytest.mark.parametrize(("leg", "valve"), [(1, "block"), (2, "float"), (4, "default")])
def test_a_faulted_drive_is_reported_by_its_fault_reaction_as_the_direct_link_does(
    hil_scenario, leg, valve
):
    """The master reads each drive's fault reaction (0x2002) at configuration:
    a drive in FAULT that centres its spool is a locked leg (health -1), one
    that opens its bypass a passive one (0). Over CAN the controller then
    takes the structure the direct link gives it for the same fault."""
    from controller.base import D
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(hil_scenario, fault=FaultConfig(leg=leg, time_s=0.5, valve=valve))
    can_rows = run_lockstep(sc, HilParams(), show_progress=False).run.rows
    direct = run_closed_loop(dataclasses.replace(sc, computation_delay=True),
                             show_progress=False).rows  # fmt: skip
    late = slice(int(0.6 / sc.period_s), None)  # after the fault is confirmed
    want = -1.0 if sc.fault.fail_safe(leg) == "block" else 0.0
    assert np.all(can_rows.health[late, leg - 1] == want)
    assert np.all(direct.health[late, leg - 1] == want)
    assert np.array_equal(can_rows.diag[late, D.mode], direct.diag[late, D.mode])


# -- frames on the modelled wire in their true order ------------------------------

SHORT_S = 0.3


@pytest.fixture(scope="module")
def short_clean(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=SHORT_S)
    return sc, run_lockstep(sc, HilParams(), show_progress=False)


def _with_foreign(sc, **fault):
    from engine.hil_params import BusFault

    f = BusFault(kind="foreign", payload="0102030405060708", **fault)
    return run_lockstep(sc, HilParams(faults=(f,)), show_progress=False)


def _assert_setpoints_before_next_sync(r, period):
    """The master sends its setpoints once the cycle's TPDOs are in, and all
    four end before the next SYNC goes on the wire."""
    recs = [x for x in r.segment.arbiter.records if x.t_end >= 0 and x.node != 255]
    syncs = [x.t_start for x in recs if x.cob_id == p.SYNC_ID]
    for k, t_sync in enumerate(syncs[:-1]):
        cyc = [x for x in recs if t_sync <= x.t_submit < syncs[k + 1]]
        tpdo = [x.t_end for x in cyc if x.cob_id & 0x780 in (p.TPDO1_BASE, p.TPDO2_BASE)]
        rpdo = [x for x in cyc if x.cob_id & 0x780 == p.RPDO1_BASE]
        assert len(rpdo) == 4 and len(tpdo) == 8
        assert all(x.t_submit == max(tpdo) for x in rpdo)
        assert max(x.t_end for x in rpdo) <= syncs[k + 1]


@pytest.mark.parametrize("cob_id", [0x7F0, 0x010], ids=["low-priority", "high-priority"])
def test_a_foreign_frame_at_every_phase_of_the_cycle_leaves_the_run_as_it_was(short_clean, cob_id):
    """One 8-byte frame of another node per cycle, its phase moving on by
    50 us a cycle (period 2.05 ms), so that it comes at every phase of the
    2 ms cycle in 50 us steps: it takes its place on the wire when its
    sender sends it and delays nobody's frames beyond their deadlines, so
    the run is bit-identical to the clean one (before frames were ordered
    by their true send times, one at 1.8 ms pushed three setpoints past the
    next SYNC: chambers at 0.01 MPa)."""
    sc, clean = short_clean
    r = _with_foreign(sc, cob_id=cob_id, period_s=sc.period_s + 50e-6, start_s=0.05)
    sent = [x for x in r.segment.arbiter.records if x.node == 255 and x.on_wire]
    phases = {round((x.t_submit % sc.period_s) / 50e-6) % 40 for x in sent}
    assert phases == set(range(40))
    # Its frames never went on the wire before their time, and waited for
    # higher-priority frames at most within the cycle (the bus is not overloaded).
    assert all(0 <= x.t_start - x.t_submit < sc.period_s for x in sent)
    if cob_id < p.SYNC_ID:  # it wins every arbitration: only a frame in progress delays it
        assert all(x.t_start - x.t_submit <= 136e-6 for x in sent)
    assert np.array_equal(r.run.rows.x, clean.run.rows.x)
    assert np.array_equal(r.run.rows.meas, clean.run.rows.meas)
    assert np.array_equal(r.run.rows.u, clean.run.rows.u)
    _assert_setpoints_before_next_sync(r, sc.period_s)


@pytest.mark.parametrize("phase_us", [975, 1800, 1950])
def test_a_foreign_frame_at_a_fixed_phase_every_cycle_changes_nothing(short_clean, phase_us):
    """At the master's send time, at 1.8 ms (the case of issue 20) and
    straddling the next SYNC, in every cycle."""
    sc, clean = short_clean
    r = _with_foreign(sc, cob_id=0x7F0, period_s=sc.period_s, start_s=0.05 + phase_us * 1e-6)
    assert np.array_equal(r.run.rows.x, clean.run.rows.x)
    assert np.array_equal(r.run.rows.meas, clean.run.rows.meas)
    _assert_setpoints_before_next_sync(r, sc.period_s)


@pytest.mark.parametrize("period_ms", [2.3, 4.9, 10.1])
def test_a_free_running_foreign_node_drifting_through_the_cycle_changes_nothing(
    short_clean, period_ms
):
    """Periods that are no multiple of the cycle walk the foreign frames
    through the phases of it."""
    sc, clean = short_clean
    r = _with_foreign(sc, cob_id=0x7F0, period_s=period_ms * 1e-3, start_s=0.0123)
    phases = {round(x.t_submit % sc.period_s, 4) for x in r.segment.arbiter.records
              if x.node == 255}  # fmt: skip
    assert len(phases) >= min(15, int(SHORT_S / (period_ms * 1e-3)) - 2)
    assert np.array_equal(r.run.rows.x, clean.run.rows.x)
    assert np.array_equal(r.run.rows.meas, clean.run.rows.meas)
    _assert_setpoints_before_next_sync(r, sc.period_s)


def test_the_in_process_bus_path_is_bit_identical_to_the_python_can_path(hil_scenario):
    """The frames handed to the nodes in the process against the same run
    through python-can's virtual bus (a queue and a Message copy per frame
    and receiver, each side pumped until it has the frame, as over
    SocketCAN): the same rows and the same frames at the same times."""
    from engine.hil_params import BusFault

    sc = dataclasses.replace(hil_scenario, duration_s=0.4)
    hil = HilParams(faults=(BusFault(kind="foreign", cob_id=0x7F0, period_s=2.3e-3,
                                     payload="01"),))  # fmt: skip
    fast = run_lockstep(sc, hil, show_progress=False)
    ref = run_lockstep(sc, hil, "virtual:reference", show_progress=False, in_process=False)
    assert fast.segment.in_process and not ref.segment.in_process
    for name in ("x", "meas", "u", "health", "diag"):
        assert np.array_equal(getattr(fast.run.rows, name), getattr(ref.run.rows, name)), name
    assert fast.segment.arbiter.records == ref.segment.arbiter.records
    assert fast.summary() == ref.summary()


# -- start-up on a shared bus: other clients' SDO traffic ---------------------------


@pytest.mark.parametrize("seed", range(5))
def test_an_abort_for_another_object_is_not_the_answer_to_a_request(seed):
    """The SDO client takes an abort only when it names the object of its own
    request; aborts of other transfers (generated) are left to their client."""
    import random

    from hil.sdo import SdoClient

    rng = random.Random(seed)
    sent = []
    client = SdoClient(lambda cob, data: sent.append((cob, data)))
    index, sub = rng.randrange(0x1000, 0x3000), rng.randrange(8)
    job = client.upload(2, index, sub)
    client.poll(0.0)
    assert sent[0][1][1:4] == index.to_bytes(2, "little") + bytes([sub])
    for _ in range(50):
        other = (rng.randrange(0x1000, 0x3000), rng.randrange(256))
        if other == (index, sub):
            continue
        abort = bytes([0x80]) + other[0].to_bytes(2, "little") + bytes([other[1]])
        assert not client.on_response(2, abort + (0x05040001).to_bytes(4, "little"), 0.0)
    assert client.expects(2) and job.error is None and client.aborts == 0
    mine = bytes([0x80]) + index.to_bytes(2, "little") + bytes([sub, 0, 0, 2, 6])
    assert client.on_response(2, mine, 0.0)
    assert job.error == "SDO abort 0x06020000 from node 2" and client.aborts == 1


def _random_sdo_request(rng):
    """A request another SDO client could send a drive that writes nothing:
    uploads of any object, block download and upload initiations, aborts,
    and command specifiers no server knows. (Not segment requests: one
    inside the master's segmented transfer ends that transfer with an abort
    for the master's object, rightly taken as its answer; the master does
    not retry it yet, issue 20 item 3.)"""
    cs = rng.choice([0x40, 0xC0, 0xC4, 0xC6, 0xA0, 0xA4, 0x80, 0xE0])
    return (
        bytes([cs])
        + rng.randrange(0x1000, 0x3000).to_bytes(2, "little")
        + bytes(rng.randrange(256) for _ in range(5))
    )


def test_other_sdo_clients_during_start_up_and_run_change_nothing(hil_scenario, caplog):
    """Another SDO client on the bus (like ``cangen -g 2`` on the drives' SDO
    identifiers) from before the NMT reset to the end of the run: the drives
    answer it on the bus (block downloads with an abort, not a console line),
    and the master takes none of those answers for its own: start-up, the
    audits and the run are those of a clean bus."""
    import logging
    import random

    from hil.busmodel import OUTSIDE_NODE
    from hil.lockstep import LockstepSegment

    sc = dataclasses.replace(hil_scenario, duration_s=0.4)
    clean = run_lockstep(sc, HilParams(), show_progress=False)
    rng = random.Random(3)
    poll = LockstepSegment._poll
    read = LockstepSegment.read

    def other_client(seg, t):
        node = rng.randrange(1, 5)
        msg = can.Message(arbitration_id=p.SDO_RX_BASE + node, data=_random_sdo_request(rng),
                          is_extended_id=False)  # fmt: skip
        seg.arbiter.submit(None, msg, t, OUTSIDE_NODE)

    def poll_beside_other(self):
        other_client(self, self.clock_t)
        return poll(self)

    def read_beside_other(self, x, k, t, meas, health):
        other_client(self, t + 0.3e-3 + 1.2e-3 * rng.random())
        return read(self, x, k, t, meas, health)

    import can

    with pytest.MonkeyPatch.context() as mp, caplog.at_level(logging.INFO, logger="canopen"):
        mp.setattr(LockstepSegment, "_poll", poll_beside_other)
        mp.setattr(LockstepSegment, "read", read_beside_other)
        r = run_lockstep(sc, HilParams(), show_progress=False)
    s = r.summary()
    sent = [x for x in r.segment.arbiter.records if x.node == OUTSIDE_NODE and x.on_wire]
    blocks = sum(1 for x in sent if x.data[0] & 0xE0 == 0xC0)
    assert len(sent) > 1000 and blocks > 100
    assert not [e for e in s["events"] if "failed" in e["what"]]
    assert s["sdo_aborts"] == 0 and s["unrecovered_drives"] == []
    assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    assert np.array_equal(r.run.rows.x, clean.run.rows.x)
    assert np.array_equal(r.run.rows.meas, clean.run.rows.meas)


# -- logs that are the bus ----------------------------------------------------------


def test_other_nodes_frames_are_in_the_frame_log(hil_scenario, tmp_path):
    """Frames another python-can node put on the channel are recorded as
    heard (node 254) and written to frames.log with the segment's own."""
    import can

    from hil.busmodel import OTHER_NODE
    from hil.framelog import write_candump

    sc = dataclasses.replace(hil_scenario, duration_s=0.05)
    from hil.lockstep import LockstepSegment

    other = can.Bus(interface="virtual", channel="heard", preserve_timestamps=True)
    start = LockstepSegment.start

    def start_beside_other(self):
        for k in range(40):
            other.send(can.Message(arbitration_id=0x123, data=bytes([k]), is_extended_id=False))
        other.send(can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=3,
                               is_extended_id=False))  # fmt: skip
        return start(self)

    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(LockstepSegment, "start", start_beside_other)
            r = run_lockstep(sc, HilParams(), "virtual:heard", show_progress=False)
        heard_by_other = 0
        while other.recv(0.0) is not None:
            heard_by_other += 1
    finally:
        other.shutdown()
    heard = [x for x in r.segment.arbiter.records if x.node == OTHER_NODE]
    assert [x.data[0] for x in heard if x.cob_id == 0x123] == list(range(40))
    assert [(x.remote, x.length_code) for x in heard if x.cob_id == 0x321] == [(True, 3)]
    assert r.summary()["frames_by_class"]["unknown"] == 40
    # The other node heard the segment's frames too.
    assert heard_by_other == sum(1 for x in r.segment.arbiter.records if x.node != OTHER_NODE)
    write_candump(r.segment.arbiter.records, tmp_path / "f.log", "vcan0")
    text = (tmp_path / "f.log").read_text()
    assert text.count(" vcan0 123#") == 40 and text.count(" vcan0 321#R3") == 1


def test_no_tpdo_back_is_no_latency_not_zero(hil_scenario):
    """Every drive silent for the whole run: hil.json reports no SYNC-to-TPDO
    latency (None) and 0 cycles with a TPDO, not 0 us."""
    from engine.hil_params import BusFault

    sc = dataclasses.replace(hil_scenario, duration_s=0.04)
    quiet = tuple(BusFault(kind="silent", node=n, start_s=0.0) for n in (1, 2, 3, 4))
    s = run_lockstep(sc, HilParams(faults=quiet), show_progress=False).summary()
    assert s["cycles_with_tpdo"] == 0
    assert s["sync_to_tpdo_median_us"] is None and s["sync_to_tpdo_max_us"] is None


def test_an_interrupted_hvsc_hil_writes_the_frames_it_has(tmp_path, monkeypatch):
    """SIGINT halfway (the stop request the signal handler notes): the exit
    status is 130 and frames.log, the MCAP's /can/frames and hil.json hold
    the frames of the run so far, the same ones."""
    import json

    from engine.mcap_log import read_run
    from engine.signals import STOP
    from hil.lockstep import LockstepSegment
    from hvsc.cli import main

    read = LockstepSegment.read

    def read_then_interrupt(self, x, k, t, meas, health):
        if k == 100:
            STOP.signal_name = "SIGINT"
        return read(self, x, k, t, meas, health)

    monkeypatch.setattr(LockstepSegment, "read", read_then_interrupt)
    try:
        status = main(["hil", "--duration", "3", "--out", str(tmp_path), "--no-progress"])
    finally:
        STOP.signal_name = None
    assert status == 130
    summary = json.loads((tmp_path / "hil.json").read_text())
    lines = (tmp_path / "frames.log").read_text().splitlines()
    # The loop stops at its next block of cycles (the log's flush interval).
    assert 0.2 <= summary["stopped_at_s"] < 2.9 and summary["frames"] > 1000
    assert summary["candump_frames"] == len(lines) == summary["frames"]
    frames = read_run(tmp_path / "run.mcap").channels["/can/frames"]
    assert len(frames["id"]) == summary["frames"]


def test_a_run_ending_in_safe_hold_has_an_event_for_it(tmp_path):
    """Drives 2 and 3 fall silent: two legs cannot be spared, the controller
    holds, hvsc hil exits 1 naming the safe hold, and hil.json's events say
    since when (the cycle the mode went to hold for good)."""
    import json

    from hvsc.cli import main

    sc = tmp_path / "silent23.toml"
    sc.write_text(
        '[[hil.faults]]\nkind = "silent"\nnode = 2\nstart_s = 0.2\n'
        '[[hil.faults]]\nkind = "silent"\nnode = 3\nstart_s = 0.2\n'
    )
    out = tmp_path / "out"
    status = main(["hil", str(sc), "--duration", "0.5", "--out", str(out), "--no-progress"])
    assert status == 1
    events = json.loads((out / "hil.json").read_text())["events"]
    hold = [e for e in events if "safe hold" in e["what"]]
    assert len(hold) == 1 and 0.2 < hold[0]["t"] < 0.3


def test_sdo_retries_back_off_and_a_late_answer_to_an_earlier_try_counts():
    """With back-off 2 the tries wait 1, 2 and 4 s (a loaded server answers
    late, it is not asked again as fast as it lags); an answer to the first
    try arriving during the second ends the job; with no answer at all the
    job fails after the three windows, 7 s, not 3."""
    from hil.sdo import SdoClient

    sent = []
    client = SdoClient(lambda cob, data: sent.append(data), timeout_s=1.0, retries=2, backoff=2.0)
    job = client.upload(3, 0x1017)
    times = [0.0, 0.5, 1.0, 1.01, 2.0, 2.9, 3.01]
    for t in times:
        client.poll(t)
    assert len(sent) == 2  # the first at 0, the retry after 1 s; the next not before 3 s
    answer = bytes([0x4B]) + (0x1017).to_bytes(2, "little") + bytes([0, 50, 0, 0, 0])
    assert client.on_response(3, answer, 3.1)  # the late answer to the first try
    assert job.error is None and job.value == 50 and not client.busy()

    lost = client.upload(3, 0x1017)
    sent.clear()
    t = 10.0
    while client.busy() and t < 30.0:
        client.poll(t)
        t += 0.01
    assert [round(x, 2) for x in (client.window_s(k) for k in (1, 2, 3))] == [1.0, 2.0, 4.0]
    assert len(sent) == 3 and 17.0 <= t <= 17.05
    assert lost.error == "no SDO response from node 3 to 3 tries within 7000 ms"
