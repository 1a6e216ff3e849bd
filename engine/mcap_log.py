"""Run logs in MCAP with JSON-encoded channels (readable in Foxglove).

Every channel has a JSON schema. Messages are stamped with simulation time
(ns). Rows are written in blocks as the run goes and the file is flushed
after each block, with small chunks, so a run killed part-way leaves a file
that :func:`read_run` still reads up to its last complete chunk.
"""

from __future__ import annotations

import errno
import heapq
import io
import json
import math
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from numpy.typing import NDArray

from engine.log_encoding import Channels, Template, encode_block, make_template, signature_of
from engine.mcap_writer import MAGIC, ChunkedMcapWriter, message_record
from engine.scene import SCENE_CHANNELS, Scene, SceneSpec
from plant.layout import Layout
from plant.types import F64, I64

#: Channel topics and their fields: name -> (size or 0 for a scalar, unit, kind).
CHANNELS: dict[str, dict[str, tuple[int, str, str]]] = {
    "/platform/state": {
        "t": (0, "s", "number"),
        "q": (3, "rad", "number"),
        "omega": (3, "rad/s", "number"),
    },
    "/platform/reference": {
        "t": (0, "s", "number"),
        "q_d": (3, "rad", "number"),
        "qdot_d": (3, "rad/s", "number"),
        "qddot_d": (3, "rad/s^2", "number"),
        "time_scale": (0, "1 (reference governor: d t_ref / dt; 1 ungoverned)", "number"),
        "t_ref": (0, "s (the original reference's time q_d is taken at)", "number"),
    },
    "/controller/sliding_surface": {
        "t": (0, "s", "number"),
        "s": (3, "rad/s", "number"),
        "e": (3, "rad", "number"),
        "q_est": (3, "rad", "number"),
        "qdot_est": (3, "rad/s", "number"),
        "fk_residual": (0, "m", "number"),
        "mode": (0, "0 four legs, 1 three legs, 2 safe hold, 3 locked leg, 4 tension", "integer"),
        "health": (4, "1 up, 0 dropped and passive, -1 locked", "number"),
        "cycle_time_us": (0, "us (wall clock)", "number"),
    },
    "/controller/torque": {
        "t": (0, "s", "number"),
        "tau": (3, "N m (generalised, conjugate to q)", "number"),
        "tau_ext": (3, "N m (fixed frame)", "number"),
    },
    "/allocation/forces": {
        "t": (0, "s", "number"),
        "f_desired": (4, "N", "number"),
        "f_measured": (4, "N", "number"),
        "lambda": (0, "N", "number"),
        "saturated": (0, "", "boolean"),
        "status": (0, "0 ok, 1 saturated, 2 rank", "integer"),
    },
    **{
        f"/cylinder/{i}": {
            "t": (0, "s", "number"),
            "position": (0, "m", "number"),
            "velocity": (0, "m/s", "number"),
            "p_A": (0, "Pa", "number"),
            "p_B": (0, "Pa", "number"),
            "spool": (0, "1", "number"),
            "command": (0, "1", "number"),
            "bypass": (0, "1", "number"),
            "position_measured": (0, "m", "number"),
            "p_A_measured": (0, "Pa", "number"),
            "p_B_measured": (0, "Pa", "number"),
        }
        for i in range(1, 5)
    },
}


def json_schema(topic: str) -> dict[str, Any]:
    props: dict[str, Any] = {}
    for name, (size, unit, kind) in CHANNELS[topic].items():
        item = {"type": kind, "description": unit}
        props[name] = (
            {"type": "array", "items": item, "minItems": size, "maxItems": size} if size else item
        )
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": topic.strip("/").replace("/", "."),
        "type": "object",
        "properties": props,
        "required": list(props),
    }


@dataclass
class LogBlock:
    """Rows of one block of control cycles, each array (n, ...) (see closed_loop).

    The columns of x, ref, meas, diag, legs and governor follow the kernels'
    own layouts (:data:`ROW_LAYOUTS`): slice them by field name,
    ``rows.x[:, STATE.slice("pa")]``, never by number. u, bypass and health
    are (n, 4) per leg, tau_ext (n, 3) per axis.
    """

    t: F64
    x: F64
    ref: F64
    meas: F64
    diag: F64
    u: F64
    tau_ext: F64
    bypass: F64
    health: F64
    legs: F64
    """True piston positions (4) and velocities (4)."""
    cycle_time_us: F64
    governor: F64 | None = None
    """Reference governor (controller.governor), (n, 2): time scale s and the
    original reference's time t_ref (s); None: ungoverned (s = 1, t_ref = t)."""

    def __post_init__(self) -> None:
        if self.governor is None:
            self.governor = ungoverned_rows(self.t)


def ungoverned_rows(t: F64) -> F64:
    """Governor rows (n, GOVERNOR_ROW.size) of an ungoverned run at times ``t`` (n,) s."""
    from controller.governor import GOVERNOR_ROW, GR

    g = np.empty((len(t), GOVERNOR_ROW.size))
    g[:, GR.scale], g[:, GR.t_ref] = 1.0, t
    return g


def row_layouts() -> dict[str, Layout[Any]]:
    """The layout of each :class:`LogBlock` array's columns, by attribute name:
    the kernels' own (the arrays are the kernels' vectors, a row per cycle)."""
    from controller.base import DIAG, REFERENCE
    from controller.governor import GOVERNOR_ROW
    from plant.sensors import MEASUREMENTS
    from plant.state import LEGS, STATE

    return {"x": STATE, "ref": REFERENCE, "meas": MEASUREMENTS, "diag": DIAG, "legs": LEGS,
            "governor": GOVERNOR_ROW}  # fmt: skip


class _WholeWrites:
    """A log file written unbuffered, each write whole or not at all: a write
    the disk refuses (full, a file-size limit) truncates the file back to where
    that write began, and :meth:`abandon` closes it without writing more. A
    buffered file would keep the refused bytes and write them, or a later
    record, after the gap at close, once another file's removal has made
    room: a log with a hole in a chunk, unreadable past it."""

    def __init__(self, path: Path) -> None:
        self._raw = path.open("wb", buffering=0)
        self.failed = False

    def write(self, data: bytes | memoryview) -> int:
        if self.failed:
            raise OSError(errno.EIO, "an earlier write to the log failed", self._raw.name)
        start = self._raw.tell()
        view = memoryview(data).cast("B")
        try:
            while view.nbytes:
                n = self._raw.write(view)
                view = view[n or 0 :]
        except OSError:
            self.failed = True
            try:  # the log ends at its last whole record
                self._raw.truncate(start)
            except OSError:
                pass
            raise
        return len(data)

    def flush(self) -> None:
        """Nothing buffered here."""

    def close(self) -> None:
        self._raw.close()


LogMessage = tuple[str, float, dict[str, Any]]
"""(topic, simulation time s, message) of a message outside the rows."""


class DeferredMessages(Protocol):
    """Messages a log builds where it writes them (for example a HIL run's
    frames, hil.framelog.FrameBatch: the run hands over compact records, and
    the writer process of engine.log_process builds the messages)."""

    def messages(self) -> list[LogMessage]: ...


def message_list(msgs: list[LogMessage] | DeferredMessages | None) -> list[LogMessage]:
    """The messages of a log's ``extra`` or ``write_messages`` argument:
    a list as it is, a :class:`DeferredMessages` built now."""
    if msgs is None:
        return []
    build = getattr(msgs, "messages", None)
    return build() if build is not None else msgs  # type: ignore[return-value]


class RunLogWriter:
    """Writes one run's channels, metadata and (optionally) extra channels."""

    def __init__(
        self, path: str | Path, chunk_size: int = 32768, epoch_ns: int | None = None
    ) -> None:
        self.path = Path(path)
        self._fh = _WholeWrites(self.path)
        self._writer = ChunkedMcapWriter(self._fh, chunk_size=chunk_size, compression="lz4")
        try:
            self._writer.start(profile="", library="hvsc")
        except OSError:  # not even the header fitted: no file left open
            self._fh.close()
            raise
        self._ids: dict[str, int] = {}
        self._schema_ids: list[tuple[dict[str, Any], int]] = []
        self._seq: dict[int, int] = {}
        self._template: Template | None = None
        self._scene: Scene | None = None
        # log_time is absolute (ns since the epoch): the wall-clock start of the
        # run plus the simulation time each message also carries in "t".
        self.epoch_ns = time.time_ns() if epoch_ns is None else epoch_ns
        self._add_clock()
        for topic in CHANNELS:
            self.add_channel(topic, json_schema(topic))
        self._closed = False

    def add_channel(self, topic: str, schema: dict[str, Any], name: str | None = None) -> int:
        """A JSON channel; its schema is named ``name`` (default: from the topic)."""
        if name is None:
            name = topic.strip("/").replace("/", ".")
        known = {id(s): sid for s, sid in self._schema_ids}
        if id(schema) in known:  # one schema record for channels that share it
            sid = known[id(schema)]
            cid = self._writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid)  # fmt: skip
            self._ids[topic] = cid
            return cid
        sid = self._writer.register_schema(
            name=name,
            encoding="jsonschema",
            data=json.dumps(schema).encode(),
        )
        self._schema_ids.append((schema, sid))
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._ids[topic] = cid
        return cid

    def _add_clock(self) -> None:
        self._writer.add_metadata(
            "clock",
            {
                "start_epoch_ns": str(self.epoch_ns),
                "log_time": "start_epoch_ns + simulation time t (s) * 1e9",
            },
        )

    def set_epoch(self, epoch_ns: int) -> None:
        """Move t = 0 to ``epoch_ns`` (a real-time run knows it only once its
        first cycle starts); before any message is written. The new "clock"
        record follows the first (a reader keeps the last of a name)."""
        if self._seq:
            raise RuntimeError("set_epoch after messages were written")
        self.epoch_ns = int(epoch_ns)
        self._add_clock()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)
        self._fh.flush()

    def add_scene(self, spec: SceneSpec) -> None:
        """Register the 3D scene's channels (engine.scene); from now on every
        block's rows also give its decimated scene messages."""
        for topic, schema in SCENE_CHANNELS.items():
            self.add_channel(topic, schema, schema["title"])
        self._scene = Scene(spec)

    def write_messages(self, msgs: list[LogMessage] | DeferredMessages) -> None:
        for topic, t, msg in message_list(msgs):
            self.write(topic, t, msg)
        self._fh.flush()

    def _next_seq(self, cid: int) -> int:
        n = self._seq.get(cid, 0) + 1
        self._seq[cid] = n
        return n

    def _encoded(
        self, topic: str, t_s: float, message: dict[str, Any]
    ) -> tuple[int, int, int, bytes]:
        """One message's channel id, log time (ns), sequence number and JSON data."""
        cid = self._ids[topic]
        ns = self.epoch_ns + int(round(t_s * 1e9))
        return (
            cid,
            ns,
            self._next_seq(cid),
            orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY),
        )

    def write(self, topic: str, t_s: float, message: dict[str, Any]) -> None:
        cid, ns, seq, data = self._encoded(topic, t_s, message)
        self._writer.add_message(cid, log_time=ns, publish_time=ns, data=data, sequence=seq)

    def write_block(
        self, b: LogBlock, extra: list[LogMessage] | DeferredMessages | None = None
    ) -> None:
        """Write a block of rows; ``extra`` messages (sorted by time; or
        :class:`DeferredMessages` that build them) are interleaved so that
        the file stays in time order: each goes before the first row later
        than it.

        The rows go through :func:`channels_of_rows` (the one mapping of rows
        onto channels) and are encoded a block at a time in compiled code
        (engine.log_encoding), each message exactly as ``orjson.dumps`` of its
        fields would spell it.
        """
        channels = channels_of_rows(b)
        extra = message_list(extra)
        if self._scene is not None:
            scene = self._scene.messages_of_block(self.epoch_ns, b)
            extra = list(heapq.merge(extra, scene, key=lambda m: m[1]))
        if any(topic in channels for topic, _, _ in extra):
            self._write_in_segments(channels, b.t, extra)
        else:
            self._write_interleaved(channels, b.t, extra)
        self._fh.flush()

    def _write_interleaved(self, channels: Channels, t: F64,
                           extra: list[tuple[str, float, dict[str, Any]]]) -> None:  # fmt: skip
        """All rows encoded at once, the extra messages spliced in between."""
        records, ends, cids, times = self._encode_rows(channels, t, 0, len(t))
        if not extra:
            self._writer.add_records(records, ends, cids, times)
            return
        starts = np.concatenate(([0], ends[:-1]))
        rows_mv = memoryview(records.data)
        pieces: list[bytes | memoryview] = []
        before, sizes, x_cids, x_times = [], [], [], []
        row, done = 0, 0
        for topic, t_s, msg in extra:
            row = max(row, int(np.searchsorted(t, t_s, side="right")))
            first = row * len(channels)  # the first record after this message
            at = int(starts[first]) if first < len(ends) else len(records)
            cid, ns, seq, data = self._encoded(topic, t_s, msg)
            record = message_record(cid, seq, ns, ns, data)
            pieces += (rows_mv[done:at], record)
            done = at
            before.append(first)
            sizes.append(len(record))
            x_cids.append(cid)
            x_times.append(ns)
        pieces.append(rows_mv[done:])
        merged = np.frombuffer(b"".join(pieces), np.uint8)
        all_sizes = np.insert(np.diff(ends, prepend=0), before, sizes)
        self._writer.add_records(merged, np.cumsum(all_sizes), np.insert(cids, before, x_cids),
                                 np.insert(times, before, x_times))  # fmt: skip

    def _write_in_segments(self, channels: Channels, t: F64,
                           extra: list[tuple[str, float, dict[str, Any]]]) -> None:  # fmt: skip
        """Rows between extra messages encoded a run at a time: an extra
        message on a row channel takes its place in that channel's numbering."""
        first = 0
        for topic, t_s, msg in extra:
            at = max(first, int(np.searchsorted(t, t_s, side="right")))
            self._writer.add_records(*self._encode_rows(channels, t, first, at))
            self.write(topic, t_s, msg)
            first = at
        self._writer.add_records(*self._encode_rows(channels, t, first, len(t)))

    def _encode_rows(self, channels: Channels, t: F64, a: int,
                     b: int) -> tuple[NDArray[np.uint8], I64, I64, I64]:  # fmt: skip
        """Message records of rows a .. b-1 (numbered on from each channel's
        last message), their ends, channel ids and log times."""
        n = max(0, b - a)
        part = {topic: {k: v[a:b] for k, v in fields.items()} for topic, fields in channels.items()}
        ids = np.array([self._ids[topic] for topic in part], np.int64)
        log_ns = self.epoch_ns + np.round(t[a:b] * 1e9).astype(np.int64)
        if n == 0:
            empty = np.zeros(0, np.int64)
            return np.zeros(0, np.uint8), empty, empty, empty
        if self._template is None or self._template.signature != signature_of(part):
            self._template = make_template(part)
        last = np.array([self._seq.get(int(cid), 0) for cid in ids], np.int64)
        records, ends = encode_block(self._template, part, ids, last, log_ns)
        for cid, seq in zip(ids.tolist(), last.tolist(), strict=True):
            self._seq[cid] = seq + n
        return records, ends, np.tile(ids, n), np.repeat(log_ns, len(ids))

    def close(self) -> None:
        """Write the summary and footer; after a refused write only close the
        file: the log then ends at its last whole record (read up to its last
        complete chunk, or made complete by ``hvsc report --recover``)."""
        if self._closed:
            return
        self._closed = True
        try:
            if not self._fh.failed:
                self._writer.finish()
        finally:
            self._fh.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ reading


@dataclass
class RunLog:
    """A log read back: per topic, per field, stacked arrays."""

    path: Path
    channels: dict[str, dict[str, np.ndarray]]
    metadata: dict[str, dict[str, str]]
    schemas: dict[str, dict[str, Any]]
    truncated: bool = False
    message_count: int = 0
    notes: list[str] = field(default_factory=list)
    scene: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """Messages of channels with a Foxglove well-known schema (engine.scene),
    per topic, as decoded JSON objects in log order."""

    def field(self, topic: str, name: str) -> np.ndarray:
        try:
            return self.channels[topic][name]
        except KeyError:
            if self.channels.get(topic) == {}:  # the channel was opened, nothing written on it
                raise LogFormatError(self.no_messages(topic)) from None
            raise LogFormatError(f"{self.path}: no field {name!r} on channel {topic}") from None

    def no_messages(self, topic: str) -> str:
        """What to say of a channel without messages; of the platform's state
        that means a run that stopped before its first cycle (a start-up
        failure leaves such a log)."""
        what = " (the run logged no cycle)" if topic == "/platform/state" else ""
        return f"{self.path}: no messages on channel {topic}{what}"

    def require_cycles(self) -> None:
        """Raise :class:`LogFormatError` unless the log holds at least one cycle."""
        topic = "/platform/state"
        if topic not in self.channels:
            raise LogFormatError(f"{self.path}: not a run log (no channel {topic})")
        if not self.channels[topic]:
            raise LogFormatError(self.no_messages(topic))


def channels_of_rows(b: LogBlock) -> dict[str, dict[str, np.ndarray]]:
    """The channels a log of these rows reads back as (:func:`read_run`),
    without writing it: what a metrics-only run (a sweep) computes from."""
    from controller.base import MEAS, REF, D
    from controller.governor import GR
    from plant.state import LG, S

    t, x, r, d, m = b.t, b.x, b.ref, b.diag, b.meas
    g = b.governor if b.governor is not None else ungoverned_rows(t)
    status = d[:, D.status].astype(np.int64)
    out: dict[str, dict[str, np.ndarray]] = {
        "/platform/state": {"t": t, "q": x[:, S.q : S.q + 3], "omega": x[:, S.w : S.w + 3]},
        "/platform/reference": {
            "t": t,
            "q_d": r[:, REF.q : REF.q + 3],
            "qdot_d": r[:, REF.qd : REF.qd + 3],
            "qddot_d": r[:, REF.qdd : REF.qdd + 3],
            "time_scale": g[:, GR.scale],
            "t_ref": g[:, GR.t_ref],
        },  # fmt: skip
        "/controller/sliding_surface": {
            "t": t,
            "s": d[:, D.s : D.s + 3],
            "e": d[:, D.e : D.e + 3],
            "q_est": d[:, D.q : D.q + 3],
            "qdot_est": d[:, D.qdot : D.qdot + 3],
            "fk_residual": d[:, D.residual],
            "mode": d[:, D.mode].astype(np.int64),
            "health": b.health,
            "cycle_time_us": b.cycle_time_us,
        },  # fmt: skip
        "/controller/torque": {"t": t, "tau": d[:, D.tau : D.tau + 3], "tau_ext": b.tau_ext},
        "/allocation/forces": {
            "t": t,
            "f_desired": d[:, D.fd : D.fd + 4],
            "f_measured": d[:, D.fmeas : D.fmeas + 4],
            "lambda": d[:, D.lambda_],
            "saturated": status == 1,
            "status": status,
        },  # fmt: skip
    }
    for i in range(4):
        out[f"/cylinder/{i + 1}"] = {
            "t": t, "position": b.legs[:, LG.position + i], "velocity": b.legs[:, LG.velocity + i],
            "p_A": x[:, S.pa + i], "p_B": x[:, S.pb + i], "spool": x[:, S.y + i],
            "command": b.u[:, i], "bypass": b.bypass[:, i], "position_measured": m[:, MEAS.x + i],
            "p_A_measured": m[:, MEAS.pa + i], "p_B_measured": m[:, MEAS.pb + i],
        }  # fmt: skip
    return out


def run_in_memory(rows: LogBlock, metadata: dict[str, dict[str, str]]) -> RunLog:
    """A :class:`RunLog` of rows that were never written (path ``<memory>``)."""
    channels = channels_of_rows(rows)
    return RunLog(Path("<memory>"), channels, metadata, {}, message_count=9 * len(rows.t))


class LogFormatError(ValueError):
    """The file is not a run log this tool can read."""


class DamagedChunk(McapError):
    """A chunk whose compressed bytes do not decompress."""


class RecordOverrun(McapError):
    """A record whose fields run past its declared length."""


class UnknownChannel(McapError):
    """A message before any Channel record of its channel (the specification
    puts one first; the TypeScript reader stops there too)."""

    def __init__(self, channel_id: int) -> None:
        super().__init__(f"a message on channel {channel_id} before its Channel record")


class _OneRecord(ReadDataStream):
    """One record's bytes: reading past them is an overrun, not a short read."""

    def read(self, length: int) -> bytes:
        data = self._stream.read(length)
        self._count += len(data)
        if len(data) < length:
            raise RecordOverrun("a record's fields run past its declared length")
        return data


class LengthKeptStreamReader(StreamReader):
    """The mcap library's stream reader, each record parsed from its declared
    length alone. The library parses a record by its fields: it reads past a
    declared length that is too short (a damaged length byte) and takes a
    short read for one that runs past the end of the file, where the
    TypeScript reader (Foxglove's) keeps to the length and waits for bytes
    that never come: the two read different files, neither with an error.
    Here the first is a RecordOverrun and the second the end of the file."""

    def _read_record(self, opcode: int, length: int) -> Any:
        outer = self._stream
        body = outer.read(length)
        if len(body) < length:
            raise EndOfFile()
        self._stream = _OneRecord(io.BytesIO(body))
        try:
            return super()._read_record(opcode, length)
        finally:
            self._stream = outer


def _records(fh: IO[bytes]) -> Iterator[Any]:
    # The stream reader yields a chunk's records only once the whole chunk has
    # been read (and its CRC checked), so a cut-off chunk yields nothing. A
    # damaged LZ4 frame makes lz4.frame raise a bare RuntimeError, no
    # McapError: named here, so that the log is read up to that chunk as up
    # to any other damage instead of the command failing on it.
    try:
        yield from LengthKeptStreamReader(fh, skip_magic=False, validate_crcs=True).records
    except RuntimeError as exc:
        raise DamagedChunk(f"a chunk does not decompress: {exc}") from exc


def _crc_failure(exc: CRCValidationError) -> tuple[bool, str]:
    """(whether the log was read only in part, its note) for a failed CRC: a
    chunk's ends the reading there; the data section's is found at its end,
    everything read, and names what changed (a record outside the chunks:
    header, schema, channel or metadata; each chunk passed its own CRC)."""
    if isinstance(exc.record, DataEnd):
        return False, (
            "the data section fails its CRC: a record outside the chunks (header, schema, "
            "channel or metadata) was changed; every chunk passed its own CRC and was read"
        )
    return True, "log ends early (CRCValidationError); read up to the last complete chunk"


def read_run(path: str | Path) -> RunLog:
    """Read a run log; a truncated file is read up to its last complete chunk."""
    p = Path(path)
    try:
        fh = p.open("rb")
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot open: {exc.strerror}") from None
    topics: dict[int, str] = {}
    schemas: dict[int, dict[str, Any]] = {}
    rows: dict[str, list[dict[str, Any]]] = {}
    scene: dict[str, list[dict[str, Any]]] = {}
    metadata: dict[str, dict[str, str]] = {}
    channel_schema: dict[str, dict[str, Any]] = {}
    truncated = False
    count = 0
    notes: list[str] = []
    with fh:
        try:
            for rec in _records(fh):
                if isinstance(rec, Schema):
                    schemas[rec.id] = json.loads(rec.data) if rec.data else {}
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                    channel_schema[rec.topic] = schemas.get(rec.schema_id, {})
                    if str(channel_schema[rec.topic].get("title", "")).startswith("foxglove."):
                        scene.setdefault(rec.topic, [])
                    else:
                        rows.setdefault(rec.topic, [])
                elif isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic is None:
                        raise UnknownChannel(rec.channel_id)
                    (scene[topic] if topic in scene else rows[topic]).append(orjson.loads(rec.data))
                    count += 1
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
        except CRCValidationError as exc:
            truncated, note = _crc_failure(exc)
            notes.append(note)
        except (McapError, EOFError, struct.error, ValueError, orjson.JSONDecodeError) as exc:
            truncated = True
            notes.append(
                f"log ends early ({type(exc).__name__}); read up to the last complete chunk"
            )
    if not topics:
        raise LogFormatError(f"{p}: not an MCAP run log (no channels found)")
    channels: dict[str, dict[str, np.ndarray]] = {}
    for topic, msgs in rows.items():
        if not msgs:
            channels[topic] = {}
            continue
        channels[topic] = _columns(p, topic, msgs)
    if truncated:
        _trim_to_common_time(channels)
    return RunLog(p, channels, metadata, channel_schema, truncated, count, notes, scene)


def _columns(path: Path, topic: str, msgs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """A channel's messages as one array per field. A run log's own channels
    (CHANNELS) must hold, in every message, each field as a finite number or
    array of its size: anything else (a ``null``, which the writer spells
    for NaN and infinity, a string, a missing field, a wrong length) is a
    log this tool did not write intact, refused with a LogFormatError that
    names the channel, the field and the first message wrong."""
    spec = CHANNELS.get(topic, {})
    out: dict[str, np.ndarray] = {}
    # Of a run log's own channel, a field of some messages only is refused;
    # of another, the first message's fields are read.
    names = dict.fromkeys(k for m in msgs for k in m) if spec else dict.fromkeys(msgs[0])
    for name in names:
        missing = next((i for i, m in enumerate(msgs) if name not in m), None)
        if missing is not None:
            raise LogFormatError(f"{path}: {topic} message {missing} has no field {name!r}")
        column = [m[name] for m in msgs]
        if name not in spec:
            try:
                out[name] = np.array(column)
            except ValueError:  # lists of different lengths: kept as they are
                out[name] = np.array(column, dtype=object)
            continue
        size = spec[name][0]
        shape = (len(msgs),) if size == 0 else (len(msgs), size)
        try:
            values = np.array(column)
        except ValueError:  # lists of different lengths
            values = np.array(None)
        ok = values.shape == shape and values.dtype.kind in "biuf"
        if not ok or (values.dtype.kind == "f" and not np.isfinite(values).all()):
            raise LogFormatError(f"{path}: {topic} {name} {_first_wrong(column, size, msgs)}")
        out[name] = values
    return out


def _first_wrong(column: list[Any], size: int, msgs: list[dict[str, Any]]) -> str:
    """What is wrong with the first message whose value is not a finite
    number (size 0) or a list of ``size`` of them."""
    for i, v in enumerate(column):
        items = v if isinstance(v, list) and size else [v]
        finite = all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            for x in items
        )
        if finite and (len(items) == size if size else not isinstance(v, list)):
            continue
        at = msgs[i].get("t")
        when = f"t = {at:.6f} s" if isinstance(at, int | float) else f"message {i}"
        want = f"a list of {size} finite numbers" if size else "a finite number"
        text = json.dumps(v)
        text = text if len(text) <= 40 else text[:37] + "..."
        null = " (the writer's null: NaN or infinity)" if None in items else ""
        return f"is {text} at {when}, not {want}{null}"
    return "has messages of different shapes"


def _trim_to_common_time(channels: dict[str, dict[str, np.ndarray]]) -> None:
    """After truncation keep only the cycles every core channel has."""
    ends = [c["t"][-1] for t, c in channels.items() if t in CHANNELS and c and "t" in c]
    if not ends:
        return
    t_end = min(ends)
    for c in channels.values():
        if c and "t" in c:
            keep = c["t"] <= t_end + 1e-12
            for k in list(c):
                c[k] = c[k][keep]


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover_run` kept: ``messages`` written to the new file,
    whether the old one was ``cut`` (read only up to a damage or its end), and
    where the old one was kept (``original``, None when nothing readable was
    left out)."""

    messages: int
    cut: bool
    original: Path | None = None


def _has_footer(src: IO[bytes]) -> bool:
    """Whether the file ends as a finished MCAP file does (its closing magic):
    then whatever the reading stopped at was damage, not a crash's cut."""
    size = src.seek(0, os.SEEK_END)
    finished = False
    if size >= 2 * len(MAGIC):
        src.seek(-len(MAGIC), os.SEEK_END)
        finished = src.read(len(MAGIC)) == MAGIC
    src.seek(0)
    return finished


def keep_original(p: Path) -> Path:
    """Keep the log ``p`` as it was under the first free name ``NAME.orig``,
    ``NAME.orig.1``, ... (not ``*.mcap``, so that it is not taken for a run
    log), as a second link to the same bytes: no space is needed, so even a
    full disk keeps it. A file system without hard links renames it instead
    (the new file takes its place right after)."""
    k = 0
    while (kept := p.with_name(f"{p.name}.orig" + (f".{k}" if k else ""))).exists():
        k += 1
    try:
        os.link(p, kept)
    except OSError:
        os.replace(p, kept)
    return kept


def recover_run(path: str | Path) -> Recovered:
    """Rewrite a log cut by a crash as a complete, indexed MCAP file (every
    record up to the last complete chunk, then summary, index and footer);
    returns what was kept (:class:`Recovered`). The new file replaces the old
    one only once it is complete; when it leaves out records a reader might
    still find (the log was complete, or nothing could be kept: a damaged
    chunk, not a crash's unfinished one), the file as it was stays beside it
    (:func:`keep_original`). A log that cannot be read is a
    LogFormatError; a new file that cannot be written (a full disk, a
    read-only folder) an OSError naming the log, with no temporary left."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.recovering")
    kept, cut = 0, False
    original: Path | None = None
    try:
        src = p.open("rb")
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot recover: {exc.strerror or exc}") from None
    try:
        with src, tmp.open("wb") as dst:
            finished = _has_footer(src)  # read first: the reading closes src
            w = ChunkedMcapWriter(dst)  # as a run writes it: no offsets to empty groups
            w.start(profile="", library="hvsc (recovered)")
            # The log's ids -> the new file's: the summary of a complete log
            # repeats every schema and channel, each registered once.
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            try:
                for rec in _records(src):
                    if isinstance(rec, Schema) and rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel) and rec.id not in channel_ids:
                        channel_ids[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                            dict(rec.metadata))  # fmt: skip
                    elif isinstance(rec, Message):
                        if rec.channel_id not in channel_ids:
                            raise UnknownChannel(rec.channel_id)
                        w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                      rec.publish_time, rec.sequence)  # fmt: skip
                        kept += 1
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, dict(rec.metadata))
            except (McapError, EOFError, struct.error, ValueError):
                cut = True
            w.finish()
        if cut and (kept == 0 or finished):
            original = keep_original(p)
        os.replace(tmp, p)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(p)) from None
    except BaseException:  # whatever stopped it, no half-written file stays behind
        tmp.unlink(missing_ok=True)
        raise
    return Recovered(kept, cut, original)
