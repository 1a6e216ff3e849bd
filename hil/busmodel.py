"""CAN bus model and fault injection around any python-can bus.

``ModeledBus`` is a ``can.BusABC`` that wraps a real bus (virtual, SocketCAN,
...). Its frames do not go out at once: they go to the segment's
``Arbiter``, which puts them on the wire one at a time in simulated bus
time: each frame occupies the bus for its length with worst-case bit
stuffing (classic 11/29-bit, remote, CAN FD with or without bit-rate
switch), and among the frames pending when the bus falls idle the lowest
identifier wins arbitration. Every sender has a bounded transmit queue
(``BusParams.tx_queue_frames``, a CAN controller's mailboxes plus the
driver's queue): a frame that finds it full is dropped and counted as an
overrun, so an overloaded bus keeps running at normal speed and says so.
The arbiter counts the busy time (bus load), timestamps deliveries, records
every frame, and applies the configured faults on the way.

Faults (``engine.hil_params.BusFault``), each for a time window and optionally one
node or one identifier: drop (probability, burst), delay (+ jitter),
payload corruption, wrong DLC, a node falling silent, bus-off of a node,
a babbling node flooding a high-priority identifier; and frames from a node
outside the protocol: foreign traffic, NMT commands, SDO writes, spoofed
drive frames.

Deliberate differences from a plain python-can bus (the interface tests in
tests/hil/test_busmodel_interface.py check the rest): received timestamps
are the simulated end of transmission on the wire, not the host clock, and
a frame reaches the other side only when the arbiter flushes (at once with
``Arbiter(immediate=True)``).
"""

from __future__ import annotations

import dataclasses
import heapq
import random
from dataclasses import dataclass, field
from heapq import heappop, heappush
from typing import Any

import can

from engine.hil_params import BusFault, HilParams
from hil import protocol as p

#: Node number of frames injected from outside the protocol's nodes.
OUTSIDE_NODE = 255
#: Node number of frames another node on a real bus sent (heard, not modelled).
OTHER_NODE = 254


def heard_record(msg: Any, t: float) -> FrameRecord:
    """The record of a frame another node put on a real bus, heard at bus time ``t``."""
    return FrameRecord(
        t, t, t, msg.arbitration_id, bytes(msg.data), OTHER_NODE, "heard",
        msg.is_extended_id, msg.is_remote_frame, msg.is_fd, msg.is_error_frame,
        msg.dlc if msg.is_remote_frame else -1,
    )  # fmt: skip


@dataclass(frozen=True)
class BusParams:
    bitrate: float = HilParams.bitrate
    faults: tuple[BusFault, ...] = field(default_factory=tuple)
    seed: int = 0
    tx_queue_frames: int = 32
    data_bitrate: float = HilParams.data_bitrate
    """CAN FD data phase rate (frames with the bit-rate switch)."""
    fd: bool = False
    """A CAN FD bus: the segment's frames on ``protocol.FD_IDS`` go out as
    FD frames with the bit-rate switch (``[hil] bus = "fd"``)."""

    def __post_init__(self) -> None:
        if not self.bitrate > 0 or not self.data_bitrate > 0:
            raise ValueError("bitrates must be positive")
        if self.tx_queue_frames < 1:
            raise ValueError("tx_queue_frames must be at least 1")


@dataclass(slots=True)
class FrameRecord:
    """One frame as it crossed (or failed to cross) the bus."""

    t_submit: float
    t_start: float
    t_end: float
    cob_id: int
    data: bytes
    node: int
    fate: str  # "ok", "dropped", "corrupted", "wrong_dlc", "delayed", "babble", "overrun", ...
    extended: bool = False
    remote: bool = False
    fd: bool = False
    error: bool = False
    dlc: int = -1
    """The frame's DLC field: a remote frame's requested length (it carries
    no data); -1: the length of ``data``."""

    @property
    def length_code(self) -> int:
        return len(self.data) if self.dlc < 0 else self.dlc

    @property
    def on_wire(self) -> bool:
        """Whether the frame was transmitted (a record of a lost frame is not)."""
        return fate_on_wire(self.fate)


def fate_on_wire(fate: str) -> bool:
    """Whether a frame of this fate was transmitted (FrameRecord.on_wire)."""
    return not fate.startswith(("dropped", "silent", "bus_off", "babble", "overrun"))


def node_of(cob_id: int, from_controller: bool) -> int:
    if from_controller:
        return 0
    return cob_id & 0x7F


def copy_message(
    msg: can.Message, cls: type[can.Message] | None = None, **changes: Any
) -> can.Message:
    """A new Message with every attribute of ``msg`` (python-can has no copy
    constructor that keeps them all), optionally changed."""
    fields: dict[str, Any] = {
        "timestamp": msg.timestamp,
        "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id,
        "is_remote_frame": msg.is_remote_frame,
        "is_error_frame": msg.is_error_frame,
        "channel": msg.channel,
        "dlc": msg.dlc,
        "data": bytes(msg.data),
        "is_fd": msg.is_fd,
        "is_rx": msg.is_rx,
        "bitrate_switch": msg.bitrate_switch,
        "error_state_indicator": msg.error_state_indicator,
    }
    fields.update(changes)
    if "data" in changes and "dlc" not in changes and not fields["is_remote_frame"]:
        fields["dlc"] = len(fields["data"])
    return (cls or can.Message)(check=False, **fields)


class _WireMessage(can.Message):
    """A delivered frame. python-can's virtual bus deep-copies every frame
    for every receiver, and the generic deep copy of a Message is its most
    expensive step in a lockstep run; this copy is exact and several times
    cheaper."""

    __slots__ = ()

    def __deepcopy__(self, memo: Any) -> can.Message:
        return copy_message(self)


def arbitration_key(msg: can.Message) -> tuple[int, int, int, int]:
    """Order in which frames win arbitration (lower first): the 11 base
    identifier bits, then a standard frame before an extended one with the
    same base (SRR/IDE recessive), then the 18 extension bits, then a data
    frame before a remote frame (RTR recessive)."""
    cid = msg.arbitration_id
    if msg.is_extended_id:
        return cid >> 18, 1, cid & 0x3FFFF, int(msg.is_remote_frame)
    return cid, 0, 0, int(msg.is_remote_frame)


def _key_int(cid: int, extended: bool, remote: bool) -> int:
    """:func:`arbitration_key` packed into one integer (same order)."""
    if extended:
        return (cid >> 18) << 20 | 1 << 19 | (cid & 0x3FFFF) << 1 | remote
    return cid << 20 | remote


_CLASSIC_BITS = tuple(p.frame_bits(n) for n in range(9))


class WireFrame:
    """A frame waiting for or crossing the wire: the attributes of a
    ``can.Message`` that the receivers read (so it is handed to them as one),
    plus the arbiter's own. Frames of the segment's nodes are built as these
    directly, without a ``can.Message``; ``msg`` keeps the Message of a frame
    submitted as one (the arbiter's copy)."""

    __slots__ = (
        "arbitration_id", "data", "dlc", "is_extended_id", "is_remote_frame", "is_fd",
        "is_error_frame", "bitrate_switch", "timestamp", "ready", "key", "seq", "node",
        "fate", "target", "dur", "msg",
    )  # fmt: skip

    def __init__(self, cob_id: int, data: bytes, node: int, target: Any, ready: float) -> None:
        self.arbitration_id = cob_id
        self.data = data
        self.dlc = len(data)
        self.is_extended_id = self.is_remote_frame = self.is_fd = False
        self.is_error_frame = self.bitrate_switch = False
        self.timestamp = ready
        self.ready = ready
        self.key = cob_id << 20
        self.seq = 0
        self.node = node
        self.fate = "ok"
        self.target = target
        self.dur = 0.0
        self.msg: can.Message | None = None

    @classmethod
    def of_message(cls, msg: can.Message, node: int, target: Any, ready: float) -> WireFrame:
        f = cls(msg.arbitration_id, bytes(msg.data), node, target, ready)
        f.dlc = msg.dlc
        f.is_extended_id, f.is_remote_frame = msg.is_extended_id, msg.is_remote_frame
        f.is_fd, f.is_error_frame = msg.is_fd, msg.is_error_frame
        f.bitrate_switch = msg.bitrate_switch
        f.key = _key_int(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame)
        f.msg = msg
        return f

    def message(self) -> can.Message:
        """The frame as a python-can Message (stamped with its time)."""
        if self.msg is not None:
            self.msg.timestamp = self.timestamp
            return self.msg
        return _WireMessage(
            timestamp=self.timestamp, arbitration_id=self.arbitration_id, data=self.data,
            is_extended_id=False, is_fd=self.is_fd, bitrate_switch=self.bitrate_switch,
            check=False,
        )  # fmt: skip


class Arbiter:
    """Shared wire of one simulated bus segment (single process).

    Frames wait in two heaps: those ready by the time the bus falls idle,
    ordered by arbitration priority, and those submitted for a later time,
    ordered by that time (then priority). :meth:`step` puts the next frame
    on the wire; :meth:`flush` steps and delivers through the senders'
    buses (a :class:`ModeledBus`), and a lockstep segment steps and hands
    each frame to its receivers itself.
    """

    def __init__(self, params: BusParams | None = None, immediate: bool = False) -> None:
        self.params = params or BusParams()
        self.immediate = immediate
        self.rng = random.Random(self.params.seed)
        self.bus_free_s = 0.0
        self.busy_s = 0.0
        self.t0: float | None = None
        self._ready: list[tuple[int, int, WireFrame]] = []
        self._future: list[tuple[float, int, int, WireFrame]] = []
        self._queued: dict[int, int] = {}
        self._seq = 0
        self.records: list[FrameRecord] = []
        self._burst_left: dict[int, int] = {}
        self.passthrough = True
        self.counts: dict[str, int] = {}
        self.outside: Any = None
        """Bus through which frames of the outside node go out (both sides hear them)."""
        self._next_inject: dict[int, float] = {}
        self._fired: set[int] = set()
        self._last_payload: dict[int, bytes] = {}
        self._track_payload = any(f.kind == "spoof" and f.period_s > 0 for f in self.params.faults)
        self._faulty = bool(self.params.faults)
        self._tx_queue = self.params.tx_queue_frames
        rate = self.params.bitrate
        self._classic_s = tuple(b / rate for b in _CLASSIC_BITS)
        self._fd = self.params.fd
        self._fd_s = {n: p.fd_frame_time_s(n, False, rate, self.params.data_bitrate, True)
                      for n in range(65)}  # fmt: skip

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _record_lost(self, now: float, msg: Any, node: int, fate: str) -> None:
        self.records.append(self._make_record(now, now, now, msg, node, fate))
        self._count(fate)

    @staticmethod
    def _make_record(
        t_submit: float, start: float, end: float, msg: Any, node: int, fate: str
    ) -> FrameRecord:
        return FrameRecord(
            t_submit, start, end, msg.arbitration_id, bytes(msg.data), node, fate,
            msg.is_extended_id, msg.is_remote_frame, msg.is_fd, msg.is_error_frame,
            msg.dlc if msg.is_remote_frame else -1,
        )  # fmt: skip

    @property
    def pending(self) -> int:
        return len(self._ready) + len(self._future)

    def submit_frame(self, target: Any, cob_id: int, data: bytes, now: float, node: int) -> None:
        """Queue a classic 11-bit data frame of node ``node`` without a
        ``can.Message`` (the segment's own frames); the same as :meth:`submit`."""
        fd = self._fd and cob_id in p.FD_IDS
        if self._faulty or self.passthrough:
            msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                              is_fd=fd, bitrate_switch=fd, check=False)  # fmt: skip
            self.submit(target, msg, now, node)
            return
        f = WireFrame(cob_id, data, node, target, now)
        if fd:
            f.is_fd = f.bitrate_switch = True
        queued = self._queued.get(node, 0)
        if queued >= self._tx_queue:
            self._record_lost(now, f, node, "overrun")
            return
        self._queued[node] = queued + 1
        n = f.dlc
        if fd:
            f.dur = self._fd_s[n]
        elif n <= 8:
            f.dur = self._classic_s[n]
        self._seq = seq = self._seq + 1
        f.seq = seq
        if now <= self.bus_free_s:
            heappush(self._ready, (f.key, seq, f))
        else:
            heappush(self._future, (now, f.key, seq, f))
        if self.immediate:
            self.flush()

    def submit(self, target: Any, msg: can.Message, now: float, node: int | None = None) -> None:
        """Queue a frame of ``target``'s node (``target`` None: the outside node)."""
        if node is None:
            node = node_of(msg.arbitration_id, target.is_controller)
        msg = copy_message(msg)
        if self.passthrough:
            self._send_out(target, msg)
            return
        ready = now
        fate = "ok"
        for f in self.params.faults:
            if not f.applies(now, node, msg.arbitration_id):
                continue
            if f.kind in ("silent", "bus_off"):
                self._record_lost(now, msg, node, f.kind)
                return
            if f.kind == "drop":
                left = self._burst_left.get(id(f), 0)
                if left > 0 or self.rng.random() < f.probability:
                    self._burst_left[id(f)] = (left if left > 0 else f.burst) - 1
                    self._record_lost(now, msg, node, "dropped")
                    return
            elif f.kind == "delay":
                ready += f.delay_s + f.jitter_s * self.rng.random()
                fate = "delayed"
            elif f.kind == "corrupt" and _has_data(msg) and self.rng.random() < f.probability:
                data = bytearray(msg.data)
                k = self.rng.randrange(len(data))
                data[k] ^= 1 << self.rng.randrange(8)
                msg = copy_message(msg, data=bytes(data))
                fate = "corrupted"
                self._count(fate)
            elif f.kind == "wrong_dlc" and _has_data(msg) and self.rng.random() < f.probability:
                msg = copy_message(msg, data=bytes(msg.data[:-1]))
                fate = "wrong_dlc"
                self._count(fate)
            elif f.kind == "spoof" and f.period_s == 0 and node != OUTSIDE_NODE:
                msg = copy_message(msg, data=forge(msg.arbitration_id, bytes(msg.data), f))
                fate = "spoofed"
                self._count(fate)
        if self._queued.get(node, 0) >= self.params.tx_queue_frames:
            self._record_lost(now, msg, node, "overrun")
            return
        wf = WireFrame.of_message(msg, node, target, ready)
        wf.fate = fate
        wf.dur = p.message_time_s(msg, self.params.bitrate, self.params.data_bitrate)
        self._enqueue(wf)

    def _enqueue(self, f: WireFrame) -> None:
        self._queued[f.node] = self._queued.get(f.node, 0) + 1
        self._seq += 1
        f.seq = self._seq
        if f.ready <= self.bus_free_s:
            heapq.heappush(self._ready, (f.key, f.seq, f))
        else:
            heapq.heappush(self._future, (f.ready, f.key, f.seq, f))
        if self.immediate:
            self.flush()

    def _send_out(self, target: Any, msg: can.Message) -> None:
        bus = self.outside if target is None else target.inner
        bus.send(msg)

    # -- traffic of faults and attackers ----------------------------------
    def inject(self, now: float, until: float) -> None:
        """Frames of babbling nodes and of the outside node due in [now, until)."""
        for f in self.params.faults:
            if f.kind == "babble":
                self._babble(f, now, until)
            elif f.kind in ("foreign", "spoof") and f.period_s > 0:
                self._periodic(f, now, until)
            elif f.kind in ("nmt", "sdo_write") and id(f) not in self._fired:
                if now <= f.start_s + 1e-12 < until or f.start_s < now:
                    self._fired.add(id(f))
                    self.submit(None, one_shot_frame(f), max(now, f.start_s), OUTSIDE_NODE)

    def _periodic(self, f: BusFault, now: float, until: float) -> None:
        t = self._next_inject.get(id(f), f.start_s)
        n = 0
        while t < until and t < f.end_s:
            if t >= now - 1e-12:
                msg = self._foreign_frame(f, n) if f.kind == "foreign" else self._spoof_frame(f)
                if msg is not None:
                    self.submit(None, msg, t, OUTSIDE_NODE)
            n += 1
            t = f.start_s + (round((t - f.start_s) / f.period_s) + 1) * f.period_s
        self._next_inject[id(f)] = t

    def _foreign_frame(self, f: BusFault, n: int) -> can.Message:
        last = f.cob_id_last if f.cob_id_last >= 0 else f.cob_id
        return foreign_frame(f, self._seq % (last - f.cob_id + 1))

    def _spoof_frame(self, f: BusFault) -> can.Message | None:
        real = self._last_payload.get(f.cob_id)
        setpoint = heard_setpoint(self._last_payload, f.cob_id & 0x7F, self._fd)
        return second_producer_frame(f, real, setpoint, self._fd)

    def _babble(self, f: BusFault, now: float, until: float) -> None:
        if not f.applies(now, f.node if f.node >= 0 else 0, f.babble_id):
            return
        dt = p.frame_bits(8) / self.params.bitrate
        t = max(self.bus_free_s, now)
        n = 0
        while t < until:
            t += dt
            n += 1
        self.busy_s += t - max(self.bus_free_s, now)
        self.bus_free_s = t
        self.counts["babble"] = self.counts.get("babble", 0) + n
        self.records.append(FrameRecord(now, now, t, f.babble_id, bytes(8), f.node, f"babble x{n}"))

    # -- the wire -----------------------------------------------------------
    def step(self, until: float | None = None) -> WireFrame | None:
        """Put the next frame on the wire: among the frames ready when the bus
        falls idle the one that wins arbitration, else the first to become
        ready. Returns it (stamped with the end of its transmission, and
        recorded), or None when nothing is pending or it would end after
        ``until``; it stays pending then."""
        free = self.bus_free_s
        ready, future = self._ready, self._future
        while future and future[0][0] <= free:
            e = heappop(future)[3]
            heappush(ready, (e.key, e.seq, e))
        if ready:
            f = ready[0][2]
            start = free
        elif future:
            f = future[0][3]
            start = f.ready
        else:
            return None
        end = start + f.dur
        if until is not None and end > until + 1e-12:
            return None
        if ready:
            heappop(ready)
        else:
            heappop(future)
        self._queued[f.node] -= 1
        self.bus_free_s = end
        self.busy_s += end - start
        if self.t0 is None:
            self.t0 = start
        f.timestamp = end
        if self._track_payload and f.node != OUTSIDE_NODE:
            self._last_payload[f.arbitration_id] = f.data
        remote = f.is_remote_frame
        self.records.append(
            FrameRecord(
                f.ready, start, end, f.arbitration_id, f.data, f.node, f.fate,
                f.is_extended_id, remote, f.is_fd, f.is_error_frame, f.dlc if remote else -1,
            )
        )  # fmt: skip
        return f

    def flush(self, until: float | None = None, stop_after: Any = None) -> list[FrameRecord]:
        """Put pending frames on the wire in arbitration order and send each
        out through its sender's bus; deliver those whose transmission ends
        by ``until`` (all if None). With ``stop_after`` (a predicate on a
        record) return right after delivering a frame it accepts, so that the
        frames sent in reaction can compete."""
        delivered: list[FrameRecord] = []
        while not (delivered and stop_after and stop_after(delivered[-1])):
            f = self.step(until)
            if f is None:
                break
            # The message is the arbiter's own copy (taken in submit): stamp
            # it and send it, no second copy.
            wire = f.message()
            wire.__class__ = _WireMessage
            self._send_out(f.target, wire)
            delivered.append(self.records[-1])
        return delivered

    def rebase(self, t: float) -> None:
        """Move the bus clock so that ``t`` becomes 0 (start-up before the run
        keeps its records, at negative times)."""
        for r in self.records:
            r.t_submit -= t
            r.t_start -= t
            r.t_end -= t
        pending = [e[2] for e in self._ready] + [e[3] for e in self._future]
        for f in pending:
            f.ready -= t
        self.bus_free_s = max(0.0, self.bus_free_s - t)
        self._ready = [(f.key, f.seq, f) for f in pending if f.ready <= self.bus_free_s]
        self._future = [(f.ready, f.key, f.seq, f) for f in pending if f.ready > self.bus_free_s]
        heapq.heapify(self._ready)
        heapq.heapify(self._future)
        self.busy_s = 0.0
        self.t0 = None

    def load(self, now: float) -> float:
        if self.t0 is None or now <= self.t0:
            return 0.0
        return self.busy_s / (now - self.t0)


def _has_data(msg: can.Message) -> bool:
    return bool(msg.data) and not msg.is_remote_frame and not msg.is_error_frame


def one_shot_frame(f: BusFault) -> can.Message:
    """The frame of an ``nmt`` or ``sdo_write`` fault (an expedited download)."""
    if f.kind == "nmt":
        return can.Message(
            arbitration_id=p.NMT_ID, data=bytes([f.command, f.target]), is_extended_id=False
        )
    ccs = 0x23 | ((4 - f.size) << 2)  # expedited download with size
    value = int(f.value or 0).to_bytes(4, "little")
    data = bytes([ccs]) + f.index.to_bytes(2, "little") + bytes([f.subindex]) + value
    return can.Message(arbitration_id=p.SDO_RX_BASE + f.target, data=data, is_extended_id=False)


def foreign_frame(f: BusFault, k: int) -> can.Message:
    """A ``foreign`` fault's frame on identifier ``cob_id + k`` of its range."""
    data = bytes.fromhex(f.payload)
    fmt = f.frame_format
    return can.Message(
        arbitration_id=f.cob_id + k,
        data=b"" if fmt in ("remote", "error") else data,
        dlc=len(data),
        is_extended_id=fmt == "extended",
        is_remote_frame=fmt == "remote",
        is_error_frame=fmt == "error",
        is_fd=fmt == "fd",
        check=False,
    )


def second_producer_frame(
    f: BusFault, real: bytes | None, setpoint: float | None, fd_bus: bool
) -> can.Message | None:
    """A ``spoof`` fault's forged copy (``period_s`` > 0) of ``real``, the
    last real payload of its identifier on the bus; with ``spoof_copy =
    "setpoint"`` its spool is ``setpoint``, the master's last setpoint to
    that drive on the bus. None without them (nothing heard yet)."""
    if real is None:
        return None
    if f.spoof_copy == "setpoint":
        if setpoint is None:
            return None
        copy = dataclasses.replace(f, spoof_field="spool", value=setpoint, offset=0.0)
        real = forge(f.cob_id, real, copy)
    fd = fd_bus and f.cob_id in p.FD_IDS
    return can.Message(
        arbitration_id=f.cob_id, data=forge(f.cob_id, real, f), is_extended_id=False,
        is_fd=fd, bitrate_switch=fd,
    )  # fmt: skip


def heard_setpoint(last_payload: Any, node: int, fd_bus: bool) -> float | None:
    """The master's last setpoint to drive ``node`` in ``last_payload`` (the
    last payload on the bus by identifier: classic RPDO1, or its slot of the
    FD setpoint frame on an FD bus), None before the first."""
    if fd_bus:
        data = last_payload.get(p.SETPOINTS_FD_ID)
        if data is None or len(data) != p.SETPOINTS_FD.size:
            return None
        return p.unpack_setpoint_fd(data, node)[1]
    data = last_payload.get(p.RPDO1_BASE + node)
    if data is None or len(data) != p.RPDO1.size:
        return None
    return p.unpack_rpdo1(data)[1]


def forge(cob_id: int, data: bytes, f: BusFault) -> bytes:
    """``data`` of a drive frame with ``f.spoof_field`` set to ``f.value``
    or moved by ``f.offset``."""
    base = cob_id & 0x780

    def new(old: float) -> float:
        return f.value if f.value is not None else old + f.offset

    if base == p.TPDO1_BASE and len(data) == p.TPDO1.size:
        t1 = p.unpack_tpdo1(data)
        vals = {"status_word": t1.status_word, "position_m": t1.position_m, "spool": t1.spool}
        vals[f.spoof_field] = new(vals[f.spoof_field])
        return p.pack_tpdo1(int(vals["status_word"]), vals["position_m"], vals["spool"])
    if base == p.TPDO_FD_BASE and len(data) == p.TPDO_FD.size:
        return _forge_fd(cob_id, data, f, new)
    if base == p.TPDO2_BASE and len(data) == p.TPDO2.size:
        t2 = p.unpack_tpdo2(data)
        vals = {"p_a_pa": t2.p_a_pa, "p_b_pa": t2.p_b_pa}
        vals[f.spoof_field] = new(vals[f.spoof_field])
        return p.pack_tpdo2(vals["p_a_pa"], vals["p_b_pa"])
    if base == p.EMCY_BASE and len(data) == 8:
        code = int(new(int.from_bytes(data[0:2], "little"))) & 0xFFFF
        return code.to_bytes(2, "little") + data[2:]
    if base == p.HEARTBEAT_BASE and len(data) == 1:
        return bytes([int(new(data[0])) & 0x7F])
    return data


def _forge_fd(cob_id: int, data: bytes, f: BusFault, new: Any) -> bytes:
    """An FD TPDO with one reading forged by a node that does not know the
    E2E profile: the field changes, counter and CRC stay as copied."""
    fd = p.unpack_tpdo_fd(cob_id, data)
    t1, t2 = fd.tpdo1, fd.tpdo2
    vals = {"status_word": t1.status_word, "position_m": t1.position_m, "spool": t1.spool,
            "p_a_pa": t2.p_a_pa, "p_b_pa": t2.p_b_pa}  # fmt: skip
    vals[f.spoof_field] = new(vals[f.spoof_field])
    forged = p.pack_tpdo_fd(cob_id, int(vals["status_word"]), vals["position_m"], vals["spool"],
                            vals["p_a_pa"], vals["p_b_pa"], fd.counter)  # fmt: skip
    return forged[:-2] + data[-2:]


class ModeledBus(can.BusABC):
    """A python-can bus whose transmissions go through a segment's Arbiter."""

    def __init__(
        self,
        inner: can.BusABC,
        arbiter: Arbiter,
        is_controller: bool,
        clock: Any = None,
        **kwargs: Any,
    ) -> None:
        self.inner = inner
        self.arbiter = arbiter
        self.is_controller = is_controller
        self.clock = clock or (lambda: 0.0)
        self.channel_info = f"modeled({inner.channel_info})"
        super().__init__(channel=getattr(inner, "channel", None) or "", **kwargs)

    @property
    def protocol(self) -> can.CanProtocol:
        return self.inner.protocol

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("the bus has been shut down")
        self.arbiter.submit(self, msg, self.clock())

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError("the bus has been shut down")
        return self.inner.recv(timeout), False

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self.inner.shutdown()
