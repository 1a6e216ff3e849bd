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


def _reference_order(frames, bitrate):
    """The wire order by the rule itself, brute force: whenever the bus falls
    idle, of the frames submitted by then the lowest identifier goes; if none
    is, the first to come (ties: lowest identifier, then submission order)."""
    pending = list(enumerate(frames))
    free, out = 0.0, []
    while pending:
        ready = [e for e in pending if e[1][0] <= free]
        i, (t, cob, n) = min(ready or pending, key=lambda e: (
            0.0 if ready else e[1][0], e[1][1], e[0]))  # fmt: skip
        start = max(free, t)
        free = start + frame_bits(n) / bitrate
        out.append((cob, start, free))
        pending.remove((i, (t, cob, n)))
    return out


@pytest.mark.parametrize("seed", range(20))
def test_wire_order_matches_the_arbitration_rule_on_generated_traffic(seed):
    import random

    rng = random.Random(seed)
    frames = [(rng.choice([0.0, rng.uniform(0, 2e-3)]), rng.randrange(0x800), rng.randrange(9))
              for _ in range(rng.randrange(1, 40))]  # fmt: skip
    arb = Arbiter(BusParams(tx_queue_frames=64))
    arb.passthrough = False
    for t, cob, n in frames:
        arb.submit_frame(None, cob, bytes(n), t, 1)
    got = []
    while (f := arb.step()) is not None:
        r = arb.records[-1]
        got.append((f.arbitration_id, r.t_start, r.t_end))
    want = _reference_order(frames, 1e6)
    assert [g[0] for g in got] == [w[0] for w in want]
    assert [t for g in got for t in g[1:]] == pytest.approx([t for w in want for t in w[1:]])
