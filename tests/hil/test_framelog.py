"""The frame log hands a block's frames to the log as a FrameBatch of tuples
(built into messages where the log writes them): the messages are those the
frame log built from its records before, and the MCAP the writer process
writes holds them byte for byte."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import orjson
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from engine.hil_params import HilParams
from engine.log_process import BackgroundRunLog
from engine.mcap_log import message_list
from hil.busmodel import FrameRecord
from hil.framelog import BUS_TOPIC, FRAMES_TOPIC, FrameLog, function_of
from hil.run import run_lockstep

# -- the frame log's messages as it built them from records before FrameBatch --


def reference_frame_message(r: FrameRecord) -> dict[str, Any]:
    return {
        "t": r.t_end, "id": r.cob_id, "data": r.data.hex(),
        "dlc": len(r.data) if r.dlc < 0 else r.dlc, "node": r.node, "fate": r.fate,
        "extended": r.extended, "remote": r.remote, "fd": r.fd, "error": r.error,
    }  # fmt: skip


def reference_bus_message(recs: list[FrameRecord], t0: float, t1: float) -> dict[str, Any]:
    functions = ("nmt", "sync", "emcy", "tpdo", "rpdo", "sdo", "heartbeat", "other")
    fates = ("ok", "dropped", "corrupted", "delayed", "other")
    span = max(t1 - t0, 1e-12)
    busy = sum(r.t_end - r.t_start for r in recs if r.on_wire)
    msg: dict[str, Any] = {"t": t1, "interval_s": span, "load_pct": 100.0 * busy / span,
                           "frames": len(recs)}  # fmt: skip
    msg.update({f"{k}_frames": 0 for k in functions})
    msg.update({f"{k}_fate": 0 for k in fates})
    for r in recs:
        msg["other_frames" if r.extended else f"{function_of(r.cob_id)}_frames"] += 1
        msg[f"{r.fate}_fate" if r.fate in fates else "other_fate"] += 1
    return msg


def reference_block(recs: list[FrameRecord], t: np.ndarray, extra: list[Any]) -> list[Any]:
    recs = sorted(recs, key=lambda r: r.t_end)
    msgs = [(FRAMES_TOPIC, r.t_end, reference_frame_message(r)) for r in recs] + list(extra)
    if len(t):
        period = float(t[1] - t[0]) if len(t) > 1 else 0.0
        t0, t1 = float(t[0]), float(t[-1]) + period
        inside = [r for r in recs if t0 <= r.t_end < t1]
        msgs.append((BUS_TOPIC, t1, reference_bus_message(inside, t0, t1)))
    msgs.sort(key=lambda m: m[1])
    return msgs


def encoded(msgs: list[Any]) -> list[tuple[str, float, bytes]]:
    return [(topic, t, orjson.dumps(m, option=orjson.OPT_SERIALIZE_NUMPY)) for topic, t, m in msgs]


class Capture:
    """A run log that keeps what it is given."""

    def __init__(self) -> None:
        self.blocks: list[tuple[Any, Any]] = []
        self.messages: list[Any] = []

    def add_channel(self, topic: str, schema: dict[str, Any]) -> None:
        pass

    def write_block(self, block: Any, extra: Any = None) -> None:
        self.blocks.append((block, extra))

    def write_messages(self, msgs: Any) -> None:
        self.messages.append(msgs)


FATES = st.sampled_from(["ok", "dropped", "delayed", "corrupted", "wrong_dlc", "overrun",
                         "silent", "bus_off", "babble x3", "heard", "spoofed"])  # fmt: skip
TIMES = st.floats(-0.01, 0.03, allow_nan=False)


@st.composite
def records(draw: Any) -> FrameRecord:
    t_start = draw(TIMES)
    extended = draw(st.booleans())
    return FrameRecord(
        draw(TIMES), t_start, t_start + draw(st.floats(0.0, 2e-4)),
        draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF)),
        draw(st.binary(max_size=64)), draw(st.integers(0, 255)), draw(FATES), extended,
        draw(st.booleans()), draw(st.booleans()), draw(st.booleans()), draw(st.integers(-1, 15)),
    )  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(
    recs=st.lists(records(), max_size=40),
    cycles=st.integers(0, 12),
    extra_t=st.lists(TIMES, max_size=4),
)
def test_a_block_s_messages_are_those_built_from_the_records(recs, cycles, extra_t):
    block_t = 0.002 * np.arange(cycles)
    extra = [("/events", t, {"t": t, "what": f"e{i}"}) for i, t in enumerate(sorted(extra_t))]
    log = Capture()
    frames = FrameLog(log, [])
    frames.records.extend(recs[: len(recs) // 2])  # records come in between blocks
    frames.write_block(_block(block_t), extra)
    first = log.blocks[-1][1]
    frames.records.extend(recs[len(recs) // 2 :])
    frames.write_block(_block(block_t + 0.03))
    second = log.blocks[-1][1]
    assert encoded(message_list(first)) == encoded(
        reference_block(recs[: len(recs) // 2], block_t, extra)
    )
    assert encoded(message_list(second)) == encoded(
        reference_block(recs[len(recs) // 2 :], block_t + 0.03, [])
    )


@settings(max_examples=50, deadline=None)
@given(recs=st.lists(records(), min_size=1, max_size=30))
def test_the_frames_left_at_the_end_go_in_record_order(recs):
    log = Capture()
    frames = FrameLog(log, list(recs))
    frames.flush_frames()
    (batch,) = log.messages
    want = [(FRAMES_TOPIC, r.t_end, reference_frame_message(r)) for r in recs]
    assert encoded(message_list(batch)) == encoded(want)
    frames.flush_frames()  # nothing new: nothing written
    assert len(log.messages) == 1


def _block(t: np.ndarray) -> Any:
    class Block:
        pass

    b = Block()
    b.t = t  # type: ignore[attr-defined]
    return b


class Tee:
    """A background log that also keeps the reference messages of each block
    (from the batch's own records, the way the frame log built them before)."""

    def __init__(self, log: BackgroundRunLog) -> None:
        self.log = log
        self.want: list[tuple[str, float, bytes]] = []

    def add_channel(self, topic: str, schema: dict[str, Any]) -> None:
        self.log.add_channel(topic, schema)

    def write_block(self, block: Any, extra: Any = None) -> None:
        recs = [
            FrameRecord(t_start, t_start, t_end, cob_id, data, node, fate, ext, rtr, fd, err, dlc)
            for t_start, t_end, cob_id, data, dlc, node, fate, ext, rtr, fd, err in extra.rows
        ]
        self.want += encoded(reference_block(recs, block.t, extra.extra))
        self.log.write_block(block, extra)

    def write_messages(self, msgs: Any) -> None:
        self.want += encoded(message_list(msgs))
        self.log.write_messages(msgs)


def test_the_writer_process_writes_the_frames_byte_for_byte(hil_scenario, tmp_path):
    sc = dataclasses.replace(hil_scenario, duration_s=0.5)
    path = tmp_path / "run.mcap"
    with BackgroundRunLog(path) as bg:
        tee = Tee(bg)
        res = run_lockstep(sc, HilParams(), log=tee, show_progress=False)
    epoch = bg.epoch_ns
    with path.open("rb") as fh:
        got = [
            (ch.topic, (m.log_time - epoch) / 1e9, m.data)
            for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)
            if ch.topic in (FRAMES_TOPIC, BUS_TOPIC)
        ]
    want = tee.want
    assert len(want) > len(res.segment.arbiter.records)  # every frame, and the bus messages
    assert [(topic, data) for topic, _, data in got] == [(topic, data) for topic, _, data in want]
    for (_, t_got, _), (_, t_want, _) in zip(got, want, strict=True):
        assert abs(t_got - t_want) <= 1e-9  # the log time, to its nanosecond
