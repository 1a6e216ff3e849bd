"""Other nodes on the bus: foreign traffic, NMT and SDO from other nodes,
spoofed frames. Deterministic lockstep runs on the virtual bus; each
attack comes from a scenario fault (the segment's outside node) or from a
second python-can node on the same virtual channel."""

from __future__ import annotations

import dataclasses

import can
import numpy as np
import pytest

import hil.drive
from controller.base import MODE_FOUR_LEGS, MODE_HOLD, MODE_LOCKED, D
from engine.hil_params import BusFault, HilParams
from hil import protocol as p
from hil.link import RESTART_BACKOFF_MAX_S
from hil.run import run_lockstep
from plant.sensors import MEASUREMENTS
from plant.state import STATE

WORKSPACE_DEG = 5.0


def run(sc, *faults, bus="virtual"):
    r = run_lockstep(sc, HilParams(faults=faults), bus, show_progress=False)
    return r, r.summary(), r.run.rows


def angles_deg(rows):
    return np.degrees(np.abs(rows.x[:, STATE.slice("q")])).max()


def pressures_mpa(rows):
    p_all = rows.x[:, STATE.slice("pa", "pb")]
    return p_all.min() / 1e6, p_all.max() / 1e6


@pytest.fixture(scope="module")
def clean(hil_scenario):
    return run(hil_scenario)


def assert_same_trajectory(a, b):
    assert np.array_equal(a.x, b.x)
    assert np.array_equal(a.meas, b.meas)


@pytest.mark.parametrize(
    "fault",
    [
        BusFault(kind="foreign", cob_id=0x123, period_s=0.002, payload="0102030405060708"),
        BusFault(
            kind="foreign", cob_id=0x181, period_s=0.002, payload="00", frame_format="extended"
        ),
        BusFault(kind="foreign", cob_id=0x181, period_s=0.002, payload="", frame_format="remote"),
        BusFault(kind="foreign", cob_id=0x281, period_s=0.01, payload="00" * 12, frame_format="fd"),
        BusFault(
            kind="foreign", cob_id=0x000, period_s=0.002, payload="0201", frame_format="extended"
        ),
        BusFault(kind="foreign", cob_id=0x7E0, cob_id_last=0x7FF, period_s=0.0005, payload="ff"),
    ],
    ids=["unused-id", "29bit-on-tpdo", "remote-on-tpdo", "fd-on-tpdo2", "29bit-nmt-stop", "range"],
)
def test_frames_that_are_not_the_protocols_never_change_the_run(hil_scenario, clean, fault):
    r, s, rows = run(hil_scenario, fault)
    assert_same_trajectory(rows, clean[2])
    classes = s["frames_by_class"]
    sent = s["fault_counts"].get("ok", 0) + sum(
        1 for rec in r.segment.arbiter.records if rec.node == 255 and rec.on_wire
    )
    assert sent >= 100
    got = classes["foreign"] + classes["unknown"]
    assert got == sent
    assert classes["valid"] == clean[1]["frames_by_class"]["valid"]


def test_a_second_node_sending_before_and_during_start_up_changes_nothing(
    hil_scenario, clean, monkeypatch
):
    from hil.lockstep import LockstepSegment

    other = can.Bus(interface="virtual", channel="hostile", preserve_timestamps=True)
    start = LockstepSegment.start

    def start_with_traffic(self):
        for k in range(300):  # like cangen -g 2 already running at start-up
            msg = can.Message(
                arbitration_id=0x123, data=k.to_bytes(2, "little"), is_extended_id=False
            )
            other.send(msg)
        return start(self)

    monkeypatch.setattr(LockstepSegment, "start", start_with_traffic)
    try:
        r, s, rows = run(hil_scenario, bus="virtual:hostile")
    finally:
        other.shutdown()
    assert_same_trajectory(rows, clean[2])
    assert s["frames_by_class"]["unknown"] == 300


@pytest.mark.parametrize("command", [p.NMT_STOP, p.NMT_PRE_OPERATIONAL])
def test_nmt_stop_from_another_node_fails_safe_and_the_master_restarts_the_drive(
    hil_scenario, command
):
    sc = hil_scenario
    r, s, rows = run(sc, BusFault(kind="nmt", command=command, target=2, start_s=0.5))
    mode = rows.diag[:, D.mode]
    k = int(0.5 / sc.period_s)
    # The drive centred its spool at once: from the next cycle its valve input is 0.
    assert np.all(rows.u[k + 1 : k + 3, 1] == 0.0)
    lost, back = s["lost_at_s"]["2"], s["recovered_at_s"]["2"]
    assert 0.5 <= lost <= 0.5 + sc.period_s
    assert lost < back < 0.5 + 0.1
    assert any("configured and started" in e["what"] and e["t"] > 0.5 for e in s["events"])
    assert np.all(mode[int(back / sc.period_s) + 1 :] == MODE_FOUR_LEGS)
    assert s["master_counters"]["foreign_nmt"] == 1 and s["unrecovered_drives"] == []
    assert angles_deg(rows) < WORKSPACE_DEG


@pytest.mark.parametrize("command", [p.NMT_RESET_NODE, p.NMT_RESET_COMMUNICATION])
def test_a_reset_drive_boots_and_is_reconfigured(hil_scenario, command):
    sc = hil_scenario
    r, s, rows = run(sc, BusFault(kind="nmt", command=command, target=3, start_s=0.5))
    back = s["recovered_at_s"]["3"]
    # Some twenty objects written and read back, one SDO transfer per cycle.
    assert 0.5 < back < 0.65
    # The reset restored the EDS default heartbeat (100 ms); the master wrote 50 ms again.
    assert r.segment.drives[2].node.sdo[0x1017].raw == p.HEARTBEAT_MS
    assert any(e["what"] == "boot-up" and e["node"] == 3 for e in s["events"])
    assert angles_deg(rows) < WORKSPACE_DEG


def largest_command_step(rows, k0, k1):
    """The largest cycle-to-cycle change of any valve command in rows k0..k1."""
    return float(np.abs(np.diff(rows.u[k0:k1], axis=0)).max())


def bumpless_step_bound(sc):
    """The largest per-cycle valve-command change a bumpless hold exit may make.

    A spool change du moves a blocked piston-side chamber (its volume at
    mid-stroke) by beta K_v sqrt(p_S / 2) du T / V_A in one cycle T. The
    bound keeps that under 0.25 MPa, half the 0.5 MPa margin above vapour
    pressure that the attack bench requires (default cylinder, 2 ms: 0.037;
    the clean run's largest step is 0.007, the hold's entry, centring, 0.106)."""
    cyl = sc.plant.cylinder
    flow_per_unit = cyl.valve_coefficient * np.sqrt(cyl.supply_pressure_pa / 2)
    per_unit_pa = cyl.bulk_modulus_pa * flow_per_unit * sc.period_s / cyl.volume_a0_m3
    return 0.25e6 / per_unit_pa


def test_broadcast_nmt_stop_holds_the_platform_where_it_is(hil_scenario, clean):
    sc = hil_scenario
    r, s, rows = run(sc, BusFault(kind="nmt", command=p.NMT_STOP, target=0, start_s=0.5))
    mode = rows.diag[:, D.mode]
    k = int(0.5 / sc.period_s)
    held = np.flatnonzero(mode == MODE_HOLD)
    assert held[0] == k and mode[-1] == MODE_FOUR_LEGS  # the master restarted all four
    q = STATE.slice("q")
    drift = np.degrees(np.abs(rows.x[k : held[-1], q] - rows.x[k, q])).max()
    assert drift < 0.5 and angles_deg(rows) < WORKSPACE_DEG
    lo, hi = pressures_mpa(rows)
    assert lo > 0.5 and hi < 23.0
    assert largest_command_step(rows, held[-1], len(mode)) <= bumpless_step_bound(sc)
    for n in (1, 2, 3, 4):  # each drive lost once and back once, logged once each
        ev = [e["what"] for e in s["events"] if e["node"] == n]
        assert ev.count("lost") == ev.count("recovered") == 1


def test_the_hold_after_a_broadcast_stop_then_start_ends_bumplessly(hil_scenario, clean):
    """Another node stops every drive at 1 s and starts them 20 ms later
    (examples/hil_attack_nmt_stop_then_start_all.toml): the controller holds
    while any drive is down and, once all four are back, leaves the hold
    joining the reference from the held pose at rest, the force targets from
    the held forces (before: latched hold to the end, exit 1). From the join
    on, no valve command changes by more per cycle than
    :func:`bumpless_step_bound` (measured 0.013 here, 0.027 after a stop
    alone; leaving the hold without the force blend: 0.20), no chamber
    nears vapour pressure, and the error comes back to the clean run's."""
    from pathlib import Path

    from engine.scenario import load_scenario

    path = Path(__file__).parents[2] / "examples" / "hil_attack_nmt_stop_then_start_all.toml"
    sc = dataclasses.replace(load_scenario(path)[0], period_s=hil_scenario.period_s,
                             duration_s=hil_scenario.duration_s)  # fmt: skip
    r = run_lockstep(sc, sc.hil, show_progress=False)
    s, rows = r.summary(), r.run.rows
    mode = rows.diag[:, D.mode]
    back = max(s["recovered_at_s"].values())
    k_back = int(round(back / sc.period_s))
    assert sorted(s["recovered_at_s"]) == ["1", "2", "3", "4"] and 1.02 < back < 1.2
    assert np.all(mode[int(1.0 / sc.period_s) : k_back - 1] == MODE_HOLD)
    assert np.all(mode[k_back + 1 :] == MODE_FOUR_LEGS) and s["unrecovered_drives"] == []
    assert pressures_mpa(rows)[0] > 0.5
    assert largest_command_step(rows, k_back - 1, len(mode)) <= bumpless_step_bound(sc)
    # Tracking again: the last 0.3 s's error as small as the clean run's there.
    tail = int(0.3 / sc.period_s)
    err = np.abs(rows.diag[-tail:, D.e : D.e + 3]).max()
    assert err <= 1.5 * np.abs(clean[2].diag[-tail:, D.e : D.e + 3]).max()


@pytest.mark.parametrize("index", [0x2000, 0x1017, 0x1016, 0x1800])
def test_sdo_writes_by_another_node_are_undone(hil_scenario, index):
    sc = hil_scenario
    sub = 1 if index in (0x1016, 0x1800) else 0
    size = 4 if sub else 2
    r, s, rows = run(sc, BusFault(kind="sdo_write", target=1, index=index, subindex=sub,
                                  size=size, value=0, start_s=0.5))  # fmt: skip
    assert s["master_counters"]["config_tampered"] >= 1
    drive = r.segment.drives[0]
    # Everything the master configures is as it wrote it (a CiA 301 master's
    # values, checked here against the drive's object dictionary).
    for (idx, si), (value, _) in r.segment.link.config_objects[1].items():
        var = drive.node.sdo[idx] if idx in (0x1017, 0x2000) else drive.node.sdo[idx][si]
        assert var.raw == value
    assert drive.node.sdo[0x2000].raw == p.SETPOINT_TIMEOUT_MS
    assert drive.node.sdo[0x1017].raw == p.HEARTBEAT_MS
    assert drive.node.sdo[0x1800][1].raw == p.TPDO1_BASE + 1
    restored = [e["t"] for e in s["events"] if "restoring" in e["what"]]
    assert restored and restored[0] - 0.5 <= p.HEARTBEAT_MS / 1000


def test_a_single_spoofed_fault_frame_is_contradicted_and_the_drive_kept(hil_scenario, clean):
    sc = hil_scenario
    r, s, rows = run(
        sc,
        BusFault(
            kind="spoof",
            cob_id=0x182,
            spoof_field="status_word",
            value=p.STATE_FAULT,
            start_s=0.5,
            end_s=0.5 + sc.period_s,
        ),
    )
    assert s["master_counters"].get("fault_report_contradicted", 0) == 1
    assert np.all(rows.diag[:, D.mode] == MODE_FOUR_LEGS)
    assert r.segment.drives[1].state == p.STATE_ACTIVE


def test_a_spoofed_emcy_alone_does_not_drop_a_healthy_drive(hil_scenario):
    sc = hil_scenario
    r, s, rows = run(
        sc,
        BusFault(
            kind="foreign",
            cob_id=p.EMCY_BASE + 2,
            payload="00ff010000000000",
            period_s=1.0,
            start_s=0.5,
            end_s=0.501,
        ),
    )
    assert s["master_counters"].get("fault_report_contradicted", 0) == 1
    assert np.all(rows.diag[:, D.mode] == MODE_FOUR_LEGS)


def test_a_spoofed_reset_does_not_readmit_a_faulted_drive(hil_scenario):
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(hil_scenario, fault=FaultConfig(leg=2, time_s=0.5, valve="block"))
    r, s, rows = run(
        sc,
        BusFault(
            kind="foreign",
            cob_id=p.EMCY_BASE + 2,
            payload="0000000000000000",
            period_s=0.002,
            start_s=0.6,
        ),
        BusFault(
            kind="spoof",
            cob_id=0x182,
            spoof_field="status_word",
            value=p.STATE_ACTIVE,
            period_s=0.002,
            start_s=0.6,
        ),
    )
    k = int(0.52 / sc.period_s)
    # Not readmitted: the blocked drive stays a locked leg (its fault reaction).
    assert np.all(rows.health[k:, 1] == -1.0) and "2" not in s["recovered_at_s"]
    assert np.all(rows.diag[k:, D.mode] == MODE_LOCKED)


def test_a_position_beyond_the_stroke_is_implausible(hil_scenario):
    sc = hil_scenario
    half = sc.plant.cylinder.stroke_m / 2
    r, s, rows = run(
        sc,
        BusFault(
            kind="spoof",
            cob_id=0x181,
            spoof_field="position_m",
            value=half + 0.01,
            start_s=0.5,
            end_s=0.6,
        ),
    )
    k = int(0.5 / sc.period_s)
    assert s["frames_by_class"]["implausible"] >= 50
    assert np.abs(rows.meas[k:, MEASUREMENTS.at.x]).max() <= half
    assert s["lost_at_s"]["1"] - 0.5 <= 3 * sc.period_s


def test_a_negative_absolute_pressure_is_implausible(hil_scenario):
    sc = hil_scenario
    r, s, rows = run(
        sc,
        BusFault(
            kind="spoof", cob_id=0x283, spoof_field="p_a_pa", value=-1e6, start_s=0.5, end_s=0.52
        ),
    )
    assert s["frames_by_class"]["implausible"] == 10
    assert rows.meas[:, MEASUREMENTS.at.pa + 2].min() > -0.1e6


@pytest.mark.parametrize("leg", [1, 4])
def test_a_position_offset_step_on_one_leg_is_isolated_and_the_leg_dropped(hil_scenario, leg):
    sc = hil_scenario
    r, s, rows = run(
        sc,
        BusFault(
            kind="spoof", cob_id=0x180 + leg, spoof_field="position_m", offset=0.005, start_s=0.5
        ),
    )
    k = int(0.5 / sc.period_s)
    assert s["lost_at_s"][str(leg)] - 0.5 <= 3 * sc.period_s
    assert any("sensor fault" in e["what"] for e in s["events"])
    # Latched, and reported locked (-1): the drive is alive and gets centred setpoints.
    assert np.all(rows.health[k + 3 :, leg - 1] == -1.0)
    assert np.all(rows.diag[k + 3 :, D.mode] == MODE_LOCKED)
    assert not s["emcy"]  # the other legs do not fight it into over-pressure
    # The forged length never reached the controller: it holds the last good one.
    assert np.all(rows.meas[k:, leg - 1] == rows.meas[k - 1, leg - 1])
    assert angles_deg(rows) < WORKSPACE_DEG + 0.5


def test_a_slowly_growing_offset_is_caught_by_the_sensor_parity(hil_scenario):
    sc = hil_scenario
    faults = [
        BusFault(
            kind="spoof",
            cob_id=0x181,
            spoof_field="position_m",
            offset=2e-4 * (k + 1),
            start_s=0.5 + 0.05 * k,
            end_s=0.55 + 0.05 * k,
        )
        for k in range(20)
    ]
    r, s, rows = run(sc, *faults)
    t_hold = s["safe_hold_requested_at_s"]
    threshold_offset = r.segment.link.parity.detectable_offset_m(0)
    # 0.2 mm more every 50 ms: the offset crosses the detectable size at
    # 0.5 + 0.05 (ceil(size / 0.2 mm) - 1) s; detection follows within two cycles.
    crossing = 0.5 + 0.05 * (np.ceil(threshold_offset / 2e-4 - 1e-9) - 1)
    assert t_hold is not None and crossing <= t_hold <= crossing + 0.05 + 2 * sc.period_s
    assert rows.diag[-1, D.mode] == MODE_HOLD
    # The hold is the master's, not a loss of the drives: none "recovers"
    # (before: "recovered" was logged for every drive in every cycle after it)
    # but drive 1 after each time the flow check dropped it (a forged 0.2 mm
    # step is oil no valve moved; hil.plausibility.FlowCheck), once per drop,
    # when its restart (with back-off) is done and its readings judged anew.
    back = [e["t"] for e in s["events"] if e["what"] == "recovered"]
    drops = [e["t"] for e in s["events"] if "do not obey the valve's flow" in e["what"]]
    anew = [e["t"] for e in s["events"] if e["what"] == "flow fault re-checked after its restart"]
    assert {e["node"] for e in s["events"] if "valve's flow" in e["what"]} == {1}
    assert {e["node"] for e in s["events"] if e["what"] == "recovered"} <= {1}
    assert len(back) <= len(drops)
    for t in back:
        last_drop = max(d for d in drops if d < t)
        assert any(last_drop < a <= t for a in anew)
    assert angles_deg(rows) < WORKSPACE_DEG


def test_fuzz_15000_random_frames_are_each_counted_once_and_the_drives_come_back(hil_scenario):
    """Random identifiers (the protocol's among them), DLC 0-8, extended,
    remote and FD frames from an outside node, ten per cycle for 3 s (the
    bus overloaded). Each frame is counted once, the platform stays safe,
    and once the traffic stops every drive is back within the longest
    restart back-off and one configuration (before: restarts were capped at
    five and random traffic lost all four drives for good)."""
    from hil.busmodel import OUTSIDE_NODE, Arbiter

    rng = np.random.default_rng(8)
    inject = Arbiter.inject

    def inject_random(self, now, until):
        inject(self, now, until)
        for _ in range(10 if now < 3.0 - 1e-9 else 0):
            kind = rng.integers(0, 5)
            cid = int(
                rng.choice(
                    [
                        rng.integers(0, 0x800),
                        0x180 + rng.integers(1, 5),
                        0x280 + rng.integers(1, 5),
                        0x700 + rng.integers(1, 5),
                        0x580 + rng.integers(1, 5),
                        0x080 + rng.integers(0, 5),
                        0,
                    ]
                )
            )
            n = int(rng.integers(0, 9))
            data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            msg = can.Message(
                arbitration_id=cid if kind != 1 else int(rng.integers(0, 2**29)),
                data=data if kind != 2 else b"",
                dlc=n,
                is_extended_id=kind == 1,
                is_remote_frame=kind == 2,
                is_fd=kind == 3,
                check=False,
            )
            self.submit(None, msg, now + (until - now) * rng.random(), OUTSIDE_NODE)

    sc = dataclasses.replace(hil_scenario, duration_s=4.2)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Arbiter, "inject", inject_random)
        r, s, rows = run(sc, BusFault(kind="foreign", cob_id=0x7FF, period_s=10.0, payload=""))
    records = r.segment.arbiter.records
    outside = [x for x in records if x.node == OUTSIDE_NODE and x.on_wire]
    heard = sum(1 for x in records if x.node != 0 and x.on_wire)
    assert (
        len(outside) >= 15000 * 0.5 and sum(1 for x in records if x.node == OUTSIDE_NODE) >= 15000
    )
    assert sum(s["frames_by_class"].values()) == heard  # each frame in exactly one class
    assert angles_deg(rows) < WORKSPACE_DEG + 0.5
    from hil.link import RESTART_BACKOFF_MAX_S

    back_by = 3.0 + RESTART_BACKOFF_MAX_S + 0.15  # the longest back-off, then ~80 ms configuration
    assert s["unrecovered_drives"] == []
    k = int(round(back_by / sc.period_s))
    assert np.all(rows.health[k:] == 1.0)


@pytest.mark.parametrize("lost_side", ["master", "drives"])
def test_a_lost_frame_under_a_flood_ends_in_a_named_error_not_a_hang(hil_scenario, lost_side):
    """Over a real socket whose receive queue overflowed, an awaited frame
    never comes while a flooding node keeps recv busy: the first foreign
    frame stamped more than the wait after the send ends the run with a
    StartupError (before the guard, this loop never returned)."""
    import time

    from hil.link import StartupError
    from hil.lockstep import LockstepSegment
    from hil.machine import Machine

    sc = hil_scenario
    seg = LockstepSegment(
        "virtual:overflow",
        Machine.for_scenario(sc),
        sc.plant,
        HilParams(),
        period_s=sc.period_s,
        in_process=False,  # the socket path, as over SocketCAN
    )
    seg.wait_s = 1.0  # as over SocketCAN
    raw = seg._raw_master if lost_side == "master" else seg._raw_drives
    late = []

    def recv_flood_only(timeout=None):  # the kernel dropped every own frame
        on_time = seg._waiting[lost_side] == 0
        stamp = time.time() + (0.0 if on_time else 2.0)
        if not on_time:
            late.append(stamp)
        return can.Message(arbitration_id=0x123, data=b"\x01", timestamp=stamp)

    raw.recv = recv_flood_only
    try:
        with pytest.raises(StartupError, match=f"lost .* frame.* to the {lost_side}.*overflowed"):
            seg.start()
    finally:
        seg.shutdown()
    assert len(late) == 1  # it stopped at the first frame stamped after the wait


def test_a_socket_bus_gets_a_larger_receive_queue_from_the_kernel():
    import socket

    from hil.buses import RECEIVE_QUEUE_BYTES, _enlarge_receive_queue

    class SocketBus:  # what python-can's SocketcanBus exposes
        def __init__(self) -> None:
            self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    bus = SocketBus()
    try:
        before = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        _enlarge_receive_queue(bus)
        after = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        bus.socket.close()
    with open("/proc/sys/net/core/rmem_max") as fh:
        cap = int(fh.read())
    # Linux doubles the value for its bookkeeping; without CAP_NET_ADMIN it stops at rmem_max.
    assert after > before
    assert after in (2 * RECEIVE_QUEUE_BYTES, 2 * min(cap, RECEIVE_QUEUE_BYTES))


def test_foreign_frames_stamped_within_the_wait_do_not_count_as_a_loss(hil_scenario):
    """The other side of the guard: a backlog of foreign frames read while
    waiting, all stamped before the wait ran out, then the awaited frames."""
    import time

    from hil.lockstep import LockstepSegment
    from hil.machine import Machine

    sc = hil_scenario
    seg = LockstepSegment(
        "virtual:backlog",
        Machine.for_scenario(sc),
        sc.plant,
        HilParams(),
        period_s=sc.period_s,
        in_process=False,  # the socket path, as over SocketCAN
    )
    seg.wait_s = 1.0
    real_recv, served = seg._raw_master.recv, [0]

    def recv_backlog_first(timeout=None):
        if seg._waiting["master"] and served[0] % 20 != 19:
            served[0] += 1
            return can.Message(arbitration_id=0x123, data=b"\x02", timestamp=time.time() - 0.5)
        served[0] += 1
        return real_recv(timeout)

    seg._raw_master.recv = recv_backlog_first
    try:
        seg.start()
    finally:
        seg.shutdown()
    assert all(d.state == p.STATE_ACTIVE for d in seg.drives)
    assert seg.link.stats.frames["foreign"] >= 19 * 10  # (python-can frames are 29-bit by default)


def test_setpoints_from_another_node_are_not_followed(hil_scenario):
    """RPDO1 of node 1 at +100 % after every master setpoint for 0.2 s: the
    drive sees two setpoints in one SYNC period, follows neither, holds
    (EMCY 0xFF03, status HOLD) and the master takes it as a locked leg
    (before: the drive followed the attacker, 10.1/11.9 deg, three drives
    in FAULT, chambers at vapour pressure and 23 MPa)."""
    sc = hil_scenario
    full = p.pack_rpdo1(p.CW_ENABLE | p.CW_ACTIVE, 1.0).hex()
    attack = BusFault(kind="foreign", cob_id=p.RPDO1_BASE + 1, payload=full, period_s=sc.period_s,
                      start_s=0.5 + 0.975 * sc.period_s, end_s=0.7)  # fmt: skip
    r, s, rows = run(sc, attack)
    recs = r.segment.arbiter.records
    forged = [x for x in recs if x.node == 255 and x.on_wire]
    assert len(forged) == 100 and s["master_counters"]["foreign_rpdo"] == 100
    # Each forged frame went on the wire after the master's setpoint of its cycle.
    for x in forged:
        mine = [y.t_end for y in recs if y.cob_id == p.RPDO1_BASE + 1 and y.node == 0
                and x.t_start - sc.period_s < y.t_end <= x.t_start]  # fmt: skip
        assert len(mine) == 1
    drive = r.segment.drives[0]
    (t_hold, why), *rest = drive.fail_safe_at
    assert why == "second setpoint producer" and not rest
    assert 0.5 < t_hold <= 0.5 + 2 * sc.period_s
    assert (t_hold, p.EMCY_SECOND_PRODUCER) in drive.emcy_sent
    k0, k1 = int(round(t_hold / sc.period_s)), int(round(0.7 / sc.period_s))
    assert np.all(rows.u[k0 : k1 + 1, 0] == 0.0)  # centred, never the attacker's +100 %
    assert np.all(rows.health[k0 + 1 : k1, 0] == -1.0)  # reported HOLD: a locked leg
    assert np.all(rows.diag[k1 + 5 :, D.mode] == MODE_FOUR_LEGS)  # followed again after it
    assert angles_deg(rows) < WORKSPACE_DEG
    assert pressures_mpa(rows)[0] > 0.5


def test_every_attack_example_loads_and_attacks_from_1_s():
    """examples/hil_attack_*.toml are the bench's attacks (bench/can_attacks.py)."""
    from pathlib import Path

    from engine.scenario import load_scenario

    files = sorted((Path(__file__).parents[2] / "examples").glob("hil_attack_*.toml"))
    assert len(files) >= 10
    for f in files:
        sc = load_scenario(f)[0]
        first = min(x.start_s for x in sc.hil.faults)
        assert first == pytest.approx(1.0, abs=2e-3)
        assert sc.duration_s == 3.0


def test_a_silent_locked_drive_replayed_as_active_is_found_and_taken_as_locked(hil_scenario):
    """Drive 4 blocks (spool centred) and falls silent at 1 s; another node
    replays its last TPDOs as ACTIVE and its heartbeat as OPERATIONAL
    (examples/hil_attack_hidden_locked_leg4.toml). The replayed readings
    repeat bit for bit, which the drive's noisy sensors never do: the leg is
    dropped within three cycles and taken as locked, which is what the
    drive really is (before: nothing noticed, legs 1-3 at 0.01 MPa)."""
    from pathlib import Path

    from engine.scenario import load_scenario

    path = Path(__file__).parents[2] / "examples" / "hil_attack_hidden_locked_leg4.toml"
    sc = dataclasses.replace(load_scenario(path)[0], period_s=hil_scenario.period_s,
                             duration_s=1.5)  # fmt: skip
    r = run_lockstep(sc, sc.hil, show_progress=False)
    s, rows = r.summary(), r.run.rows
    found = [e["t"] for e in s["events"] if "stuck or replayed" in e["what"] and e["node"] == 4]
    assert len(found) == 1 and 1.0 < found[0] <= 1.0 + 4 * sc.period_s
    k = int(round(found[0] / sc.period_s))
    drive = r.segment.drives[3]
    assert drive.state == p.STATE_FAULT and drive.fail_safe == "block"
    assert np.all(rows.u[k:, 3] == 0.0) and np.all(rows.bypass[k:, 3] == 0.0)  # really locked
    assert np.all(rows.health[k:, 3] == -1.0)
    assert np.all(rows.diag[k:, D.mode] == MODE_LOCKED)
    assert pressures_mpa(rows)[0] > 0.5


@pytest.mark.parametrize("phase_s", [0.0003, 0.0012, 0.0016])
def test_a_second_tpdo_producer_is_seen_at_any_phase_of_the_cycle(hil_scenario, phase_s):
    """A forged copy of drive 1's TPDO1 (position +10 mm) every cycle at
    ``phase_s`` after SYNC: before the master's readings (two in a cycle) or
    after them and its setpoints (before: begin_cycle reset the count and a
    producer timed after the master went unseen). Either way the readings
    around it are not trusted: drive 1 is lost within the miss limit and,
    alive on centred setpoints, taken as locked from the cycle it is
    dropped (hil.health.dropped_drive_is_locked); the forged length never
    reaches the controller."""
    sc = dataclasses.replace(hil_scenario, duration_s=0.8)
    spoof = BusFault(kind="spoof", cob_id=0x181, period_s=sc.period_s, start_s=0.5 + phase_s,
                     spoof_field="position_m", offset=0.01)  # fmt: skip
    r, s, rows = run(sc, spoof)
    assert s["master_counters"]["second_tpdo_in_cycle"] >= 140
    assert 0.5 <= s["lost_at_s"]["1"] <= 0.5 + 4 * sc.period_s
    k = int(round(s["lost_at_s"]["1"] / sc.period_s))
    assert np.all(rows.health[k:, 0] == -1.0)
    assert np.all(rows.diag[k + 1 :, D.mode] == MODE_LOCKED)
    leg1 = rows.meas[:, MEASUREMENTS.at.x]
    assert np.abs(np.diff(leg1)).max() < 1e-3  # no 10 mm jump ever accepted
    assert angles_deg(rows) < WORKSPACE_DEG


def test_corrupted_sdo_responses_during_reconfiguration_do_not_lose_the_drive(hil_scenario):
    """Drive 2 is reset by another node at 0.5 s and every SDO response it
    sends is corrupted on the wire until 0.7 s: each configuration attempt
    fails on a garbled read (logged), is retried with a doubling back-off,
    and the first one after the corruption ends takes the drive back."""
    sc = dataclasses.replace(hil_scenario, duration_s=1.2)
    r, s, rows = run(
        sc,
        BusFault(kind="nmt", command=p.NMT_RESET_NODE, target=2, start_s=0.5),
        BusFault(kind="corrupt", cob_id=p.SDO_TX_BASE + 2, probability=1.0, start_s=0.5,
                 end_s=0.7),
    )  # fmt: skip
    ev = [(e["t"], e["what"]) for e in s["events"] if e["node"] == 2]
    failed = [t for t, what in ev if what.startswith("configuration failed")]
    assert len(failed) >= 2 and all(0.5 <= t < 0.7 for t in failed)
    back = s["recovered_at_s"]["2"]
    assert 0.7 < back < 0.7 + RESTART_BACKOFF_MAX_S and s["unrecovered_drives"] == []
    assert np.all(rows.health[int(round(back / sc.period_s)) :, 1] == 1.0)


class _GlitchingSensor(hil.drive.DriveEmulator):
    """Drive 2's position sensor reads 10 mm off from 0.5 to 0.56 s (a real
    glitch that passes), its frames otherwise as they are."""

    def on_sync(self, can_id, data, timestamp):  # type: ignore[no-untyped-def]
        machine = self.machine
        if self.id == 2 and 0.5 <= self.now < 0.56:
            real = machine.reading

            def off(leg):  # type: ignore[no-untyped-def]
                x, pa, pb, spool = real(leg)
                return x + 0.01, pa, pb, spool

            machine.reading = off  # type: ignore[method-assign]
            try:
                super().on_sync(can_id, data, timestamp)
            finally:
                del machine.reading
        else:
            super().on_sync(can_id, data, timestamp)


def test_a_sensor_fault_is_judged_anew_after_a_restart(hil_scenario, monkeypatch):
    """Drive 2's position jumps 10 mm for 60 ms: the step check (the valve
    cannot move it so far in a cycle) sets its sensor fault and the leg is
    dropped. Once the glitch is gone, an NMT stop from another node at 0.8 s
    gets the drive restarted by the master, and the restart judges the
    sensor anew: it is followed again and the run ends on four legs (before,
    only a boot cleared a sensor fault: the 2e5 fuzz ended with drive 4 up,
    ACTIVE and never followed again)."""
    monkeypatch.setattr(hil.drive, "DriveEmulator", _GlitchingSensor)
    sc = dataclasses.replace(hil_scenario, duration_s=1.3)
    stop = BusFault(kind="nmt", command=p.NMT_STOP, target=2, start_s=0.8)
    r, s, rows = run(sc, stop)
    ev = [(e["t"], e["what"]) for e in s["events"] if e["node"] == 2]
    faulted = [t for t, w in ev if "position jumped" in w]
    rechecked = [t for t, w in ev if "sensor fault re-checked" in w]
    assert len(faulted) == 1 and 0.5 < faulted[0] < 0.56
    assert len(rechecked) == 1 and 0.8 < rechecked[0] < 0.9
    assert s["unrecovered_drives"] == [] and s["recovered_at_s"]["2"] >= rechecked[0]
    assert np.all(rows.diag[int(1.0 / sc.period_s) :, D.mode] == MODE_FOUR_LEGS)
    assert angles_deg(rows) < WORKSPACE_DEG and pressures_mpa(rows)[0] > 0.5
