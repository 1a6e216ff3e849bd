"""A chunked MCAP writer that takes message records in bulk.

The mcap library's ``Writer.add_message`` costs 3-4 µs in Python per
message; a run log has nine messages per 1 ms cycle, so that alone capped a
logged run near 28x real time. This writer lays the file out exactly as
``mcap.writer.Writer`` does (same chunking rule, LZ4 frames, message
indexes, summary, statistics and CRCs: the tests compare the two byte for
byte) but takes a block of already encoded message records at once
(:mod:`engine.log_encoding` builds them in compiled code), so its cost is
per chunk, not per message. The records written per chunk or per message
(Chunk, MessageIndex, Message) are packed here; every other record is
serialised by the mcap library's own record classes.

One deliberate difference: the summary holds a SummaryOffset only for a
group that has records. The library writes one for every group, empty or
not (a run log has no attachments, so an offset to an empty
AttachmentIndex group), which MCAP checkers such as ``pymcap-cli doctor``
report as an error (SUMMARY_OFFSET_WITHOUT_GROUP); the specification makes
the offsets optional, so readers need none for a group that is not there.

Only what a run log needs is here: schemas and channels (into the open
chunk, as the library does), metadata, messages, LZ4 or no compression.
Attachments are not written.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any, Protocol

import lz4.frame
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from numpy.typing import NDArray

from plant.types import I64

MAGIC = b"\x89MCAP0\r\n"
MESSAGE_HEADER_BYTES = 31
"""A Message record before its data: opcode 1, length 8, channel id 2,
sequence 4, log time 8, publish time 8 (bytes, little-endian)."""


def message_record(channel_id: int, sequence: int, log_time: int, publish_time: int,
                   data: bytes) -> bytes:  # fmt: skip
    """One Message record (MCAP opcode 0x05)."""
    head = struct.pack("<BQHIQQ", Opcode.MESSAGE, MESSAGE_HEADER_BYTES - 9 + len(data),
                       channel_id, sequence, log_time, publish_time)  # fmt: skip
    return head + data


def chunk_record(start_time: int, end_time: int, data: bytes, compression: str,
                 compressed: bytes) -> bytes:  # fmt: skip
    """One Chunk record (opcode 0x06) of ``data``, stored as ``compressed``."""
    name = compression.encode()
    head = struct.pack(f"<BQQQQII{len(name)}sQ", Opcode.CHUNK, 40 + len(name) + len(compressed),
                       start_time, end_time, len(data), zlib.crc32(data), len(name), name,
                       len(compressed))  # fmt: skip
    return head + compressed


def message_indexes(channel_ids: I64, log_times: I64, offsets: I64,
                    at: int) -> tuple[bytes, dict[int, int]]:  # fmt: skip
    """A chunk's MessageIndex records (opcode 0x07), one per channel in
    order of its first message, each listing (log time, offset in the chunk)
    in message order; and where each starts when written at byte ``at``."""
    ids, first, which = np.unique(channel_ids, return_index=True, return_inverse=True)
    rank = np.empty(len(ids), np.int64)
    rank[np.argsort(first)] = np.arange(len(ids))
    of_message = rank[which]
    order = np.argsort(of_message, kind="stable")
    entries = np.empty((len(order), 2), "<u8")
    entries[:, 0] = log_times[order]
    entries[:, 1] = offsets[order]
    table = entries.tobytes()
    counts = np.bincount(of_message, minlength=len(ids)).tolist()
    records, where, k = [], {}, 0
    for cid, m in zip(ids[np.argsort(first)].tolist(), counts, strict=True):
        size = 16 * m
        records.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + size, cid, size))
        records.append(table[16 * k : 16 * k + size])
        where[cid] = at
        at += 15 + size
        k += m
    return b"".join(records), where


class ByteSink(Protocol):
    """Where the writer's bytes go: a binary file, or a log's own file (engine.mcap_log)."""

    def write(self, data: bytes, /) -> int: ...

    def flush(self) -> None: ...


class ChunkedMcapWriter:
    """Writes an indexed, chunked MCAP file to ``stream``.

    Parameters
    ----------
    stream : binary file
        Written sequentially from its current position 0; never seeked.
    chunk_size : int
        A chunk is closed after the message that takes its uncompressed
        records past this many bytes (the library's rule).
    compression : {"lz4", ""}
        Chunk compression.
    """

    def __init__(self, stream: ByteSink, chunk_size: int = 1024 * 1024,
                 compression: str = "lz4") -> None:  # fmt: skip
        if compression not in ("lz4", ""):
            raise ValueError(f"compression {compression!r}: this writer knows 'lz4' and ''")
        self._stream = stream
        self._pos = 0
        self._crc = 0
        self._chunk_size = chunk_size
        self._compression = compression
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        # the open chunk: its records so far, their size, and per message the
        # channel, log time and offset in the chunk (for its message indexes)
        self._pieces: list[bytes] = []
        self._count = 0
        self._index: tuple[list[int], list[int], list[int]] = ([], [], [])

    # ------------------------------------------------------------- records

    def _emit(self, data: bytes) -> None:
        self._stream.write(data)
        self._pos += len(data)
        self._crc = zlib.crc32(data, self._crc)  # the data section's, until its DataEnd

    @staticmethod
    def _serialise(*records: object) -> bytes:
        builder = RecordBuilder()
        for rec in records:
            rec.write(builder)  # type: ignore[attr-defined]
        return builder.end()

    def start(self, profile: str = "", library: str = "") -> None:
        self._emit(MAGIC + self._serialise(Header(profile, library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._add_to_chunk(self._serialise(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:  # fmt: skip
        channel = Channel(
            id=len(self._channels) + 1, topic=topic, schema_id=schema_id,
            message_encoding=message_encoding, metadata=dict(metadata or {}),
        )  # fmt: skip
        self._channels.append(channel)
        self._add_to_chunk(self._serialise(channel))
        return channel.id

    def _add_to_chunk(self, record: bytes) -> None:
        self._pieces.append(record)
        self._count += len(record)
        if self._count > self._chunk_size:
            self._finish_chunk()  # (a chunk without messages stays open, as in the library)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        record = self._serialise(Metadata(name=name, metadata=data))
        offset = self._pos
        self._emit(record)  # indexed once written: a refused write leaves no index to it
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    # ------------------------------------------------------------ messages

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:  # fmt: skip
        if log_time < 0 or publish_time < 0:
            raise ValueError(f"log time {log_time} ns: MCAP times are unsigned")
        record = message_record(channel_id, sequence, log_time, publish_time, data)
        self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + 1
        self._note_times(log_time, log_time, 1)
        cids, times, offsets = self._index
        cids.append(channel_id)
        times.append(log_time)
        offsets.append(self._count)
        self._pieces.append(record)
        self._count += len(record)
        if self._count > self._chunk_size:
            self._finish_chunk()

    def add_records(self, records: NDArray[np.uint8], ends: I64, channel_ids: I64,
                    log_times: I64) -> None:  # fmt: skip
        """Append Message records laid end to end in ``records``; record i
        ends at byte ``ends[i]``, belongs to ``channel_ids[i]`` and is logged
        at ``log_times[i]`` (what its header says: not checked here)."""
        n = len(ends)
        if n == 0:
            return
        ends = np.asarray(ends, np.int64)
        channel_ids = np.asarray(channel_ids, np.int64)
        log_times = np.asarray(log_times, np.int64)
        if log_times.min() < 0:
            raise ValueError(f"log time {log_times.min()} ns: MCAP times are unsigned")
        starts = np.concatenate(([0], ends[:-1]))
        self._count_messages(channel_ids, log_times)
        first = 0
        while first < n:
            base = int(starts[first])
            # the chunk closes after the first record that takes it past chunk_size
            room = self._chunk_size - self._count + base
            last = first + int(np.searchsorted(ends[first:], room, side="right"))
            stop = min(last + 1, n)
            self._pieces.append(records[base : ends[stop - 1]].tobytes())
            cids, times, offsets = self._index
            cids.extend(channel_ids[first:stop].tolist())
            times.extend(log_times[first:stop].tolist())
            offsets.extend((starts[first:stop] - base + self._count).tolist())
            self._count += int(ends[stop - 1]) - base
            if last < n:
                self._finish_chunk()
            first = stop

    def _count_messages(self, channel_ids: I64, log_times: I64) -> None:
        ids, first, counts = np.unique(channel_ids, return_index=True, return_counts=True)
        for k in np.argsort(first):  # the library counts channels in order of first message
            cid = int(ids[k])
            self._channel_counts[cid] = self._channel_counts.get(cid, 0) + int(counts[k])
        self._note_times(int(log_times.min()), int(log_times.max()), len(channel_ids))

    def _note_times(self, lo: int, hi: int, count: int) -> None:
        """Statistics of ``count`` more messages logged between lo and hi (ns)."""
        self._start_time = lo if self._message_count == 0 else min(lo, self._start_time)
        self._end_time = max(hi, self._end_time)
        self._message_count += count

    def _finish_chunk(self) -> None:
        if not self._index[0]:
            return
        data = b"".join(self._pieces)
        cids, times, offsets = (np.array(x, np.int64) for x in self._index)
        compressed = lz4.frame.compress(data) if self._compression == "lz4" else data
        start_time, end_time = int(times.min()), int(times.max())
        chunk_start = self._pos
        self._emit(chunk_record(start_time, end_time, data, self._compression, compressed))
        index_start = self._pos
        indexes, offsets_of = message_indexes(cids, times, offsets, index_start)
        self._emit(indexes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start_time, message_end_time=end_time,
            chunk_start_offset=chunk_start, chunk_length=index_start - chunk_start,
            message_index_offsets=offsets_of, message_index_length=len(indexes),
            compression=self._compression, compressed_size=len(compressed),
            uncompressed_size=len(data),
        ))  # fmt: skip
        self._pieces, self._count, self._index = [], 0, ([], [], [])

    # -------------------------------------------------------------- finish

    def flush(self) -> None:
        """Write what is buffered in the stream (the open chunk stays open)."""
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk; write the data end, summary, footer and magic."""
        self._finish_chunk()
        # CRC-32 of every byte before the DataEnd record, magic included (as
        # the mcap library's writer with enable_data_crcs and its readers do).
        self._emit(self._serialise(DataEnd(self._crc)))
        summary_start = self._pos
        groups: list[tuple[Opcode, list[Any]]] = [
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [self._statistics()]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        body, offsets = b"", []
        for opcode, records in groups:
            if not records:  # an offset to an empty group is an error to the spec's checkers
                continue
            data = self._serialise(*records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + len(body),
                                         group_length=len(data)))  # fmt: skip
            body += data
        offset_start = summary_start + len(body)
        summary = body + self._serialise(*offsets)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start),
                         zlib.crc32(summary))  # fmt: skip
        footer = Footer(summary_start=summary_start, summary_offset_start=offset_start,
                        summary_crc=crc)  # fmt: skip
        self._emit(summary + self._serialise(footer) + MAGIC)

    def _statistics(self) -> Statistics:
        return Statistics(
            message_count=self._message_count, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time, message_end_time=self._end_time,
            channel_message_counts=dict(self._channel_counts),
        )  # fmt: skip
