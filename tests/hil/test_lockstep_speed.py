"""The lockstep's fast paths change nothing: frame classification by table
against the protocol's own format and length rules, the inline packing
against clamp_int, and a whole run against the digests stored from main
(tools/hil_digest.py)."""

from __future__ import annotations

import importlib.util
import json
import struct
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import protocol as p
from hil.frames import Classifier

ROOT = Path(__file__).resolve().parents[2]


def reference_class(msg: SimpleNamespace, handlers: dict[int, object], fd: bool) -> str:
    """The classification as hil.frames wrote it before its table."""
    if not p.frame_format_ok(msg, fd):
        return "foreign"
    if msg.arbitration_id not in handlers:
        return "unknown"
    want = p.expected_dlc(msg.arbitration_id, fd)
    if want is not None and msg.dlc != want:
        return "malformed"
    return "handled"


IDS = st.one_of(
    st.sampled_from(
        [
            0,
            p.SYNC_ID,
            p.RPDO1_BASE,
            p.TPDO1_BASE + 1,
            p.TPDO2_BASE + 2,
            p.RPDO1_BASE + 3,
            p.SDO_TX_BASE + 4,
            p.HEARTBEAT_BASE + 1,
            p.EMCY_BASE + 2,
        ]  # fmt: skip
    ),
    st.integers(0, 0x7FF),
    st.integers(0, 0x1FFFFFFF),
)


@settings(max_examples=400, deadline=None)
@given(
    cid=IDS,
    dlc=st.integers(0, 64),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans(), st.booleans()),
    fd=st.booleans(),
)
def test_table_classification_matches_the_protocol_rules(cid, dlc, flags, fd):
    extended, remote, is_fd, error = flags
    msg = SimpleNamespace(arbitration_id=cid, dlc=dlc, data=bytes(min(dlc, 64)),
                          is_extended_id=extended, is_remote_frame=remote, is_fd=is_fd,
                          is_error_frame=error)  # fmt: skip
    handlers = {c: (lambda c_, d_: "handled") for c in range(0x800) if c % 3 != 1}
    assert Classifier(handlers, fd)(msg) == reference_class(msg, handlers, fd)


def test_a_handler_that_raises_makes_the_frame_malformed():
    def broken(cob_id: int, data: bytes) -> str:
        raise ValueError(data)

    msg = SimpleNamespace(arbitration_id=p.TPDO2_BASE + 1, dlc=4, data=b"\0\0\0\0",
                          is_extended_id=False, is_remote_frame=False, is_fd=False,
                          is_error_frame=False)  # fmt: skip
    assert Classifier({p.TPDO2_BASE + 1: broken})(msg) == "malformed"


FINITE = st.floats(-1e12, 1e12, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(sw=st.integers(0, 0xFFFF), x=FINITE, spool=FINITE, pa=FINITE, pb=FINITE)
def test_inline_packing_is_clamp_int(sw, x, spool, pa, pb):
    pos = p.clamp_int(x / p.POSITION_UNIT_M, -(2**31), 2**31 - 1)
    assert p.pack_tpdo1(sw, x, spool) == struct.pack("<Hih", sw, pos, p.encode_spool(spool))
    ref = [p.clamp_int(v / p.PRESSURE_UNIT_PA, -32768, 32767) for v in (pa, pb)]
    assert p.pack_tpdo2(pa, pb) == struct.pack("<hh", *ref)


@settings(max_examples=300, deadline=None)
@given(cw=st.integers(0, 0x3FFFF), spool=FINITE)
def test_inline_rpdo_packing_is_encode_spool(cw, spool):
    assert p.pack_rpdo1(cw, spool) == struct.pack("<Hh", cw & 0xFFFF, p.encode_spool(spool))


@settings(max_examples=300, deadline=None)
@given(t1=st.binary(min_size=8, max_size=8), t2=st.binary(min_size=4, max_size=4))
def test_inline_unpacking_is_the_named_tuples_of_the_mapping(t1, t2):
    sw, pos, sp = struct.unpack("<Hih", t1)
    got1 = p.unpack_tpdo1(t1)
    assert type(got1) is p.Tpdo1 and got1 == p.Tpdo1(sw, pos * 1e-6, p.decode_spool(sp))
    assert got1.status_word == sw and got1.spool == p.decode_spool(sp)
    pa, pb = struct.unpack("<hh", t2)
    got2 = p.unpack_tpdo2(t2)
    assert type(got2) is p.Tpdo2 and got2 == p.Tpdo2(pa * 1e3, pb * 1e3)
    cw, sp = struct.unpack("<Hh", t2)
    assert p.unpack_rpdo1(bytearray(t2)) == (cw, p.decode_spool(sp))


@pytest.mark.parametrize("v", [0.5, 1.5, 2.5, -0.5, -1.5, 40000.0, -40000.0, 32767.5, -32768.5])
def test_clamp_int_rounds_half_to_even_and_clamps(v):
    assert p.clamp_int(v, -32768, 32767) == int(max(-32768, min(32767, round(v))))


@pytest.mark.slow
def test_a_hostile_bus_run_is_bit_identical_to_main():
    """Rows, frames.log, the MCAP's frame and bus messages and hil.json of
    examples/hil_hostile_bus.toml against tests/hil/lockstep_digests.json
    (written on main before the speed-up). A change that is meant to change
    results rewrites the file: python tools/hil_digest.py --write FILE. The
    rows, floating point bit for bit, are compared only in the environment the
    file was written in (tools/hil_digest.py: EXACT_ONLY); elsewhere the test
    says so in a warning and compares the rest."""
    spec = importlib.util.spec_from_file_location("hil_digest", ROOT / "tools" / "hil_digest.py")
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    stored = json.loads((ROOT / "tests" / "hil" / "lockstep_digests.json").read_text())
    kinds, why = tool.compared(stored.get("environment"))
    if why:
        warnings.warn(why, stacklevel=1)
    got, want = tool.digests("hil_hostile_bus.toml"), stored["hil_hostile_bus.toml"]
    assert {k: got[k] for k in kinds} == {k: want[k] for k in kinds}


def _structure(o: object, seen: dict[int, int] | None = None) -> str:
    """Everything an object dictionary holds, as text (shared objects as references)."""
    seen = {} if seen is None else seen
    if isinstance(o, (int, float, str, bytes, bool, type(None))):
        return f"{type(o).__name__}{o!r}"
    if isinstance(o, (set, frozenset)):
        return f"set{sorted(o)!r}"
    if id(o) in seen:
        return f"<ref {seen[id(o)]}>"
    seen[id(o)] = len(seen)
    if isinstance(o, dict):
        return (
            "{"
            + ",".join(f"{_structure(k, seen)}:{_structure(v, seen)}" for k, v in o.items())
            + "}"
        )
    if isinstance(o, (list, tuple)):
        return f"{type(o).__name__}[" + ",".join(_structure(v, seen) for v in o) + "]"
    fields = getattr(o, "__dict__", None)
    return type(o).__name__ + (repr(o) if fields is None else _structure(fields, seen))


@settings(max_examples=20, deadline=None)
@given(node_id=st.integers(1, 127), fd=st.booleans())
def test_a_drives_object_dictionary_is_the_eds_parsed_for_it(node_id, fd):
    """hil.drive.object_dictionary (the file parsed once, a copy per drive)
    gives what canopen.import_od parses, and each drive its own."""
    import canopen

    from hil.device_files import DATA_DIR, EDS_FD_NAME, EDS_NAME
    from hil.drive import object_dictionary

    path = DATA_DIR / (EDS_FD_NAME if fd else EDS_NAME)
    first, second = object_dictionary(path, node_id), object_dictionary(path, node_id)
    assert _structure(first) == _structure(canopen.import_od(str(path), node_id))
    assert first is not second and first[0x1017] is not second[0x1017]
    first[0x1017].default = 12345  # one drive's copy changed: not the next one's
    assert object_dictionary(path, node_id)[0x1017].default != 12345


def test_an_eds_written_anew_is_parsed_anew(tmp_path):
    from hil.device_files import DATA_DIR, EDS_NAME
    from hil.drive import object_dictionary

    path = tmp_path / EDS_NAME
    text = (DATA_DIR / EDS_NAME).read_text()
    path.write_text(text)
    before = object_dictionary(path, 1).device_information.product_name
    path.write_text(text.replace(f"ProductName={before}", "ProductName=another drive"))
    assert object_dictionary(path, 1).device_information.product_name == "another drive"
