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


def test_candump_lines_read_back_by_python_can_as_the_frames_they_were(tmp_path):
    """frames.log as candump -L writes it, read by python-can's candump log
    reader: error frames keep CAN_ERR_FLAG (not a data frame on the same
    identifier), remote frames their DLC, 29-bit and FD frames their kind."""
    from hil.busmodel import FrameRecord
    from hil.framelog import candump_line, write_candump

    recs = [
        FrameRecord(0, 0, 1e-3, 0x080, b"", 255, "ok", error=True),  # CAN_ERR_BUSERROR
        FrameRecord(0, 0, 2e-3, 0x123, b"", 255, "ok", remote=True, dlc=4),
        FrameRecord(0, 0, 3e-3, 0x7FF, b"", 255, "ok", remote=True, dlc=0),
        FrameRecord(0, 0, 4e-3, 0x1ABCDE12, b"\x01\x02", 255, "ok", extended=True),
        FrameRecord(0, 0, 5e-3, 0x281, bytes(range(12)), 255, "ok", fd=True),
        FrameRecord(0, 0, 6e-3, 0x181, bytes(8), 1, "ok"),
    ]
    path = tmp_path / "frames.log"
    assert write_candump(recs, path, "vcan0", epoch_s=1000.0) == len(recs)
    got = list(can.CanutilsLogReader(path))
    assert [m.is_error_frame for m in got] == [True] + [False] * 5
    assert [m.is_remote_frame for m in got] == [False, True, True, False, False, False]
    assert [m.dlc for m in got[1:3]] == [4, 0]
    assert got[3].is_extended_id and got[3].arbitration_id == 0x1ABCDE12
    assert got[4].is_fd and bytes(got[4].data) == bytes(range(12))
    assert [round(m.timestamp - 1000.0, 6) for m in got] == [r.t_end for r in recs]
    # The error frame candump printed in the VM (issue 26): flag, class bits, 8 bytes.
    line = candump_line(FrameRecord(0, 0, 0.5, 0x126, b"", 255, "ok", error=True), 0, "vcan0")
    assert line == "(0000000000.500000) vcan0 20000126#0000000000000000\n"


def test_every_bitrate_default_is_the_hil_parameters_own():
    """The bitrates have one home, ``[hil]`` (engine.hil_params.HilParams):
    the bus model and the protocol's wire-time functions default to it (the
    bus model's FD data rate once defaulted to 2 Mbit/s against [hil]'s 5)."""
    import inspect

    from engine.hil_params import HilParams
    from hil import lockstep
    from hil import protocol as p

    hil = HilParams()
    assert (BusParams().bitrate, BusParams().data_bitrate) == (hil.bitrate, hil.data_bitrate)
    for fn in (p.frame_time_s, p.configured_bus_load, lockstep.collect_window_s):
        params = inspect.signature(fn).parameters
        assert params["data_bitrate"].default == hil.data_bitrate, fn.__name__
        if "bitrate" in params and params["bitrate"].default is not inspect.Parameter.empty:
            assert params["bitrate"].default == hil.bitrate, fn.__name__
