"""The bus model: arbitration, wire time, bus load."""

from __future__ import annotations

import can
import pytest

from engine.hil_params import BusFault
from hil.busmodel import Arbiter, BusParams, ModeledBus
from hil.protocol import frame_bits


@pytest.fixture
def pair():
    a = can.Bus(interface="virtual", channel="bm", preserve_timestamps=True)
    b = can.Bus(interface="virtual", channel="bm", preserve_timestamps=True)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_lowest_identifier_wins_among_pending_frames(pair):
    tx, rx = pair
    arb = Arbiter(BusParams(bitrate=500e3))
    arb.passthrough = False
    bus = ModeledBus(tx, arb, is_controller=False)
    for cob in (0x300, 0x181, 0x200):
        bus.send(can.Message(arbitration_id=cob, data=bytes(8), is_extended_id=False))
    recs = arb.flush()
    assert [r.cob_id for r in recs] == [0x181, 0x200, 0x300]
    assert [rx.recv(1).arbitration_id for _ in range(3)] == [0x181, 0x200, 0x300]
    # Back to back, each taking its worst-case stuffed length at 500 kbit/s.
    assert recs[0].t_end == pytest.approx(frame_bits(8) / 500e3)
    assert recs[2].t_end == pytest.approx(3 * frame_bits(8) / 500e3)
    assert arb.load(recs[2].t_end) == pytest.approx(1.0)


def test_a_frame_sent_later_waits_for_the_bus(pair):
    tx, _ = pair
    arb = Arbiter()
    arb.passthrough = False
    clock = {"t": 0.0}
    bus = ModeledBus(tx, arb, False, clock=lambda: clock["t"])
    bus.send(can.Message(arbitration_id=0x700, data=bytes(8), is_extended_id=False))
    clock["t"] = 10e-6  # while the first is on the wire, a high-priority frame arrives
    bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    recs = arb.flush()
    assert [r.cob_id for r in recs] == [0x700, 0x080]  # no pre-emption on CAN
    assert recs[1].t_start == pytest.approx(recs[0].t_end)


def test_deadline_keeps_late_frames_pending(pair):
    tx, _ = pair
    arb = Arbiter()
    arb.passthrough = False
    bus = ModeledBus(tx, arb, False)
    for _ in range(10):
        bus.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
    recs = arb.flush(until=5 * frame_bits(8) / 1e6)
    assert len(recs) == 5
    assert len(arb.flush()) == 5


def test_drop_fault_with_burst(pair):
    tx, _ = pair
    arb = Arbiter(BusParams(faults=(BusFault(kind="drop", cob_id=0x182, probability=1.0,
                                             burst=3, end_s=1.0),)))  # fmt: skip
    arb.passthrough = False
    bus = ModeledBus(tx, arb, False)
    for cob in (0x182, 0x183, 0x182):
        bus.send(can.Message(arbitration_id=cob, data=bytes(8), is_extended_id=False))
    assert [r.cob_id for r in arb.flush()] == [0x183]
    assert arb.counts["dropped"] == 2


def test_bad_fault_parameters_are_named():
    from plant.config import ParameterError

    with pytest.raises(ParameterError, match="probability"):
        BusFault(probability=1.5)
    with pytest.raises(ParameterError, match="cob_id"):
        BusFault(cob_id=0x800)
