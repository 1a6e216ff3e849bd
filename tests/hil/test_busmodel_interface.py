"""python-can's interface tests for a bus, run on a plain virtual pair and on
a ModeledBus pair around virtual buses: ModeledBus is a can.BusABC and must
behave like one.

Ported from python-can 4.6's test suite (back2back_test.py,
contextmanager_test.py, test_message_filtering.py, notifier_test.py,
simplecyclic_test.py), as far as they apply to a bus. The deliberate
difference: a ModeledBus stamps received frames with the simulated end of
transmission on the wire, not the host clock, so the timestamp tests of
back2back (absolute, sub-second resolution against time.time()) do not
apply to it.
"""

from __future__ import annotations

import itertools
import time

import can
import pytest

from engine.hil_params import BusFault
from hil import protocol as p
from hil.busmodel import Arbiter, BusParams, ModeledBus

_names = itertools.count()


def open_pair(
    kind: str, arbiter: Arbiter | None = None, channel: str | None = None
) -> tuple[can.BusABC, can.BusABC]:
    channel = channel or f"iface{next(_names)}"
    a = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    b = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    if kind == "virtual":
        return a, b
    arb = arbiter or Arbiter(BusParams(), immediate=True)
    arb.passthrough = False
    return ModeledBus(a, arb, True), ModeledBus(b, arb, False)


@pytest.fixture(params=["virtual", "modeled"])
def pair(request):
    bus1, bus2 = open_pair(request.param, channel=request.node.name)
    yield bus1, bus2
    bus1.shutdown()
    bus2.shutdown()


def check_received(recv: can.Message | None, sent: can.Message) -> None:
    assert recv is not None
    assert recv.arbitration_id == sent.arbitration_id
    assert recv.is_extended_id == sent.is_extended_id
    assert recv.is_remote_frame == sent.is_remote_frame
    assert recv.is_error_frame == sent.is_error_frame
    assert recv.is_fd == sent.is_fd
    assert recv.bitrate_switch == sent.bitrate_switch
    assert recv.error_state_indicator == sent.error_state_indicator
    assert recv.dlc == sent.dlc
    if not sent.is_remote_frame:
        assert bytes(recv.data) == bytes(sent.data)


def send_and_receive(bus1: can.BusABC, bus2: can.BusABC, msg: can.Message) -> None:
    bus1.send(msg)
    check_received(bus2.recv(0.1), msg)
    msg.arbitration_id += 1
    bus2.send(msg)
    check_received(bus1.recv(0.1), msg)


MESSAGES = {
    "standard": dict(is_extended_id=False, arbitration_id=0x100, data=[1, 2, 3, 4, 5, 6, 7, 8]),
    "extended": dict(is_extended_id=True, arbitration_id=0x123456, data=[10, 11, 12, 13, 14]),
    "remote": dict(is_extended_id=False, arbitration_id=0x200, is_remote_frame=True, dlc=4),
    "dlc_less_than_eight": dict(is_extended_id=False, arbitration_id=0x300, data=[4, 5, 6]),
    "zero_dlc": dict(is_extended_id=False, arbitration_id=0x301, data=[]),
    "fd": dict(is_fd=True, is_extended_id=True, arbitration_id=0x56789, data=list(range(64))),
    "fd_brs": dict(is_fd=True, bitrate_switch=True, is_extended_id=True, arbitration_id=0x98765,
                   data=list(range(64))),
    "fd_esi": dict(is_fd=True, error_state_indicator=True, arbitration_id=0x123, data=[1] * 12),
}  # fmt: skip


@pytest.mark.parametrize("name", MESSAGES)
def test_every_kind_of_frame_crosses_unchanged(pair, name):
    send_and_receive(*pair, can.Message(**MESSAGES[name]))


def test_no_message(pair):
    assert pair[0].recv(0.05) is None


def test_multiple_shutdown(pair):
    pair[0].shutdown()
    pair[0].shutdown()


def test_unique_message_instances(pair, request):
    """A receiver gets its own copy; changing the sent message afterwards
    changes neither what was received nor what is on the wire."""
    bus1, bus2 = pair
    third = can.Bus(interface="virtual", channel=request.node.name, preserve_timestamps=True)
    try:
        msg = can.Message(arbitration_id=0x42, data=[1, 2, 3], is_extended_id=False)
        before = (type(msg), msg.timestamp)
        bus1.send(msg)
        msg.data[0] = 99
        a, b = bus2.recv(0.1), third.recv(0.1)
        assert a is not msg and b is not msg and a is not b
        assert bytes(a.data) == bytes(b.data) == b"\x01\x02\x03"
        assert (type(msg), msg.timestamp) == before  # the caller's object is untouched
    finally:
        third.shutdown()


def test_context_manager_and_use_after_shutdown(pair):
    bus1, bus2 = pair
    with bus1, bus2:
        bus1.send(can.Message(arbitration_id=0x100, data=[0, 1], is_extended_id=False))
        assert bus2.recv(0.1)
    with pytest.raises(can.CanError):
        bus2.recv(0)
    with pytest.raises(can.CanError):
        bus1.send(can.Message(arbitration_id=0x100, data=[0, 1], is_extended_id=False))


def test_software_filters(pair):
    bus1, bus2 = pair
    bus2.set_filters([{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    for cid in (0x100, 0x123, 0x124):
        bus1.send(can.Message(arbitration_id=cid, is_extended_id=False))
    bus1.send(can.Message(arbitration_id=0x123, is_extended_id=True))
    got = []
    while (m := bus2.recv(0.05)) is not None:
        got.append((m.arbitration_id, m.is_extended_id))
    assert got == [(0x123, False)]


def test_notifier_delivers_to_listeners(pair):
    bus1, bus2 = pair
    reader = can.BufferedReader()
    notifier = can.Notifier(bus2, [reader], timeout=0.01)
    try:
        bus1.send(can.Message(arbitration_id=0x10, data=[7], is_extended_id=False))
        msg = reader.get_message(1.0)
    finally:
        notifier.stop()
    assert msg is not None and msg.arbitration_id == 0x10


def test_send_periodic_sends_until_stopped(pair):
    bus1, bus2 = pair
    msg = can.Message(arbitration_id=0x77, data=[1], is_extended_id=False)
    task = bus1.send_periodic(msg, 0.01)
    got = 0
    while got < 3:
        assert bus2.recv(1.0) is not None
        got += 1
    task.stop()
    time.sleep(0.05)
    while bus2.recv(0) is not None:
        pass
    time.sleep(0.05)
    assert bus2.recv(0) is None  # nothing after stop


def test_protocol_is_the_inner_buses():
    a, b = open_pair("modeled")
    try:
        assert a.protocol == a.inner.protocol  # type: ignore[attr-defined]
    finally:
        a.shutdown()
        b.shutdown()


# ------------------------------------------------- the model's own figures


def wire_time(msg: can.Message) -> float:
    arb = Arbiter(BusParams(bitrate=500e3, data_bitrate=2e6), immediate=True)
    a, b = open_pair("modeled", arb)
    try:
        a.send(msg)
        rec = arb.records[-1]
        return rec.t_end - rec.t_start
    finally:
        a.shutdown()
        b.shutdown()


def test_wire_time_of_each_frame_kind():
    std = wire_time(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    ext = wire_time(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True))
    rtr = wire_time(
        can.Message(arbitration_id=0x100, dlc=8, is_remote_frame=True, is_extended_id=False)
    )
    fd = wire_time(
        can.Message(arbitration_id=0x100, data=bytes(64), is_fd=True, is_extended_id=False)
    )
    brs = wire_time(
        can.Message(
            arbitration_id=0x100,
            data=bytes(64),
            is_fd=True,
            bitrate_switch=True,
            is_extended_id=False,
        )
    )
    assert std == pytest.approx(p.frame_bits(8) / 500e3)
    assert ext == pytest.approx(p.frame_bits(8, extended=True) / 500e3)
    assert rtr == pytest.approx(p.frame_bits(0) / 500e3)  # a remote frame carries no data bits
    assert fd > 4 * std and brs < fd / 2


@pytest.mark.parametrize("kind", ["corrupt", "wrong_dlc"])
@pytest.mark.parametrize("fmt", ["extended", "remote", "fd"])
def test_payload_faults_keep_the_frame_format(kind, fmt):
    arb = Arbiter(BusParams(faults=(BusFault(kind=kind, probability=1.0),)), immediate=True)
    a, b = open_pair("modeled", arb)
    msg = can.Message(
        arbitration_id=0x1ABCDE if fmt == "extended" else 0x123,
        data=b"" if fmt == "remote" else bytes(range(8)),
        dlc=4 if fmt == "remote" else 8,
        is_extended_id=fmt == "extended",
        is_remote_frame=fmt == "remote",
        is_fd=fmt == "fd",
    )
    try:
        a.send(msg)
        got = b.recv(0.1)
    finally:
        a.shutdown()
        b.shutdown()
    assert got is not None
    assert (got.is_extended_id, got.is_remote_frame, got.is_fd) == (
        msg.is_extended_id, msg.is_remote_frame, msg.is_fd,
    )  # fmt: skip
    if fmt == "remote":
        assert got.dlc == 4  # nothing to corrupt or shorten
