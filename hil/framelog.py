"""The frames of a HIL run in the MCAP log (``/can/frames``) and as a candump log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.busmodel import FrameRecord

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


class FrameLog:
    """Wraps a run log: after each block, the frames recorded since go to /can/frames."""

    def __init__(self, log: Any, records: list[FrameRecord]) -> None:
        self.log = log
        self.records = records
        self.sent = 0
        log.add_channel(FRAMES_TOPIC, FRAMES_SCHEMA)

    def write_block(self, block: Any) -> None:
        """The block's rows with the frames recorded since, in time order."""
        recs = sorted(self.records[self.sent :], key=lambda r: r.t_end)
        self.sent += len(recs)
        self.log.write_block(block, [(FRAMES_TOPIC, r.t_end, frame_message(r)) for r in recs])

    def flush_frames(self) -> None:
        recs = self.records[self.sent :]
        self.sent += len(recs)
        if recs:
            self.log.write_messages([(FRAMES_TOPIC, r.t_end, frame_message(r)) for r in recs])


def frame_message(r: FrameRecord) -> dict[str, Any]:
    return {
        "t": r.t_end,
        "id": r.cob_id,
        "data": r.data.hex(),
        "dlc": r.length_code,
        "node": r.node,
        "fate": r.fate,
        "extended": r.extended,
        "remote": r.remote,
        "fd": r.fd,
        "error": r.error,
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
    (epoch timestamps: ``epoch_s`` plus each frame's bus time)."""
    wire = sorted((r for r in records if r.on_wire), key=lambda r: r.t_end)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as fh:
        fh.writelines(candump_line(r, epoch_s, channel) for r in wire)
    tmp.replace(path)
    return len(wire)
