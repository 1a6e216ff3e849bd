"""A second reader for the tests: Foxglove's TypeScript MCAP reader.

``tools/ts_mcap/read_mcap.mjs`` reads a file with ``@mcap/core`` (its
indexed and its streaming reader, with the decompressors Foxglove's viewers
load) and prints what each saw as a VIEW (header, schemas, channels,
per-channel counts, times and digests, statistics, metadata, attachments,
every record in order, decoded JSON of chosen topics). :func:`python_views`
builds the same VIEW with the Python ``mcap`` library, so that a test
compares the two whole, or record for record up to where one stopped; what
the tests assert, and why, is in ``tests/engine/test_mcap_ts_reader.py``.

The Node project is installed by ``make ts-mcap`` (``npm ci`` of its
committed lock file); :func:`unavailable` says why it cannot run.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
import subprocess
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema, Statistics
from mcap.stream_reader import breakup_chunk

from engine.mcap_log import LengthKeptStreamReader

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ROOT / "tools" / "ts_mcap"
SCRIPT = PROJECT / "read_mcap.mjs"
#: what the script imports; present once ``npm ci`` has installed the lock file
INSTALLED = [PROJECT / "node_modules" / "@mcap" / n / "package.json" for n in ("core", "support")]

View = dict[str, Any]


def unavailable() -> str | None:
    """Why the TypeScript reader cannot run here (None: it can)."""
    if shutil.which("node") is None:
        return "node is not on the PATH (the TypeScript MCAP reader needs Node.js)"
    missing = [p for p in INSTALLED if not p.exists()]
    if missing:
        return (f"{missing[0].parent.relative_to(ROOT)} is not installed: run `make ts-mcap` "
                "(npm ci of tools/ts_mcap)")  # fmt: skip
    return None


def ts_views(paths: Sequence[str | Path], decode: Iterable[str] = ()) -> list[dict[str, View]]:
    """{"indexed": VIEW, "stream": VIEW} of each file, read by @mcap/core
    (one Node process for all of them)."""
    node = shutil.which("node")
    assert node, unavailable()
    args = [node, str(SCRIPT)]
    for topic in decode:
        args += ["--decode", topic]
    proc = subprocess.run(
        [*args, *map(str, paths)], capture_output=True, text=True, check=False, cwd=PROJECT
    )
    assert proc.returncode == 0, f"read_mcap.mjs exit {proc.returncode}: {proc.stderr[-2000:]}"
    out = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [o["path"] for o in out] == [str(p) for p in paths], proc.stderr[-2000:]
    return [{"indexed": o["indexed"], "stream": o["stream"]} for o in out]


# ------------------------------------------------------- the Python reader


class _ViewBuilder:
    """A VIEW filled record by record, as the script's ``View`` class is."""

    def __init__(self, decode: Iterable[str]) -> None:
        self.decode = set(decode)
        self.ok, self.error, self.complete = True, None, False
        self.header: dict[str, str] | None = None
        self.schemas: dict[int, dict[str, Any]] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.per_channel: dict[int, dict[str, Any]] = {}
        self.hashes: dict[int, Any] = {}
        self.message_count = 0
        self.statistics: dict[str, Any] | None = None
        self.metadata: list[dict[str, Any]] = []
        self.attachments: list[dict[str, Any]] = []
        self.compressions: set[str] = set()
        self.chunk_count = 0
        self.decoded: dict[str, list[Any]] = {}
        self.records: list[list[Any]] = []

    def on_header(self, h: Header) -> None:
        self.header = {"profile": h.profile, "library": h.library}
        self.records.append(["header", h.profile, h.library])

    def on_schema(self, s: Schema) -> None:
        self.schemas[s.id] = {"id": s.id, "name": s.name, "encoding": s.encoding,
                              "data_size": len(s.data),
                              "data_sha256": hashlib.sha256(s.data).hexdigest()}  # fmt: skip
        self.records.append(["schema", s.id, s.name, s.encoding,
                             self.schemas[s.id]["data_sha256"]])  # fmt: skip

    def on_channel(self, c: Channel) -> None:
        self.channels[c.id] = {"id": c.id, "topic": c.topic, "schema_id": c.schema_id,
                               "message_encoding": c.message_encoding,
                               "metadata": dict(c.metadata)}  # fmt: skip
        self.records.append(["channel", c.id, c.topic, c.schema_id, c.message_encoding,
                             dict(c.metadata)])  # fmt: skip

    def on_message(self, m: Message) -> None:
        per = self.per_channel.get(m.channel_id)
        if per is None:
            per = self.per_channel[m.channel_id] = {
                "count": 0, "first_log_time": str(m.log_time), "last_log_time": None,
                "first_sequence": m.sequence, "last_sequence": None, "json_errors": 0,
            }  # fmt: skip
            self.hashes[m.channel_id] = hashlib.sha256()
        per["count"] += 1
        per["last_log_time"], per["last_sequence"] = str(m.log_time), m.sequence
        self.hashes[m.channel_id].update(
            struct.pack("<QQII", m.log_time, m.publish_time, m.sequence, len(m.data)) + m.data
        )
        self.message_count += 1
        self.records.append(["message", m.channel_id, str(m.log_time), str(m.publish_time),
                             m.sequence, zlib.crc32(m.data)])  # fmt: skip
        channel = self.channels.get(m.channel_id)
        if channel is not None and channel["message_encoding"] == "json":
            try:
                value = json.loads(m.data.decode("utf-8", errors="replace"))
            except ValueError:
                per["json_errors"] += 1
                return
            if channel["topic"] in self.decode:
                self.decoded.setdefault(channel["topic"], []).append(value)

    def on_statistics(self, s: Statistics) -> None:
        self.statistics = {
            "message_count": str(s.message_count), "schema_count": s.schema_count,
            "channel_count": s.channel_count, "attachment_count": s.attachment_count,
            "metadata_count": s.metadata_count, "chunk_count": s.chunk_count,
            "message_start_time": str(s.message_start_time),
            "message_end_time": str(s.message_end_time),
            "channel_message_counts": {str(k): str(v)
                                       for k, v in s.channel_message_counts.items()},
        }  # fmt: skip
        self.records.append(["statistics", self.statistics])

    def on_metadata(self, m: Metadata) -> None:
        self.metadata.append({"name": m.name, "metadata": dict(m.metadata)})
        self.records.append(["metadata", m.name, dict(m.metadata)])

    def on_attachment(self, a: Attachment) -> None:
        self.attachments.append({
            "name": a.name, "log_time": str(a.log_time), "create_time": str(a.create_time),
            "media_type": a.media_type, "data_size": len(a.data),
            "data_sha256": hashlib.sha256(a.data).hexdigest(),
        })  # fmt: skip
        self.records.append(["attachment", *self.attachments[-1].values()])

    def on_chunk(self, compression: str, uncompressed_size: int) -> None:
        self.chunk_count += 1
        self.compressions.add(compression)
        self.records.append(["chunk", compression, str(uncompressed_size)])

    def fail(self, exc: BaseException) -> None:
        self.ok, self.error = False, f"{type(exc).__name__}: {exc}"

    def view(self) -> View:
        messages = {}
        for cid in sorted(self.per_channel):
            messages[str(cid)] = {**self.per_channel[cid], "sha256": self.hashes[cid].hexdigest()}
        return {
            "ok": self.ok, "error": self.error, "complete": self.complete, "header": self.header,
            "schemas": [self.schemas[k] for k in sorted(self.schemas)],
            "channels": [self.channels[k] for k in sorted(self.channels)],
            "message_count": self.message_count, "messages": messages,
            "statistics": self.statistics, "metadata": self.metadata,
            "attachments": self.attachments, "chunk_count": self.chunk_count,
            "compressions": sorted(self.compressions), "decoded": self.decoded,
            "records": self.records,
        }  # fmt: skip


#: what the Python reader raises on a damaged file (RuntimeError: lz4.frame's;
#: OSError: a seek to a damaged offset)
READ_ERRORS = (McapError, EOFError, struct.error, ValueError, KeyError, IndexError, RuntimeError,
               OSError)  # fmt: skip


def _stream_view(fh: IO[bytes], decode: Iterable[str]) -> View:
    """Front to back, chunk CRCs checked, as engine.mcap_log's read_run and
    recover_run read: the mcap library's StreamReader keeping each record to
    its declared length (engine.mcap_log.LengthKeptStreamReader)."""
    b = _ViewBuilder(decode)
    try:
        reader = LengthKeptStreamReader(fh, skip_magic=False, validate_crcs=True,
                                        emit_chunks=True)  # fmt: skip
        for rec in reader.records:
            if isinstance(rec, Chunk):  # opened as the reader does unless asked for chunks
                b.on_chunk(rec.compression, rec.uncompressed_size)
                inner = breakup_chunk(rec, validate_crc=True)
            else:
                inner = [rec]
            for r in inner:
                on = {Header: b.on_header, Schema: b.on_schema, Channel: b.on_channel,
                      Message: b.on_message, Statistics: b.on_statistics, Metadata: b.on_metadata,
                      Attachment: b.on_attachment}.get(type(r))  # fmt: skip
                if on is not None:
                    on(r)  # type: ignore[operator]
        b.complete = True  # the reader stops only at the closing magic
    except READ_ERRORS as exc:
        b.fail(exc)
    return b.view()


def _indexed_view(fh: IO[bytes], decode: Iterable[str]) -> View:
    """The Python seeking reader: footer, summary, chunk indexes."""
    b = _ViewBuilder(decode)
    try:
        reader = make_reader(fh, validate_crcs=True)
        b.on_header(reader.get_header())
        summary = reader.get_summary()
        if summary is None:
            raise McapError("File is not indexed")
        for _, s in sorted(summary.schemas.items()):
            b.on_schema(s)
        for _, c in sorted(summary.channels.items()):
            b.on_channel(c)
        if summary.statistics is not None:
            b.on_statistics(summary.statistics)
        for ci in summary.chunk_indexes:
            b.on_chunk(ci.compression, ci.uncompressed_size)
        for _, _, m in reader.iter_messages(log_time_order=True):
            b.on_message(m)
        for md in reader.iter_metadata():
            b.on_metadata(md)
        for a in reader.iter_attachments():
            b.on_attachment(a)
        b.complete = True
    except READ_ERRORS as exc:
        b.fail(exc)
    return b.view()


def python_views(path: str | Path, decode: Iterable[str] = (),
                 paths: Iterable[str] = ("indexed", "stream")) -> dict[str, View]:  # fmt: skip
    """{"indexed": VIEW, "stream": VIEW} of the file, read by the Python mcap
    library (only the readers named in ``paths``)."""
    decode = list(decode)
    out = {}
    for how in paths:
        with Path(path).open("rb") as fh:
            out[how] = (_indexed_view if how == "indexed" else _stream_view)(fh, decode)
    return out
