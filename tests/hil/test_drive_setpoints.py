"""A drive actuates its synchronous RPDO at the next SYNC (CiA 301), control
word included, and only when it was the period's one setpoint: a forged RPDO
sent ahead of the master's can neither drive the valve nor reset a fault."""

from __future__ import annotations

import uuid

import can
import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.scenario import load_scenario
from hil import protocol as p
from hil.drive import DriveEmulator
from hil.machine import Machine
from plant.state import U

ENABLE_ACTIVE = p.CW_ENABLE | p.CW_ACTIVE


class _Bench:
    """Drive 1 alone on a virtual bus, its handlers called in bus order."""

    def __init__(self) -> None:
        scenario, _ = load_scenario(None)
        self.machine = Machine.for_scenario(scenario)
        self.bus = can.Bus(interface="virtual", channel=f"drive-{uuid.uuid4()}")
        network = canopen.Network(self.bus)
        self.drive = DriveEmulator(1, network, self.machine, 0.05, "float")
        self.drive.node.nmt.on_command(0, bytearray([p.NMT_START, 1]), 0.0)
        self.t = 0.0

    def rpdo(self, cw: int, spool: float) -> None:
        self.drive.on_rpdo(p.RPDO1_BASE + 1, bytearray(p.pack_rpdo1(cw, spool)), self.t)

    def sync(self) -> None:
        self.t += 2e-3
        self.drive.tick(self.t)
        self.machine.sample(0)
        self.drive.on_sync(p.SYNC_ID, bytearray(), self.t)

    def valve(self) -> float:
        return float(self.machine.inputs[U.valve])


@pytest.fixture
def bench():
    b = _Bench()
    b.sync()  # the first period starts
    yield b
    b.bus.shutdown()


def test_a_setpoint_acts_at_the_next_sync_not_on_receipt(bench):
    sent = 0.3
    bench.rpdo(ENABLE_ACTIVE, sent)
    assert bench.drive.state != p.STATE_ACTIVE and bench.valve() == 0.0
    bench.sync()
    assert bench.drive.state == p.STATE_ACTIVE
    assert bench.valve() == pytest.approx(p.unpack_rpdo1(p.pack_rpdo1(0, sent))[1])


def test_a_forged_reset_ahead_of_the_masters_frame_leaves_the_fault(bench):
    bench.drive._fault(p.EMCY_END_STOP)  # its cause is gone: the piston is off the stop
    bench.sync()
    bench.rpdo(p.CW_RESET_FAULT, 0.0)  # forged, first in the period
    bench.rpdo(0, 0.0)  # the master's
    bench.sync()
    assert bench.drive.state == p.STATE_FAULT
    # A period with one reset edge is obeyed: the fault could be reset.
    bench.rpdo(p.CW_RESET_FAULT, 0.0)
    bench.sync()
    assert bench.drive.state == p.STATE_DISABLED


@settings(max_examples=60, deadline=None)
@given(
    forged=st.lists(
        st.tuples(st.integers(0, 0xFFFF), st.floats(-1.0, 1.0)), min_size=1, max_size=3
    ),
    position=st.integers(0, 3),
    start_active=st.booleans(),
)
def test_no_period_with_a_second_producer_moves_the_valve(forged, position, start_active):
    """Whatever the forged frames say and wherever the master's frame sits
    among them, the period ends with the spool centred: an ACTIVE drive in
    HOLD, any other in the state it was in (a second producer enables nothing)."""
    b = _Bench()
    try:
        b.sync()
        if start_active:
            b.rpdo(ENABLE_ACTIVE, 0.2)
            b.sync()
        before = b.drive.state
        assert before == (p.STATE_ACTIVE if start_active else p.STATE_INIT)
        frames = list(forged)
        frames.insert(min(position, len(frames)), (ENABLE_ACTIVE, 0.2))
        for cw, sp in frames:
            b.rpdo(cw, sp)
        b.sync()
        assert b.drive.state == (p.STATE_HOLD if start_active else before)
        assert b.valve() == 0.0
    finally:
        b.bus.shutdown()


def test_no_fault_reset_while_the_masters_heartbeat_is_missing(bench):
    """The drive watches the master's heartbeat (0x1016.1): once it is
    overdue, a reset edge leaves the fault and its fail-safe; heard again,
    the same edge is taken."""
    drive = bench.drive
    drive.consumer_node, drive.consumer_s = p.MASTER_NODE_ID, 0.1
    drive.on_master_heartbeat(p.HEARTBEAT_BASE + p.MASTER_NODE_ID, bytearray([5]), bench.t)
    drive._fault(p.EMCY_END_STOP)
    while bench.t <= 0.1 + 4e-3:  # the heartbeat's consumer time runs out
        bench.sync()
    assert not drive.master_alive()
    bench.rpdo(p.CW_RESET_FAULT, 0.0)
    bench.sync()
    assert drive.state == p.STATE_FAULT
    bench.rpdo(0, 0.0)
    bench.sync()
    drive.on_master_heartbeat(p.HEARTBEAT_BASE + p.MASTER_NODE_ID, bytearray([5]), bench.t)
    bench.rpdo(p.CW_RESET_FAULT, 0.0)
    bench.sync()
    assert drive.state == p.STATE_DISABLED


@settings(max_examples=200, deadline=None)
@given(
    consumer_s=st.sampled_from([0.0, -1.0, 0.1, 0.05, 1e-9]),
    heard=st.floats(-1.0, 0.5, allow_nan=False),
    now=st.floats(0.0, 1.0, allow_nan=False),
)
def test_the_watchdog_and_status_word_judge_the_master_as_master_alive(consumer_s, heard, now):
    """status_word's master-lost bit and _watch's hold (both with the check
    written out, hil.drive) say what master_alive() says, at the edges too."""
    b = _Bench()
    try:
        drive = b.drive
        drive._actuate(ENABLE_ACTIVE, 0.1)
        drive.consumer_node, drive.consumer_s = p.MASTER_NODE_ID, consumer_s
        drive.master_heartbeat_t = -1.0 if heard < 0 else heard
        drive.now = drive.last_setpoint_t = now  # no setpoint timeout
        if heard >= 0 and consumer_s > 0:  # just inside and just beyond the consumer time
            drive.now = drive.last_setpoint_t = heard + consumer_s + 1e-9 + (now - 0.5) * 1e-9
        alive = drive.master_alive()
        assert bool(drive.status_word() & p.SW_MASTER_LOST) == (not alive)
        drive._watch()
        assert (drive.state == p.STATE_ACTIVE) == alive
        assert (drive.emcy_sent[-1:] == [(drive.now, p.EMCY_HEARTBEAT)]) == (not alive)
    finally:
        b.bus.shutdown()
