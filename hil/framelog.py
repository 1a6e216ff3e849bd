"""The frames of a HIL run in the MCAP log (``/can/frames``) and as a candump log."""

from __future__ import annotations

import operator
from pathlib import Path
from typing import Any, NamedTuple

from engine.outputs import write_atomic
from hil.busmodel import FrameRecord, fate_on_wire

FRAMES_TOPIC = "/can/frames"
CAN_ERR_FLAG = 0x20000000  # linux/can.h: an error frame's identifier flag
CAN_ERR_MASK = 0x1FFFFFFF
CAN_ERR_DLC = 8  # linux/can/error.h: error frames carry 8 data bytes
FRAMES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "can.frames",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "bus time at the frame's end, s"},
        "id": {"type": "integer"},
        "data": {"type": "string", "description": "payload, hex"},
        "dlc": {"type": "integer"},
        "node": {
            "type": "integer",
            "description": "sender: 0 controller, 1-4 drives, 255 the modelled outside node, "
            "254 another node on a real bus (heard)",
        },
        "fate": {"type": "string", "description": "ok, dropped, delayed, corrupted, heard, ..."},
        "extended": {"type": "boolean", "description": "29-bit identifier"},
        "remote": {"type": "boolean", "description": "remote frame: no data, dlc requested"},
        "fd": {"type": "boolean", "description": "CAN FD frame"},
        "error": {"type": "boolean", "description": "error frame"},
    },
    "required": ["t", "id", "data", "dlc", "node", "fate"],
}


BUS_TOPIC = "/can/bus"
FUNCTIONS = ("nmt", "sync", "emcy", "tpdo", "rpdo", "sdo", "heartbeat", "other")
"""CANopen function of a frame by its COB-ID (CiA 301 pre-defined connection set)."""
FATES = ("ok", "dropped", "corrupted", "delayed", "other")
BUS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "can.bus",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "end of the interval, s"},
        "interval_s": {"type": "number", "description": "length of the interval, s"},
        "load_pct": {"type": "number", "description": "bus time of the frames on the wire, %"},
        "frames": {"type": "integer", "description": "frames recorded in the interval"},
        **{f"{k}_frames": {"type": "integer", "description": f"{k} frames (by COB-ID)"}
           for k in FUNCTIONS},
        **{f"{k}_fate": {"type": "integer", "description": f"frames whose fate was {k}"}
           for k in FATES},
    },
    "required": ["t", "interval_s", "load_pct", "frames"],
}  # fmt: skip


def function_of(cob_id: int) -> str:
    """The CANopen function (FUNCTIONS) of an 11-bit COB-ID."""
    code, node = cob_id >> 7, cob_id & 0x7F
    if cob_id == 0:
        return "nmt"
    if code == 1:
        return "sync" if node == 0 else "emcy"
    if code in (3, 5, 7, 9):
        return "tpdo"
    if code in (4, 6, 8, 10):
        return "rpdo"
    if code in (11, 12):
        return "sdo"
    return "heartbeat" if code == 14 else "other"


FRAME_FIELDS = operator.attrgetter(
    "t_start", "t_end", "cob_id", "data", "dlc", "node", "fate", "extended", "remote", "fd",
    "error",
)  # fmt: skip
"""A FrameRecord as the tuple a :class:`FrameBatch` carries (one C call a record)."""
_T_START, _T_END_AT, _ID, _DATA, _DLC, _NODE, _FATE, _EXT, _RTR, _FD, _ERR = range(11)


def bus_message(recs: list[FrameRecord], t0: float, t1: float) -> dict[str, Any]:
    """The bus in [t0, t1): its load (bus time of the frames on the wire
    over the interval) and the frames by CANopen function and by fate."""
    return bus_message_of_rows(list(map(FRAME_FIELDS, recs)), t0, t1)


def bus_message_of_rows(rows: list[tuple[Any, ...]], t0: float, t1: float) -> dict[str, Any]:
    """:func:`bus_message` of records as :data:`FRAME_FIELDS` tuples."""
    span = max(t1 - t0, 1e-12)
    on_wire = _ON_WIRE
    busy = 0.0
    for r in rows:
        fate = r[_FATE]
        wire = on_wire.get(fate)
        if wire is None:
            wire = on_wire[fate] = fate_on_wire(fate)
        if wire:
            busy += r[_T_END_AT] - r[_T_START]
    msg: dict[str, Any] = {"t": t1, "interval_s": span, "load_pct": 100.0 * busy / span,
                           "frames": len(rows)}  # fmt: skip
    msg.update({f"{k}_frames": 0 for k in FUNCTIONS})
    msg.update({f"{k}_fate": 0 for k in FATES})
    for r in rows:
        cob_id = r[_ID]
        key = "other_frames" if r[_EXT] else _FUNCTION_KEY.get(cob_id)
        if key is None:
            key = _FUNCTION_KEY[cob_id] = f"{function_of(cob_id)}_frames"
        msg[key] += 1
        msg[_FATE_KEY.get(r[_FATE], "other_fate")] += 1
    return msg


_FUNCTION_KEY: dict[int, str] = {}
"""COB-ID -> its bus_message key (filled as identifiers come)."""
_FATE_KEY = {k: f"{k}_fate" for k in FATES}
_ON_WIRE: dict[str, bool] = {}
"""Fate -> FrameRecord.on_wire (filled as fates come)."""


class FrameBatch(NamedTuple):
    """A block's frames for the log, as the run hands them to it: records as
    :data:`FRAME_FIELDS` tuples, the block's interval and the block's other
    messages. The log builds the messages (:meth:`messages`) where it writes
    them: in the writer process of engine.log_process, so that the run's
    process only takes the tuples and pickles them (measured, 27 000
    records: 20 ms against 60 ms for the messages as dictionaries, and the
    sort and the bus message move too)."""

    rows: list[tuple[Any, ...]]
    span: tuple[float, float] | None
    """[t0, t1) of the block's rows (its /can/bus message); None: no rows."""
    extra: list[tuple[str, float, dict[str, Any]]]
    in_time_order: bool = True
    """Sort the frames and messages by time (a block's); False: the records'
    order (the frames left at the end of a run, FrameLog.flush_frames)."""

    def messages(self) -> list[tuple[str, float, dict[str, Any]]]:
        """The frames (/can/frames) in time order with the extra messages and
        the bus over the block (/can/bus), all in time order (stable)."""
        if not self.in_time_order:
            return [(FRAMES_TOPIC, r[_T_END_AT], frame_message_of_row(r)) for r in self.rows]
        rows = sorted(self.rows, key=_ROW_T_END)
        msgs = [(FRAMES_TOPIC, r[_T_END_AT], frame_message_of_row(r)) for r in rows]
        msgs += self.extra
        if self.span is not None:
            t0, t1 = self.span
            inside = [r for r in rows if t0 <= r[_T_END_AT] < t1]
            msgs.append((BUS_TOPIC, t1, bus_message_of_rows(inside, t0, t1)))
        msgs.sort(key=_TIME)  # stable: the file stays in time order
        return msgs


class FrameLog:
    """Wraps a run log: after each block, the frames recorded since go to
    /can/frames, and the bus over the block to /can/bus (as a
    :class:`FrameBatch`, which every run log expands: engine.mcap_log.message_list)."""

    def __init__(self, log: Any, records: list[FrameRecord]) -> None:
        self.log = log
        self.records = records
        self.sent = 0
        log.add_channel(FRAMES_TOPIC, FRAMES_SCHEMA)
        log.add_channel(BUS_TOPIC, BUS_SCHEMA)

    def add_channel(self, topic: str, schema: dict[str, Any]) -> Any:
        return self.log.add_channel(topic, schema)

    def write_block(self, block: Any, extra: list[tuple[str, float, Any]] | None = None) -> None:
        """The block's rows with the frames recorded since (and ``extra``
        messages), in time order."""
        rows = list(map(FRAME_FIELDS, self.records[self.sent :]))
        self.sent += len(rows)
        span = None
        if len(block.t):
            period = float(block.t[1] - block.t[0]) if len(block.t) > 1 else 0.0
            span = float(block.t[0]), float(block.t[-1]) + period
        self.log.write_block(block, FrameBatch(rows, span, list(extra or [])))

    def flush_frames(self) -> None:
        rows = list(map(FRAME_FIELDS, self.records[self.sent :]))
        self.sent += len(rows)
        if rows:
            self.log.write_messages(FrameBatch(rows, None, [], in_time_order=False))


_ROW_T_END = operator.itemgetter(_T_END_AT)
_TIME = operator.itemgetter(1)


def frame_message(r: FrameRecord) -> dict[str, Any]:
    return frame_message_of_row(FRAME_FIELDS(r))


def frame_message_of_row(r: tuple[Any, ...]) -> dict[str, Any]:
    """:func:`frame_message` of a record as a :data:`FRAME_FIELDS` tuple."""
    data, dlc = r[_DATA], r[_DLC]
    return {
        "t": r[_T_END_AT],
        "id": r[_ID],
        "data": data.hex(),
        "dlc": len(data) if dlc < 0 else dlc,  # FrameRecord.length_code
        "node": r[_NODE],
        "fate": r[_FATE],
        "extended": r[_EXT],
        "remote": r[_RTR],
        "fd": r[_FD],
        "error": r[_ERR],
    }


def candump_line(r: FrameRecord, epoch_s: float, channel: str) -> str:
    """One frame as ``candump -L`` prints it (can-utils lib.c, sprint_canframe):
    ``(seconds.micros) iface ID#DATA``; 3 hex digits for 11-bit, 8 for 29-bit
    identifiers; ``ID#R`` plus the DLC digit when non-zero for remote frames;
    ``ID##F`` plus data for CAN FD, F the flags nibble; error frames with
    CAN_ERR_FLAG in an 8-digit identifier and their 8 data bytes (CAN_ERR_DLC)."""
    t = epoch_s + r.t_end
    sec = int(t // 1)
    usec = int(round((t - sec) * 1e6))
    if usec == 1_000_000:
        sec, usec = sec + 1, 0
    ident = f"{r.cob_id:08X}" if r.extended else f"{r.cob_id:03X}"
    if r.error:
        ident = f"{CAN_ERR_FLAG | (r.cob_id & CAN_ERR_MASK):08X}"
        body = r.data[:CAN_ERR_DLC].ljust(CAN_ERR_DLC, b"\0").hex().upper()
    elif r.remote:
        body = "R" + (f"{r.length_code:X}" if 0 < r.length_code <= 8 else "")
    elif r.fd:
        body = "#0" + r.data.hex().upper()
    else:
        body = r.data.hex().upper()
    return f"({sec:010d}.{usec:06d}) {channel} {ident}#{body}\n"


def write_candump(
    records: list[FrameRecord], path: Path, channel: str = "can0", epoch_s: float = 0.0
) -> int:
    """Frames that reached the wire, in time order, as a ``candump -L`` log
    (epoch timestamps: ``epoch_s`` plus each frame's bus time). Written under a
    temporary name and renamed (engine.outputs.write_atomic: a full disk leaves no
    half-written log under either name; a WriteError names ``path``)."""
    wire = sorted((r for r in records if r.on_wire), key=lambda r: r.t_end)

    def write(tmp: Path) -> None:
        with tmp.open("w") as fh:
            fh.writelines(candump_line(r, epoch_s, channel) for r in wire)

    write_atomic(path, write)
    return len(wire)
