"""Our logs as Foxglove's TypeScript MCAP reader sees them.

Reviewers open the logs in Foxglove, whose reader is ``@mcap/core`` with the
WebAssembly decompressors of ``@mcap/support``; every other test reads them
with the Python ``mcap`` library, so a log that Python accepts and
TypeScript rejects, or decodes differently, would pass them all. Here both
read the same files (``tests/ts_mcap.py``: the same VIEW from each) and
must agree exactly, record for record, on the logs of a short ``hvsc run``,
a short lockstep ``hvsc hil`` and a cut log made whole by ``hvsc report
--recover``, through both TypeScript paths (``McapIndexedReader``: footer,
summary, indexes; ``McapStreamReader``: front to back, as a viewer reads a
file still arriving).

Damaged copies (cut, or a byte flipped, where hypothesis chooses) must not
make the readers disagree silently. What that means here, and why:

* stream path: what both read before either stopped is the same, record for
  record, and a cut file is never complete to TypeScript. Where it reads
  without error, it read what Python's reading reads (engine.mcap_log's
  read_run and recover_run read with this Python reader): the whole file
  alike, or, where both ran out of bytes, the same records and "not
  complete" (TypeScript raises nothing there, it waits for more bytes).
  Allowed: TypeScript stopping with an error (a reviewer sees it), and
  Python stopping at a check TypeScript does not make (text that is not
  UTF-8, which TypeScript reads with U+FFFD; a data-section CRC flipped from
  0) while TypeScript reads on: our tools then say the log ends there. Found
  on the way: the mcap library parsed a record by its fields, past a
  declared length made too short, and read the whole file where TypeScript
  kept to the length and waited without an error, having read nothing more;
  our reading now keeps records to their lengths
  (engine.mcap_log.LengthKeptStreamReader) and stops there too.
* indexed path: it must fail on a cut file (no footer), and where it reads
  without error, Python's messages are the first of its messages (all of
  them when Python read the whole file, with the same header, schemas,
  channels, statistics, metadata). Not asserted for a flip inside a
  MessageIndex record: the format gives those no CRC and McapIndexedReader
  finds messages through them, so a damaged one can lose messages unnoticed
  (seen: a flipped opcode made it skip the index as an unknown record, and
  one /scene/entities message with it). No writer can prevent that; the
  stream path, which does not use the indexes, is asserted there as
  everywhere.
* our own read_run of the damaged copy stops where Python's reader stops or
  before (it also stops at a payload that is not JSON), and the copy made
  whole by recover_run is read alike by both readers, both paths, with the
  messages Python's reader read from the damaged copy.
"""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from engine.mcap_log import CHANNELS, LogFormatError, read_run, recover_run
from engine.scene import ENTITIES, PLATFORM_TF, REFERENCE_TF, SCENE_CHANNELS, STRUCTURE
from hil.framelog import BUS_TOPIC, FRAMES_TOPIC

from ..ts_mcap import python_views, ts_views, unavailable

_WHY = unavailable()
if _WHY is not None and os.environ.get("CI"):  # CI installs it (make ts-mcap): it must run there
    raise RuntimeError(f"the TypeScript MCAP reader must run in CI: {_WHY}")
pytestmark = pytest.mark.skipif(_WHY is not None, reason=str(_WHY))

SCENE = [PLATFORM_TF, REFERENCE_TF, ENTITIES, STRUCTURE]
DECODE = ["/platform/state", "/allocation/forces", "/cylinder/2", *SCENE, FRAMES_TOPIC, BUS_TOPIC]
KINDS = ["run", "hil", "recovered", "rewritten"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """The logs of `hvsc run` and `hvsc hil` (0.3 s each), a cut copy of the
    first made whole by `hvsc report --recover`, and a whole copy rewritten
    by it (its summary repeats the channels). The reports keep their
    metrics and leave out their plots (seconds each): the log is written and
    closed before the report begins."""
    from hvsc import hil_cmd, run_cmd
    from hvsc.cli import main
    from hvsc.report import compute_metrics

    d = tmp_path_factory.mktemp("ts_mcap")
    (d / "short.toml").write_text("duration_s = 0.3\n")
    with pytest.MonkeyPatch.context() as mp:
        for module in (run_cmd, hil_cmd):
            mp.setattr(module, "write_report", lambda logs, out, *_: compute_metrics(logs[0]))
        run = ["run", str(d / "short.toml"), "--out", str(d / "run"), "--no-progress",
               "--no-margins"]  # fmt: skip
        assert main(run) == 0
        assert main(["hil", "--duration", "0.3", "--out", str(d / "hil"), "--no-progress"]) == 0
        data = (d / "run" / "run.mcap").read_bytes()
        cut = d / "cut.mcap"
        cut.write_bytes(data[: int(len(data) * 0.55)])
        recovered = d / "recovered.mcap"
        shutil.copy(cut, recovered)
        assert main(["report", "--recover", str(recovered), "--out", str(d / "report")]) == 0
        rewritten = d / "rewritten.mcap"
        rewritten.write_bytes(data)
        assert main(["report", "--recover", str(rewritten), "--out", str(d / "report2")]) == 0
    return {"run": d / "run" / "run.mcap", "hil": d / "hil" / "run.mcap",
            "recovered": recovered, "rewritten": rewritten, "cut": cut}  # fmt: skip


@pytest.fixture(scope="module")
def views(logs) -> dict[str, dict[str, Any]]:
    """Each log's VIEWs: {"ts": {"indexed", "stream"}, "py": {"indexed", "stream"}}."""
    names = [*KINDS, "cut"]
    ts = ts_views([logs[n] for n in names], decode=DECODE)
    return {n: {"ts": t, "py": python_views(logs[n], decode=DECODE)}
            for n, t in zip(names, ts, strict=True)}  # fmt: skip


def messages(view: dict[str, Any]) -> list[list[Any]]:
    return [r for r in view["records"] if r[0] == "message"]


def assert_same_view(ts: dict[str, Any], py: dict[str, Any]) -> None:
    """Key by key, so that a failure names what differs (each reader words
    its own errors)."""
    assert set(ts) == set(py)
    for key in set(ts) - {"error"}:
        assert ts[key] == py[key], key


@pytest.mark.parametrize("path", ["indexed", "stream"])
@pytest.mark.parametrize("kind", KINDS)
def test_typescript_and_python_read_the_same_log(views, kind, path):
    ts, py = views[kind]["ts"][path], views[kind]["py"][path]
    assert ts["ok"] and ts["complete"], ts["error"]
    assert_same_view(ts, py)


@pytest.mark.parametrize("kind", KINDS)
def test_what_typescript_reads_is_the_log_that_was_written(logs, views, kind):
    """Against what the writer wrote and our own reader decodes, not only
    against the other reader: LZ4 chunks, JSON everywhere, the statistics
    counting what is there, the messages in time order (the indexed path's
    log-time order is the stream's file order), the payloads decoded by
    JSON.parse equal to read_run's arrays, the scene's well-known schemas."""
    ts = views[kind]["ts"]["indexed"]
    assert messages(ts) == messages(views[kind]["ts"]["stream"])
    assert ts["compressions"] == ["lz4"]
    recovered = kind in ("recovered", "rewritten")
    assert ts["header"]["library"] == ("hvsc (recovered)" if recovered else "hvsc")
    if kind == "rewritten":  # the run's log again, every channel once
        run = views["run"]["ts"]["indexed"]
        assert ts["channels"] == run["channels"] and messages(ts) == messages(run)
    schema_name = {s["id"]: (s["name"], s["encoding"]) for s in ts["schemas"]}
    topics = {c["topic"]: schema_name[c["schema_id"]] for c in ts["channels"]}
    assert set(topics) >= set(CHANNELS) | set(SCENE_CHANNELS)
    for topic, schema in SCENE_CHANNELS.items():
        assert topics[topic] == (schema["title"], "jsonschema")
    assert {c["message_encoding"] for c in ts["channels"]} == {"json"}
    stats = ts["statistics"]
    counts = {cid: str(m["count"]) for cid, m in ts["messages"].items()}
    assert stats["channel_message_counts"] == counts
    assert int(stats["message_count"]) == ts["message_count"] == len(messages(ts))
    assert stats["chunk_count"] == ts["chunk_count"]
    times = [int(r[2]) for r in messages(ts)]
    assert times == sorted(times)
    assert (stats["message_start_time"], stats["message_end_time"]) == (str(times[0]),
                                                                      str(times[-1]))  # fmt: skip
    assert all(m["json_errors"] == 0 for m in ts["messages"].values())
    log = read_run(logs[kind])
    assert {m["name"]: m["metadata"] for m in ts["metadata"]} == log.metadata
    decoded = ts["decoded"]
    for topic in ("/platform/state", "/allocation/forces", "/cylinder/2"):
        for name, column in log.channels[topic].items():
            np.testing.assert_array_equal(np.array([m[name] for m in decoded[topic]]), column)
    for topic in SCENE:
        assert decoded[topic] == log.scene[topic], topic
    if kind == "hil":
        assert len(decoded[FRAMES_TOPIC]) > 1000 and decoded[BUS_TOPIC]
        assert {"hil", "hil_summary"} <= set(log.metadata)


def test_the_cut_log_is_incomplete_to_typescript_and_its_recovery_keeps_what_it_read(views):
    """Cut: the indexed reader refuses it (no footer), the stream reader reads
    Python's records and calls the file not complete; `--recover` keeps
    exactly those messages, and the recovered file is read whole."""
    cut = views["cut"]
    assert not cut["ts"]["indexed"]["ok"] and not cut["py"]["indexed"]["ok"]
    ts, py = cut["ts"]["stream"], cut["py"]["stream"]
    assert ts["ok"] and not ts["complete"] and not py["ok"]
    assert ts["records"] == py["records"] and messages(ts)
    assert messages(views["recovered"]["ts"]["indexed"]) == messages(ts)


def test_each_file_gets_decompressors_of_its_own(logs, tmp_path):
    """@foxglove/wasm-lz4 keeps one LZ4 context and does not reset it after a
    damaged frame: in one instance, every later chunk failed too. The reader
    script builds a fresh one per file and path, so a clean log read after a
    damaged one still reads whole."""
    data = bytearray(logs["run"].read_bytes())
    start, end = next(s for s in record_spans(bytes(data)) if s[0] == "Chunk")[1:]
    data[(start + end) // 2] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    clean, bad, again = ts_views([logs["run"], damaged, logs["run"]])
    assert not bad["stream"]["ok"] and not bad["indexed"]["ok"]
    assert again == clean and clean["stream"]["complete"] and clean["indexed"]["complete"]


# ------------------------------------------------------------ damaged copies

OPCODES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message",
           0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment",
           0x0A: "AttachmentIndex", 0x0B: "Statistics", 0x0C: "Metadata",
           0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}  # fmt: skip


def record_spans(data: bytes) -> list[tuple[str, int, int]]:
    """(kind, start, end) of each top-level record and of the two magics,
    by the specification's framing (opcode, u64 length), not by a reader."""
    spans, pos = [("Magic", 0, 8)], 8
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        spans.append((OPCODES.get(opcode, "Unknown"), pos, pos + 9 + length))
        pos += 9 + length
    return [*spans, ("Magic", len(data) - 8, len(data))]


@st.composite
def damages(draw, spans: list[tuple[str, int, int]]) -> tuple[str, str, int, int]:
    """(how, kind, offset, xor): a cut at offset, or a byte flipped there;
    the record kind first, so that the few summary and index records are
    hit as often as the chunks that fill the file."""
    kind = draw(st.sampled_from(sorted({k for k, _, _ in spans})))
    _, start, end = draw(st.sampled_from([s for s in spans if s[0] == kind]))
    at = draw(st.integers(start, end - 1))
    if draw(st.booleans()):
        return "cut", kind, at, 0
    return "flip", kind, at, draw(st.integers(1, 255))


def damaged_copy(data: bytes, how: str, at: int, xor: int) -> bytes:
    if how == "cut":
        return data[:at]
    out = bytearray(data)
    out[at] ^= xor
    return bytes(out)


def ran_out(py: dict[str, Any]) -> bool:
    """Python's reading stopped at the end of the file (a cut, or a length
    that points past the end), not at a check that failed."""
    return not py["ok"] and str(py["error"]).startswith(("EndOfFile", "error: unpack"))


def check_stream(ts: dict[str, Any], py: dict[str, Any], how: str) -> None:
    n = min(len(ts["records"]), len(py["records"]))
    assert ts["records"][:n] == py["records"][:n], "the readers read different records"
    if how == "cut":
        assert not ts["complete"], "a cut file read as complete"
    if not ts["ok"]:
        return  # TypeScript said no
    if py["ok"]:
        assert ts["complete"]
        assert_same_view(ts, py)
    elif ran_out(py):  # both ran out of bytes: to TypeScript the file is not complete
        assert not ts["complete"] and ts["records"] == py["records"]
    # else Python stopped at a check TypeScript does not make (text that is not
    # UTF-8, the data section's CRC): our tools say the log ends there


def check_indexed(ts: dict[str, Any], py: dict[str, Any], how: str, kind: str) -> None:
    if how == "cut":
        assert not ts["ok"], "a cut file read by the indexed reader"
    if not ts["ok"] or kind == "MessageIndex":
        return
    assert messages(ts)[: len(messages(py))] == messages(py), "different messages"
    if py["ok"]:
        assert messages(ts) == messages(py)
        for key in ("header", "schemas", "channels", "statistics", "metadata", "attachments"):
            assert ts[key] == py[key], key


@settings(max_examples=3, suppress_health_check=[HealthCheck.function_scoped_fixture],
          phases=[Phase.explicit, Phase.reuse, Phase.generate])  # fmt: skip
@given(data=st.data())
def test_damaged_copies_make_typescript_fail_or_agree_with_pythons_recovery(logs, tmp_path, data):
    """Five damaged copies of the run's or the HIL run's log at a time (one
    Node process reads them and their recovered copies); a failure names the
    damage, so examples are not shrunk (each costs seconds)."""
    kind = data.draw(st.sampled_from(["run", "hil"]), label="log")
    original = logs[kind].read_bytes()
    spans = record_spans(original)
    batch = data.draw(st.lists(damages(spans), min_size=5, max_size=5), label="damages")
    folder = tmp_path / f"x{len(list(tmp_path.iterdir()))}"
    folder.mkdir()
    damaged, recovered = [], []
    for i, (how, _, at, xor) in enumerate(batch):
        damaged.append(folder / f"{i}.mcap")
        damaged[-1].write_bytes(damaged_copy(original, how, at, xor))
        recovered.append(folder / f"{i}.recovered.mcap")
        shutil.copy(damaged[-1], recovered[-1])
    for p in recovered:
        recover_run(p)
    ts_all = ts_views([*damaged, *recovered])
    for i, (how, where, at, xor) in enumerate(batch):
        note = f"{how} in a {where} record at byte {at}" + (f", xor {xor:#04x}" if xor else "")
        ts, py = ts_all[i], python_views(damaged[i], paths=["stream"])["stream"]
        try:
            check_stream(ts["stream"], py, how)
            check_indexed(ts["indexed"], py, how, where)
            try:
                log = read_run(damaged[i])
            except LogFormatError:
                assert not py["channels"]
            else:  # it also stops at a payload that is not JSON, which the readers pass on,
                # and passes over a message of no channel it knows (seen: a summary
                # record's opcode flipped to Message's)
                ids = {str(c["id"]) for c in py["channels"]}
                known = sum(m["count"] for cid, m in py["messages"].items() if cid in ids)
                assert log.message_count <= known
                # A record outside the chunks changed: the data section's CRC
                # fails at its end, after every message; read whole, with a note.
                data_crc = not py["ok"] and "DataEnd" in str(py["error"])
                if data_crc:
                    assert any("data section fails its CRC" in n for n in log.notes), log.notes
                whole_read = (py["ok"] or data_crc) and log.message_count == known
                assert log.truncated or whole_read
                assert py["ok"] or log.truncated or data_crc
            whole, whole_py = ts_all[len(batch) + i], python_views(recovered[i])
            for path in ("indexed", "stream"):
                assert whole[path]["ok"] and whole[path]["complete"], whole[path]["error"]
                assert_same_view(whole[path], whole_py[path])
            assert messages(whole["stream"]) == messages(py)
        except AssertionError as exc:
            raise AssertionError(f"{note}: {exc}") from exc
