"""The bulk MCAP writer and the compiled message encoder, against the mcap
library's Writer and orjson: the same operations must give the same bytes,
but for one deliberate difference: the library writes a SummaryOffset for
every summary group, empty or not, which MCAP checkers report as an error
(SUMMARY_OFFSET_WITHOUT_GROUP); ours writes them only for groups that have
records. The library's file is compared after dropping its offsets to
empty groups (:func:`_without_empty_group_offsets`, which rebuilds the
footer and its CRC from the specification)."""

from __future__ import annotations

import io
import json
import struct
import zlib

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from engine.closed_loop import run_closed_loop
from engine.log_encoding import encode_block, make_template
from engine.mcap_log import CHANNELS, LogBlock, RunLogWriter, channels_of_rows, json_schema
from engine.mcap_writer import ChunkedMcapWriter

from ..mcap_doctor import doctor_errors
from .conftest import shortened

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ------------------------------------------------------------ the file layout

names = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12)
message = st.tuples(
    st.integers(1, 3),  # channel
    st.integers(0, 2**40),  # log time
    st.integers(0, 2**40),  # publish time
    st.integers(0, 2**32 - 1),  # sequence
    st.binary(max_size=300),
)
operation = st.one_of(
    st.tuples(st.just("messages"), st.lists(message, min_size=1, max_size=40), st.booleans()),
    st.tuples(st.just("metadata"), names, st.dictionaries(names, names, max_size=3)),
    st.tuples(st.just("channel"), names, names),
)


FOOTER = struct.Struct("<BQQQI")  # opcode, length 20, summary start, offsets start, CRC
SUMMARY_OFFSET = struct.Struct("<BQBQQ")  # opcode 0x0E, length 17, group opcode, start, length


def _summary_offsets(data: bytes) -> tuple[int, int, list[bytes]]:
    """The summary start, the summary offsets' start and each SummaryOffset
    record of the MCAP file ``data``, read from its footer."""
    end = len(data) - 8 - FOOTER.size
    op, length, summary_start, offsets_start, _ = FOOTER.unpack_from(data, end)
    assert (op, length) == (0x02, 20) and summary_start and offsets_start
    records = [
        data[a : a + SUMMARY_OFFSET.size] for a in range(offsets_start, end, SUMMARY_OFFSET.size)
    ]
    assert all(SUMMARY_OFFSET.unpack(r)[:2] == (0x0E, 17) for r in records)
    return summary_start, offsets_start, records


def _without_empty_group_offsets(data: bytes) -> bytes:
    """The MCAP file ``data`` with its SummaryOffset records for empty
    groups removed and the footer's summary CRC recomputed (spec: the CRC
    covers the summary section and the footer up to the CRC field)."""
    summary_start, offsets_start, records = _summary_offsets(data)
    kept = b"".join(r for r in records if SUMMARY_OFFSET.unpack(r)[4])
    summary = data[summary_start:offsets_start] + kept
    head = FOOTER.pack(0x02, 20, summary_start, offsets_start, 0)[:-4]
    crc = zlib.crc32(head, zlib.crc32(summary))
    return data[:summary_start] + summary + head + struct.pack("<I", crc) + data[-8:]


def test_the_library_points_to_its_empty_attachment_group_and_a_checker_objects(tmp_path):
    """Why the comparison drops offsets: the library's file fails the
    checker, the same file without them passes (if a future library stops
    writing them, this fails and the exception can go)."""
    stream = io.BytesIO()
    w = Writer(stream)
    w.start()
    w.add_metadata("m", {"k": "v"})
    w.finish()
    theirs, fixed = tmp_path / "theirs.mcap", tmp_path / "fixed.mcap"
    theirs.write_bytes(stream.getvalue())
    fixed.write_bytes(_without_empty_group_offsets(stream.getvalue()))
    errors = doctor_errors(theirs)
    assert errors and all(e.startswith("SUMMARY_OFFSET_WITHOUT_GROUP") for e in errors)
    assert doctor_errors(fixed) == []


def _packed(msgs):  # type: ignore[no-untyped-def]
    records = b"".join(
        struct.pack("<BQHIQQ", 5, 22 + len(d), c, s, lt, pt) + d for c, lt, pt, s, d in msgs
    )
    ends = np.cumsum([31 + len(d) for *_, d in msgs])
    return np.frombuffer(records, np.uint8), ends, [m[0] for m in msgs], [m[1] for m in msgs]


@SETTINGS
@given(
    chunk_size=st.integers(1, 4096),
    lz4=st.booleans(),
    profile=names,
    operations=st.lists(operation, max_size=12),
)
def test_writer_lays_out_the_file_as_the_mcap_library_does(chunk_size, lz4, profile, operations):
    ours_stream, theirs_stream = io.BytesIO(), io.BytesIO()
    ours = ChunkedMcapWriter(ours_stream, chunk_size, "lz4" if lz4 else "")
    theirs = Writer(
        theirs_stream,
        chunk_size=chunk_size,
        compression=CompressionType.LZ4 if lz4 else CompressionType.NONE,
        enable_data_crcs=True,
    )  # fmt: skip (so the DataEnd CRCs must agree too)
    for w in (ours, theirs):
        w.start(profile, "test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        for topic in ("/a", "/b", "/c"):
            w.register_channel(topic, "json", sid)
    for op in operations:
        if op[0] == "messages":
            _, msgs, bulk = op
            if bulk:
                ours.add_records(*_packed(msgs))
            else:
                for c, lt, pt, s, d in msgs:
                    ours.add_message(c, lt, d, pt, s)
            for c, lt, pt, s, d in msgs:
                theirs.add_message(c, lt, d, pt, s)
        elif op[0] == "metadata":
            for w in (ours, theirs):
                w.add_metadata(op[1], op[2])
        else:
            for w in (ours, theirs):
                w.register_channel(op[1], op[2], 0)
    ours.finish()
    theirs.finish()
    assert ours_stream.getvalue() == _without_empty_group_offsets(theirs_stream.getvalue())
    groups = [SUMMARY_OFFSET.unpack(r)[2] for r in _summary_offsets(ours_stream.getvalue())[2]]
    assert 0x0A not in groups  # no attachments, so no AttachmentIndex group


# ------------------------------------------------------------- the messages

floats = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)
field_kinds = st.sampled_from(["float", "int", "bool"])


@st.composite
def channel_blocks(draw):  # type: ignore[no-untyped-def]
    n = draw(st.integers(1, 5))
    channels = {}
    for c in range(draw(st.integers(1, 3))):
        fields = {}
        for name in draw(st.lists(names, min_size=1, max_size=4, unique=True)):
            kind, size = draw(field_kinds), draw(st.integers(0, 3))
            shape = (n, size) if size else (n,)
            count = n * max(size, 1)
            if kind == "float":
                values = np.array(draw(st.lists(floats, min_size=count, max_size=count)))
            elif kind == "int":
                values = np.array(draw(st.lists(st.integers(-(2**62), 2**62), min_size=count,
                                                max_size=count)), np.int64)  # fmt: skip
            else:
                values = np.array(draw(st.lists(st.booleans(), min_size=count, max_size=count)))
            fields[name] = values.reshape(shape)
        channels[f"/c{c}"] = fields
    return n, channels


@SETTINGS
@given(block=channel_blocks(), seq=st.integers(0, 2**32 - 10), t0=st.integers(0, 2**60))
def test_each_encoded_message_is_what_orjson_writes_for_its_fields(block, seq, t0):
    n, channels = block
    ids = np.arange(1, len(channels) + 1)
    log_ns = t0 + np.arange(n) * 1_000_000
    records, ends = encode_block(make_template(channels), channels, ids, np.full(len(ids), seq),
                                 log_ns)  # fmt: skip
    starts = np.concatenate(([0], ends[:-1]))
    r = 0
    for k in range(n):
        for c, fields in enumerate(channels.values()):
            raw = records[starts[r] : ends[r]].tobytes()
            op, length, cid, sequence, log_time, publish = struct.unpack("<BQHIQQ", raw[:31])
            assert (op, length, cid, sequence) == (5, len(raw) - 9, ids[c], seq + k + 1)
            assert log_time == publish == log_ns[k]
            expected = orjson.dumps({name: v[k].tolist() for name, v in fields.items()})
            assert raw[31:] == expected
            r += 1
    assert r == len(ends) and ends[-1] == len(records)


# ----------------------------------------------------------- a whole run log


def _reference_log(path, rows, chunk_size, epoch_ns, extra, metadata_after):  # type: ignore[no-untyped-def]
    """The run log as the mcap library's Writer writes it, a message at a
    time with orjson (how this project wrote it before the bulk writer)."""
    with path.open("wb") as fh:
        w = Writer(
            fh, chunk_size=chunk_size, compression=CompressionType.LZ4, enable_data_crcs=True
        )
        w.start(profile="", library="hvsc")
        clock = "start_epoch_ns + simulation time t (s) * 1e9"
        w.add_metadata("clock", {"start_epoch_ns": str(epoch_ns), "log_time": clock})
        ids, seq = {}, {}

        def add(topic, t, msg):  # type: ignore[no-untyped-def]
            ns = epoch_ns + int(round(t * 1e9))
            seq[topic] = seq.get(topic, 0) + 1
            w.add_message(ids[topic], ns, orjson.dumps(msg), ns, seq[topic])

        for topic in [*CHANNELS, "/extra"]:
            sid = w.register_schema(topic.strip("/").replace("/", "."), "jsonschema",
                                    json.dumps(json_schema(topic) if topic in CHANNELS
                                               else {"type": "object"}).encode())  # fmt: skip
            ids[topic] = w.register_channel(topic, "json", sid)
        channels = channels_of_rows(rows)
        pending = sorted(extra, key=lambda e: e[1])
        for k, t in enumerate(rows.t.tolist()):
            while pending and pending[0][1] < t:
                add(*pending.pop(0))
            for topic, fields in channels.items():
                add(topic, t, {name: v[k].tolist() for name, v in fields.items()})
            if k == metadata_after:
                w.add_metadata("late", {"k": "v"})
        for e in pending:
            add(*e)
        w.finish()


@pytest.fixture(scope="module")
def run_rows(default_scenario):
    return run_closed_loop(shortened(default_scenario, 0.3), show_progress=False).rows


def _extras(t, kind):  # type: ignore[no-untyped-def]
    """Extra messages beside the rows, sorted by time."""
    if kind == "sparse":
        return [("/extra", t[3], {"a": 1}), ("/extra", t[3] + 1e-4, {"b": [1.5]}),
                ("/extra", t[-1] + 1.0, {"c": None})]  # fmt: skip
    if kind == "dense":  # as a HIL run logs its frames: a dozen per cycle
        return [("/extra", t[k] - j * 1e-5, {"id": 0x180 + j, "data": "00ff", "ok": j % 2 == 0})
                for k in range(10, 70) for j in range(12, -1, -1)]  # fmt: skip
    # on a row channel: it takes its place in that channel's sequence numbers
    state = {"q": [0.0, 1.0, 2.0], "omega": [0, 0, 0]}
    return [("/platform/state", t[k] + 1e-4, {"t": float(t[k]), **state}) for k in (0, 5, 51, 52)]


@pytest.mark.parametrize(
    ("chunk_size", "kind"),
    [(1024, "sparse"), (32768, "sparse"), (4096, "dense"), (2048, "on a row channel")],
)
def test_run_log_is_byte_for_byte_the_mcap_library_file(run_rows, tmp_path, chunk_size, kind):
    n = len(run_rows.t)
    extra = _extras(run_rows.t, kind)
    block = 50

    def piece(a, b):  # type: ignore[no-untyped-def]
        return LogBlock(**{f: getattr(run_rows, f)[a:b] for f in LogBlock.__dataclass_fields__})

    blocks = range(0, n, block)
    # each extra goes with the block holding the first row later than it
    home = [min(int(np.searchsorted(run_rows.t, t, side="right")) // block, len(blocks) - 1)
            for _, t, _ in extra]  # fmt: skip
    ours = tmp_path / "ours.mcap"
    with RunLogWriter(ours, chunk_size, epoch_ns=1_700_000_000_000_000_000) as w:
        w.add_channel("/extra", {"type": "object"})
        for j, a in enumerate(blocks):
            w.write_block(
                piece(a, a + block), [e for e, h in zip(extra, home, strict=True) if h == j]
            )
            if j == 1:
                w.add_metadata("late", {"k": "v"})
    theirs = tmp_path / "theirs.mcap"
    _reference_log(theirs, run_rows, chunk_size, 1_700_000_000_000_000_000, extra,
                   metadata_after=2 * block - 1)  # fmt: skip
    assert ours.read_bytes() == _without_empty_group_offsets(theirs.read_bytes())
    with ours.open("rb") as fh:  # and the library reads it back, index and all
        reader = make_reader(fh)
        assert reader.get_summary().statistics.message_count == 9 * n + len(extra)
        assert sum(1 for _ in reader.iter_messages()) == 9 * n + len(extra)
