"""The frames of a HIL run in the MCAP log (``/can/frames``) and as a candump log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can

from hil.busmodel import FrameRecord

FRAMES_TOPIC = "/can/frames"
FRAMES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "can.frames",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "bus time at the frame's end, s"},
        "id": {"type": "integer"},
        "data": {"type": "string", "description": "payload, hex"},
        "dlc": {"type": "integer"},
        "node": {"type": "integer", "description": "sender: 0 controller, 1-4 drives, 255 outside"},
        "fate": {"type": "string", "description": "ok, dropped, delayed, corrupted, ..."},
        "extended": {"type": "boolean"},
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
        self.log.write_block(block)
        self.flush_frames()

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
        "dlc": len(r.data),
        "node": r.node,
        "fate": r.fate,
        "extended": r.extended,
    }


def write_candump(records: list[FrameRecord], path: Path, channel: str = "can0") -> int:
    """Frames that reached the wire, as a candump -L log (python-can's writer)."""
    n = 0
    with can.Logger(str(path)) as writer:  # .log -> CanutilsLogWriter
        for r in records:
            if not r.on_wire:
                continue
            writer.on_message_received(
                can.Message(
                    timestamp=r.t_end,
                    arbitration_id=r.cob_id,
                    data=r.data,
                    is_extended_id=r.extended,
                    is_remote_frame=r.remote,
                    is_fd=r.fd,
                    dlc=len(r.data),
                    channel=channel,
                    check=False,
                )
            )
            n += 1
    return n
