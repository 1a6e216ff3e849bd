"""Run logs: schemas, round trip, truncated and killed runs."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.base import DIAG, REFERENCE, D
from engine.closed_loop import run_closed_loop
from engine.log_process import BackgroundRunLog
from engine.mcap_log import (
    CHANNELS,
    LogFormatError,
    Recovered,
    RunLogWriter,
    read_run,
    recover_run,
)
from plant.state import STATE

from ..mcap_doctor import doctor_errors
from .conftest import shortened

REQUIRED = [
    "/platform/state", "/platform/reference", "/controller/sliding_surface",
    "/controller/torque", "/allocation/forces", "/cylinder/1", "/cylinder/2", "/cylinder/3",
    "/cylinder/4",
]  # fmt: skip


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory, default_scenario):
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    sc = shortened(default_scenario, 0.6)
    with RunLogWriter(path, chunk_size=4096) as log:
        log.add_metadata("scenario", {"json": "{}"})
        result = run_closed_loop(sc, log=log, show_progress=False)
    return path, result


def test_every_channel_has_a_json_schema(logged_run):
    log = read_run(logged_run[0])
    for topic in REQUIRED:
        schema = log.schemas[topic]
        assert schema["type"] == "object"
        assert set(schema["properties"]) == set(log.channels[topic])
    assert set(CHANNELS) >= set(REQUIRED)


def test_an_mcap_checker_finds_nothing_wrong_with_a_run_log(logged_run):
    assert doctor_errors(logged_run[0]) == []


def test_round_trip_values_are_equal(logged_run):
    path, result = logged_run
    log = read_run(path)
    rows = result.rows
    assert not log.truncated
    assert log.message_count == len(rows.t) * len(CHANNELS)
    np.testing.assert_array_equal(log.field("/platform/state", "t"), rows.t)
    np.testing.assert_array_equal(log.field("/platform/state", "q"), rows.x[:, STATE.slice("q")])
    np.testing.assert_array_equal(
        log.field("/platform/state", "omega"), rows.x[:, STATE.slice("w")]
    )
    np.testing.assert_array_equal(
        log.field("/platform/reference", "qddot_d"), rows.ref[:, REFERENCE.slice("qdd")]
    )
    np.testing.assert_array_equal(log.field("/cylinder/3", "p_B"), rows.x[:, STATE.at.pb + 2])
    np.testing.assert_array_equal(log.field("/cylinder/2", "command"), rows.u[:, 1])
    np.testing.assert_array_equal(log.field("/allocation/forces", "f_desired"),
                                  rows.diag[:, DIAG.slice("fd")])  # fmt: skip
    assert log.metadata["scenario"] == {"json": "{}"}


def test_truncated_log_reads_up_to_its_last_complete_chunk(logged_run, tmp_path):
    path, result = logged_run
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.55)])
    log = read_run(cut)
    assert log.truncated and log.notes
    t = log.field("/platform/state", "t")
    assert 0 < len(t) < len(result.rows.t)
    np.testing.assert_array_equal(
        log.field("/platform/state", "q"), result.rows.x[: len(t), STATE.slice("q")]
    )
    for topic in REQUIRED:
        assert len(log.channels[topic]["t"]) == len(t)  # trimmed to a common end


def test_not_a_log_is_rejected(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello")
    with pytest.raises(LogFormatError):
        read_run(p)


def test_background_writer_equals_direct_writer(default_scenario, tmp_path):
    sc = shortened(default_scenario, 0.3)
    with BackgroundRunLog(tmp_path / "bg.mcap") as log:
        r = run_closed_loop(sc, log=log, show_progress=False)
    got = read_run(tmp_path / "bg.mcap")
    np.testing.assert_array_equal(got.field("/platform/state", "q"), r.rows.x[:, STATE.slice("q")])


@pytest.mark.slow
def test_killed_run_leaves_a_readable_log(tmp_path):
    scen = tmp_path / "long.toml"
    scen.write_text("duration_s = 600.0\n[log]\nchunk_size_bytes = 4096\n")
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hvsc.cli", "run", str(scen), "--out", str(out), "--no-progress"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    log_path = out / "run.mcap"
    # Until the log holds some chunks, however slow the machine (pytest's
    # timeout bounds the wait): a wall-clock deadline failed under load.
    while not (log_path.exists() and log_path.stat().st_size > 300_000):
        assert proc.poll() is None, f"the 600 s run ended early: {proc.stderr.read()!r}"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the run and its log writer, no clean-up
    proc.wait()
    log = read_run(log_path)
    assert log.truncated
    assert len(log.field("/platform/state", "t")) > 100
    report = subprocess.run(
        [sys.executable, "-m", "hvsc.cli", "report", str(log_path), "--out", str(tmp_path / "r")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "r" / "report.md").read_text().count("ends early") == 1


def test_recover_rewrites_a_cut_log_as_a_complete_indexed_file(logged_run, tmp_path, capsys):
    from mcap.reader import make_reader

    from hvsc.cli import main

    path, result = logged_run
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.55)])
    before = read_run(cut)
    with cut.open("rb") as fh:  # mcap's seeking reader needs the footer a cut file lacks
        with pytest.raises(Exception):  # noqa: B017
            _ = make_reader(fh).get_summary().statistics  # type: ignore[union-attr]
    assert main(["report", "--recover", str(cut), "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert "was cut; rewritten" in err and "kept as" not in err
    # a crash's cut tail is not kept: nothing a reader could find in it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "r"]
    with cut.open("rb") as fh:
        reader = make_reader(fh)
        stats = reader.get_summary().statistics  # type: ignore[union-attr]
        assert stats.message_count == before.message_count
        assert sum(1 for _ in reader.iter_messages()) == before.message_count
    assert doctor_errors(cut) == []
    after = read_run(cut)
    assert not after.truncated
    np.testing.assert_array_equal(
        after.field("/platform/state", "q")[: len(before.field("/platform/state", "t"))],
        before.field("/platform/state", "q"),
    )


def test_hil_log_is_in_time_order_with_absolute_times_and_sequences(tmp_path):
    """Streaming readers see time only go forward (frames interleaved with
    the rows); log_time = start_epoch_ns + t (the scene's messages: their
    timestamp); per-channel sequences count up."""
    from mcap.reader import make_reader

    from hvsc.cli import main

    assert main(["hil", "--duration", "0.3", "--out", str(tmp_path), "--no-progress"]) == 0
    with (tmp_path / "run.mcap").open("rb") as fh:
        reader = make_reader(fh)
        start = int(dict(next(r for r in reader.iter_metadata() if r.name == "clock").metadata)
                    ["start_epoch_ns"])  # fmt: skip
        last = 0
        seqs: dict[int, int] = {}
        n = 0
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            assert msg.log_time >= last
            last = msg.log_time
            data = json.loads(msg.data)
            if "t" in data:
                stamp = start + round(data["t"] * 1e9)
            else:  # the 3D scene's Foxglove messages carry their own (absolute) stamp
                ts = data.get("timestamp") or data["entities"][0]["timestamp"]
                stamp = ts["sec"] * 10**9 + ts["nsec"]
            assert abs(msg.log_time - stamp) <= 1
            assert msg.sequence == seqs.get(channel.id, 0) + 1
            seqs[channel.id] = msg.sequence
            n += 1
    assert n > 3000
    assert doctor_errors(tmp_path / "run.mcap") == []


def test_set_epoch_moves_t0_of_every_message_and_the_clock_record(tmp_path):
    """A real-time run knows the wall clock of its t = 0 only once its first
    cycle starts: set_epoch before any message moves every log_time, and the
    clock record read back is the new one; after a message it is an error."""
    from mcap.reader import make_reader

    path = tmp_path / "e.mcap"
    with RunLogWriter(path, epoch_ns=1_000) as w:
        w.add_channel("/x", {"type": "object"})
        w.set_epoch(1_700_000_000_123_456_789)
        w.write_messages([("/x", 0.5, {"t": 0.5}), ("/x", 1.25, {"t": 1.25})])
        with pytest.raises(RuntimeError, match="set_epoch after messages"):
            w.set_epoch(5)
    with path.open("rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    assert times == [1_700_000_000_623_456_789, 1_700_000_001_373_456_789]
    assert read_run(path).metadata["clock"]["start_epoch_ns"] == "1700000000123456789"


def chunk_spans(data: bytes) -> list[tuple[int, int, int]]:
    """(start, end, messages) of each Chunk record's compressed bytes in a log,
    walking its records by the specification's framing (opcode, u64 length),
    not by a reader's: the messages counted in the chunk's LZ4 frame."""
    spans, pos = [], 8
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:  # Chunk: 3 u64 and a u32 (times, size, crc), then the compression
            name_length = struct.unpack_from("<I", data, pos + 9 + 28)[0]
            start = pos + 9 + 32 + name_length + 8
            inner, at, n = lz4.frame.decompress(data[start : pos + 9 + length]), 0, 0
            while at < len(inner):
                op, size = struct.unpack_from("<BQ", inner, at)
                n += op == 0x05  # Message
                at += 9 + size
            spans.append((start, pos + 9 + length, n))
        pos += 9 + length
    return spans


@settings(max_examples=20, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_damaged_chunk_is_read_and_recovered_up_to_as_a_cut_one(logged_run, tmp_path, data):
    """A byte of a chunk's compressed bytes flipped: the LZ4 frame then fails
    to decompress (lz4.frame raises a bare RuntimeError) or gives other bytes
    (the chunk's CRC fails). Either way the log reads as cut before that chunk,
    `--recover` keeps exactly the messages of the chunks before it, and no
    temporary file stays (the RuntimeError failed both, and left one). The
    file as it was stays beside the new one, byte for byte: the chunks after
    the damaged one are left out, and another tool may still read them. The
    first chunk holds the channels: without it the file is no run log, and
    --recover keeps it as it was too (it used to leave a valid, empty log in
    its place and nothing else)."""
    original = logged_run[0].read_bytes()
    spans = chunk_spans(original)
    k = data.draw(st.integers(0, len(spans) - 1), label="chunk")
    start, end, _ = spans[k]
    at = data.draw(st.integers(start, end - 1), label="byte")
    damaged = bytearray(original)
    damaged[at] ^= data.draw(st.integers(1, 255), label="xor")
    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    path = folder / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    original = folder / "damaged.mcap.orig"
    if k == 0:
        with pytest.raises(LogFormatError, match="no channels"):
            read_run(path)
        assert recover_run(path) == Recovered(0, True, original)
        assert original.read_bytes() == bytes(damaged)
        return
    before = sum(n for _, _, n in spans[:k])
    log = read_run(path)
    assert log.truncated and log.notes and log.message_count == before
    assert recover_run(path) == Recovered(before, True, original)
    assert sorted(p.name for p in folder.iterdir()) == [path.name, original.name]
    assert original.read_bytes() == bytes(damaged)
    assert read_run(path).message_count == before and not read_run(path).truncated


@settings(max_examples=10)
@given(short_by=st.integers(1, 8), before=st.integers(1, 300))
def test_a_record_shorter_than_its_fields_ends_the_reading_there(tmp_path_factory, short_by,
                                                                 before):  # fmt: skip
    """A Metadata record between chunks with its declared length made short
    of its fields (a damaged length byte): the log reads as cut there, as
    Foxglove's TypeScript reader reads it (it keeps to the length, finds no
    record where the next should begin and reads nothing more), and is
    recovered up to there; the mcap library alone parses past the length and
    reads the whole file, which the two readers would then show differently."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    path = tmp_path_factory.mktemp("short") / "log.mcap"
    with RunLogWriter(path, chunk_size=1024) as w:
        w.add_channel("/x", {"type": "object"})
        w.write_messages([("/x", i * 1e-3, {"t": i * 1e-3}) for i in range(before)])
        w.add_metadata("between", {"note": "chunks on both sides"})
        w.write_messages([("/x", i * 1e-3, {"t": i * 1e-3}) for i in range(before, 400)])
    data = bytearray(path.read_bytes())
    at = data.index(b"between") - 4 - 9  # the record: opcode, u64 length, then its name
    assert data[at] == 0x0C
    kept = sum(n for start, _, n in chunk_spans(bytes(data)) if start < at)
    length = struct.unpack_from("<Q", data, at + 1)[0]
    struct.pack_into("<Q", data, at + 1, length - short_by)
    path.write_bytes(bytes(data))
    with path.open("rb") as fh:
        whole = [r for r in StreamReader(fh).records if isinstance(r, Message)]
    assert len(whole) == 400  # the library's own reader does not notice
    assert 0 < kept <= before
    log = read_run(path)
    assert log.truncated and log.message_count == kept
    assert "RecordOverrun" in log.notes[0]
    assert recover_run(path) == Recovered(kept, True, path.with_name("log.mcap.orig"))


def test_recover_of_a_complete_log_keeps_each_schema_and_channel_once(logged_run, tmp_path):
    """The summary of a complete log repeats its schemas and channels: read
    again, they were registered a second time (13 channels became 26)."""
    from mcap.reader import make_reader

    path = tmp_path / "whole.mcap"
    path.write_bytes(logged_run[0].read_bytes())
    with logged_run[0].open("rb") as fh:
        before = make_reader(fh).get_summary()
    assert recover_run(path) == Recovered(read_run(logged_run[0]).message_count, False)
    with path.open("rb") as fh:
        after = make_reader(fh).get_summary()
    assert before is not None and after is not None
    assert after.channels == before.channels and after.schemas == before.schemas
    assert after.statistics.channel_message_counts == before.statistics.channel_message_counts  # type: ignore[union-attr]
    assert doctor_errors(path) == []


@settings(max_examples=5, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opcode=st.integers(0x10, 0xFF))
def test_messages_before_their_channel_end_the_reading(logged_run, tmp_path, opcode):
    """The chunk that holds the channel records made a record of an unknown
    kind (its opcode damaged), which readers skip: every later message then
    comes before its channel's record (the summary repeats the channels at
    the end). The specification forbids that and the TypeScript reader stops
    there; read_run dropped those messages without a word (a log of
    channels without messages), and --recover wrote them on channels it did
    not have. Now both stop there: no channel came first, so no run log."""
    data = bytearray(logged_run[0].read_bytes())
    first = chunk_spans(bytes(data))[0][0]
    at = first - (9 + 32 + 3 + 8)  # its opcode: length, times, sizes, crc, "lz4", data size
    assert data[at] == 0x06 and data[at + 9 + 32 : at + 9 + 35] == b"lz4"
    data[at] = opcode
    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    path = folder / "log.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match="no channels"):
        read_run(path)
    assert recover_run(path) == Recovered(0, True, path.with_name("log.mcap.orig"))
    assert path.with_name("log.mcap.orig").read_bytes() == bytes(data)


def test_a_damaged_log_recovered_again_keeps_each_original_under_its_own_name(
    logged_run, tmp_path, capsys
):
    """Each --recover that leaves out readable records keeps the file as it was
    under the first free name (NAME.orig, NAME.orig.1), and says where; the
    earlier original is never overwritten."""
    from hvsc.cli import main

    original = logged_run[0].read_bytes()
    spans = chunk_spans(original)
    k = len(spans) // 2
    start, end, _ = spans[k]
    path = tmp_path / "run.mcap"
    copies = []
    for n in range(2):
        damaged = bytearray(original)
        damaged[(start + end) // 2 + n] ^= 0xFF
        copies.append(bytes(damaged))
        path.write_bytes(copies[-1])
        assert main(["report", "--recover", str(path), "--out", str(tmp_path / "r")]) == 0
        kept = tmp_path / ("run.mcap.orig" + (f".{n}" if n else ""))
        assert f"the file as it was is kept as {kept}" in capsys.readouterr().err
    assert (tmp_path / "run.mcap.orig").read_bytes() == copies[0]
    assert (tmp_path / "run.mcap.orig.1").read_bytes() == copies[1]
    assert read_run(path).message_count == sum(n for _, _, n in spans[:k])


@settings(max_examples=10)
@given(data=st.data())
def test_a_changed_byte_outside_the_chunks_fails_the_data_section_crc(tmp_path_factory, data):
    """A byte of the metadata record between two chunks changed (no chunk CRC
    covers it): the mcap library's reader with CRCs checked finds the data
    section's CRC wrong at its DataEnd (the writer now fills it in; 0 before,
    which no reader checks), and read_run keeps every message, does not call
    the log cut, and says what was changed. The same file unchanged: no note."""
    from mcap.records import Message
    from mcap.stream_reader import CRCValidationError, StreamReader

    path = tmp_path_factory.mktemp("crc") / "log.mcap"
    with RunLogWriter(path, chunk_size=1024) as w:
        w.add_channel("/x", {"type": "object"})
        w.write_messages([("/x", i * 1e-3, {"t": i * 1e-3}) for i in range(150)])
        w.add_metadata("between", {"note": "chunks on both sides"})
        w.write_messages([("/x", i * 1e-3, {"t": i * 1e-3}) for i in range(150, 300)])
    clean = read_run(path)
    assert clean.message_count == 300 and not clean.notes
    raw = bytearray(path.read_bytes())
    value = raw.index(b"chunks on both sides")
    at = value + data.draw(st.integers(0, len("chunks on both sides") - 1), label="byte")
    raw[at] ^= data.draw(st.sampled_from([0x01, 0x02, 0x04, 0x08, 0x10, 0x20]), label="xor")
    path.write_bytes(bytes(raw))
    with path.open("rb") as fh, pytest.raises(CRCValidationError, match="DataEnd"):
        sum(1 for r in StreamReader(fh, validate_crcs=True).records if isinstance(r, Message))
    log = read_run(path)
    assert log.message_count == 300 and not log.truncated
    assert len(log.notes) == 1 and "data section fails its CRC" in log.notes[0]


def rewrite_with_one_message_changed(src: Path, dst: Path, topic: str, index: int,
                                     change) -> None:  # type: ignore[no-untyped-def]  # fmt: skip
    """A copy of ``src`` written by the mcap library's own writer, with the
    ``index``-th message of ``topic`` replaced by ``change(message)``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fh, dst.open("wb") as out:
        w = Writer(out)
        w.start()
        ids: dict[int, int] = {}
        seen = 0
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            data = message.data
            if channel.topic == topic:
                if seen == index:
                    data = json.dumps(change(json.loads(data))).encode()
                seen += 1
            w.add_message(ids[channel.id], message.log_time, data, message.publish_time)
        w.finish()


not_a_number = st.one_of(
    st.none(), st.text(max_size=5), st.lists(st.floats(allow_nan=False), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)  # fmt: skip


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    topic=st.sampled_from(REQUIRED), data=st.data(), index=st.integers(0, 200),
    bad=not_a_number, drop=st.booleans(),
)  # fmt: skip
def test_a_core_field_that_is_not_its_numbers_is_refused_by_name(
    logged_run, tmp_path_factory, topic, data, index, bad, drop
):
    """A null (the writer's NaN or infinity), a string, a list of the wrong
    length or a missing field in one message of a run log's own channel: the
    log is refused with one line naming the channel and the field (before:
    an object array, and the report failed in numpy's sum, or a KeyError)."""
    path, _ = logged_run
    name = data.draw(st.sampled_from(sorted(CHANNELS[topic])))
    size = CHANNELS[topic][name][0]
    if not drop and isinstance(bad, list) and size and len(bad) == size:
        bad = [*bad, 0.0]  # a list of the right length of finite numbers is no defect
    dst = tmp_path_factory.mktemp("bad") / "run.mcap"

    def change(msg):  # type: ignore[no-untyped-def]
        if drop:
            del msg[name]
        else:
            msg[name] = bad
        return msg

    rewrite_with_one_message_changed(path, dst, topic, index, change)
    read_run(path)  # the unchanged log reads
    with pytest.raises(LogFormatError) as caught:
        read_run(dst)
    text = str(caught.value)
    assert (topic in text and repr(name) in text) if drop else (f"{topic} {name} " in text)
    assert "\n" not in text


def test_a_nan_written_into_a_run_log_is_refused_at_its_time(logged_run, tmp_path, capsys):
    """The writer spells NaN as null (JSON has no NaN): `hvsc report` names
    the channel, the field and the time, in one line, exit 2."""
    from hvsc.cli import main

    rows = logged_run[1].rows
    rows = dataclasses.replace(rows, diag=rows.diag.copy())  # the fixture's stay as they are
    rows.diag[17, D.lambda_] = np.nan
    path = tmp_path / "nan.mcap"
    with RunLogWriter(path, chunk_size=4096) as log:
        log.write_block(rows)
    assert main(["report", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert f"/allocation/forces lambda is null at t = {rows.t[17]:.6f} s" in err


def test_a_log_without_cycles_is_refused_as_such(tmp_path, capsys):
    """A run that stopped before its first cycle (a HIL start-up failure)
    leaves a log with its channels and no message on them: `hvsc report`
    says so in one line, exit 2 (before: "no field 't'" from the catch-all,
    exit 1). A foreign MCAP without the platform's state is no run log."""
    from mcap.writer import Writer

    from hvsc.cli import main

    empty = tmp_path / "empty.mcap"
    with RunLogWriter(empty) as log:
        log.add_metadata("scenario", {"json": "{}"})
    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 0, b'{"t": 0.0}', 0)
        w.finish()
    said = {}
    for path in (empty, foreign):
        assert main(["report", str(path), "--out", str(tmp_path / path.stem)]) == 2
        said[path.stem] = capsys.readouterr().err.strip()
        assert said[path.stem].count("\n") == 0 and str(path) in said[path.stem]
    assert said["empty"].endswith(
        "no messages on channel /platform/state (the run logged no cycle)"
    )
    assert said["foreign"].endswith("not a run log (no channel /platform/state)")
    assert not (tmp_path / "empty" / "metrics.json").exists()
