"""Generate the drive's EDS (CiA 306) and the bus's DBC from
:mod:`hil.protocol`. The shipped files under ``hil/data/`` are these
outputs; ``python -m hil.device_files [--out DIR]`` writes them anew
(atomically: a full disk leaves each file old or whole) and a test checks
that they are current.

Both come from one table, :data:`PDOS`: each PDO's fields name the object
they carry (index, sub-index, scale, unit); bit lengths and signedness are
read from the protocol's packing structs, so the EDS mapping entries, the
DBC signals and the packer cannot drift apart (a field list that does not
match its struct is an error at generation).

Pressure: CiA 408 has one pressure actual value, 0x6381, a record whose
sub-index 1 is the value and sub-index 2 its SI unit (CiA 303-2 coding:
prefix in byte 3, unit in byte 2, so kPa is 0x03220000). It carries port
A's pressure. Where the profile puts a second port pressure was not found
in the sources searched (CiA 408's public summaries, valve manuals), so
port B's sits in the manufacturer range, 0x2381, with the same layout.

The EDS is written here, not by canopen's ``export_eds`` (tried with
canopen 2.4.1 on the same objects): it writes PDOMapping as ``0x0``/``0x1``
where CiA 306 has a boolean ``0``/``1`` (our independent parser's check
fails on it), adds ``EdsVersion=4.2`` beside a given ``EDSVersion``, and
stamps the day it runs, so the shipped file could never be current.
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from engine.hil_params import HilParams
from engine.outputs import (
    OutputError,
    WriteError,
    one_line,
    prepare_out,
    print_error,
    write_text_atomic,
)
from hil import protocol as p

DATA_DIR = Path(__file__).parent / "data"
EDS_NAME = "cylinder_drive.eds"
DBC_NAME = "cylinder_drives.dbc"
EDS_FD_NAME = "cylinder_drive_fd.eds"
DBC_FD_NAME = "cylinder_drives_fd.dbc"
"""The same drive and bus with the CAN FD mapping (``[hil] bus = "fd"``, docs/can_fd.md)."""

BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x1, 0x2, 0x3, 0x4
UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING = 0x5, 0x6, 0x7, 0x9
MASTER_NODE_ID = p.MASTER_NODE_ID
# CiA 306 dates (mm-dd-yyyy) and times (hh:mm AM/PM): fixed, so that the file
# is reproducible; bump EDS_MODIFIED with a change of the object dictionary.
EDS_CREATED = ("12-01-2026", "09:00AM")
EDS_MODIFIED = ("12-17-2026", "09:00AM")

_Var = tuple[str, int, str, str, bool]  # name, data type, access, default, PDO-mappable

#: CiA 303-2 SI unit of the pressure values: prefix 10^3 (byte 3), pascal 0x22 (byte 2).
SI_UNIT_KPA = 0x03220000
PRESSURE_B_INDEX = 0x2381


@dataclass(frozen=True)
class Bits:
    """Named bits of a word (DBC signals of their own, with value names)."""

    name: str
    start: int
    length: int
    choices: dict[int, str]


@dataclass(frozen=True)
class PdoField:
    """One mapped object of a PDO: its DBC signal, its object, its scaling."""

    signal: str
    index: int
    sub: int
    scale: float = 1.0
    """SI units per count."""
    unit: str = ""
    bits: tuple[Bits, ...] = ()
    """A word is written as these bit fields instead of one number."""


@dataclass(frozen=True)
class Pdo:
    name: str
    cob_base: int
    layout: struct.Struct
    comm_index: int
    map_index: int
    to_drive: bool
    fields: tuple[PdoField, ...] = field(default_factory=tuple)
    per_node: bool = True
    """The COB-ID is ``cob_base`` + node id (else ``cob_base`` for every node)."""
    fd: bool = False
    """A CAN FD frame (with the bit-rate switch)."""

    def widths(self) -> list[tuple[int, bool]]:
        """(bits, signed) of each packed field, read from the packing struct."""
        codes = [c for c in self.layout.format if c.isalpha()]
        out = [(8 * struct.calcsize("<" + c), c.islower()) for c in codes]
        if len(out) != len(self.fields):
            raise ValueError(
                f"{self.name}: {len(self.fields)} mapped objects for the {len(out)} fields "
                f"of its struct {self.layout.format!r} (hil/device_files.py PDOS)"
            )
        return out

    def entries(self) -> list[int]:
        """CiA 301 mapping entries: index << 16 | sub-index << 8 | bit length."""
        return [f.index << 16 | f.sub << 8 | bits for f, (bits, _) in zip(
            self.fields, self.widths(), strict=True)]  # fmt: skip


def _bit(mask: int) -> int:
    """Position of a one-bit mask."""
    return mask.bit_length() - 1


CONTROL_BITS = (
    Bits("Enable", _bit(p.CW_ENABLE), 1, {0: "Off", 1: "Enable"}),
    Bits("Active", _bit(p.CW_ACTIVE), 1, {0: "Hold", 1: "FollowSetpoint"}),
    Bits("ResetFault", _bit(p.CW_RESET_FAULT), 1, {0: "No", 1: "ResetFault"}),
)
STATUS_BITS = (
    Bits("DeviceState", 0, p.SW_STATE_MASK.bit_length(), dict(p.STATE_NAMES)),
    Bits("SetpointTimeout", _bit(p.SW_SETPOINT_TIMEOUT), 1, {0: "No", 1: "TimedOut"}),
)
PDOS = (
    Pdo("RPDO1", p.RPDO1_BASE, p.RPDO1, 0x1400, 0x1600, True, (
        PdoField("ControlWord", 0x6040, 0, bits=CONTROL_BITS),
        PdoField("SpoolSetpoint", 0x6300, 1, 1 / p.SPOOL_FULL_SCALE),
    )),
    Pdo("TPDO1", p.TPDO1_BASE, p.TPDO1, 0x1800, 0x1A00, False, (
        PdoField("StatusWord", 0x6041, 0, bits=STATUS_BITS),
        PdoField("PositionActual", 0x6601, 1, p.POSITION_UNIT_M, "m"),
        PdoField("SpoolActual", 0x6301, 1, 1 / p.SPOOL_FULL_SCALE),
    )),
    Pdo("TPDO2", p.TPDO2_BASE, p.TPDO2, 0x1801, 0x1A01, False, (
        PdoField("PressureA", 0x6381, 1, p.PRESSURE_UNIT_PA, "Pa"),
        PdoField("PressureB", PRESSURE_B_INDEX, 1, p.PRESSURE_UNIT_PA, "Pa"),
    )),
)  # fmt: skip


def _record(name: str, *values: tuple[str, int, str]) -> tuple[str, object]:
    """A CiA 408 record: sub 0 the number of entries, then PDO-mappable values."""
    subs: dict[int, _Var] = {0: ("Number of entries", UNSIGNED8, "ro", str(len(values)), False)}
    for k, (sub_name, dtype, access) in enumerate(values, start=1):
        subs[k] = (sub_name, dtype, access, "0", True)
    return name, subs


def _pressure_record(port: str) -> dict[int, _Var]:
    """CiA 408's layout of 0x6381: the value (1 kPa), then its SI unit."""
    return {
        0: ("Highest sub-index supported", UNSIGNED8, "ro", "2", False),
        1: (f"Actual value {port} (1 kPa)", INTEGER16, "ro", "0", True),
        2: ("SI unit", UNSIGNED32, "const", f"0x{SI_UNIT_KPA:08X}", False),
    }


def _pdo_objects(pdo: Pdo) -> dict[int, tuple[str, object]]:
    """A PDO's communication and mapping parameters, from the table."""
    kind = "RPDO" if pdo.to_drive else "TPDO"
    number = pdo.name.removeprefix(kind)
    maps: dict[int, _Var] = {0: ("Number of mapped objects", UNSIGNED8, "rw",
                                 str(len(pdo.fields)), False)}  # fmt: skip
    for k, entry in enumerate(pdo.entries(), start=1):
        maps[k] = (f"Mapped object {k}", UNSIGNED32, "rw", f"0x{entry:08X}", False)
    cob = f"$NODEID+0x{pdo.cob_base:X}" if pdo.per_node else f"0x{pdo.cob_base:08X}"
    comm = {
        0: ("Highest sub-index supported", UNSIGNED8, "ro", "2", False),
        1: (f"COB-ID used by {kind}", UNSIGNED32, "rw", cob, False),
        2: ("Transmission type", UNSIGNED8, "rw", "1", False),
    }
    return {
        pdo.comm_index: (f"{kind}{number} communication parameter", comm),
        pdo.map_index: (f"{kind}{number} mapping parameter", maps),
    }


def _dummy(code: int) -> PdoField:
    """A CiA 301 dummy mapping entry (bytes of the frame this drive skips)."""
    return PdoField("", code, 0)


#: The CAN FD mapping (``[hil] bus = "fd"``, docs/can_fd.md): one TPDO per
#: drive, the four setpoints in one frame (drive 1's mapping shown: its own
#: slot, dummies over the others'; the master writes each drive's own,
#: protocol.setpoints_fd_mapping), both closed by an E2E counter and CRC.
PDOS_FD = (
    Pdo("RPDO1", p.SETPOINTS_FD_ID, p.SETPOINTS_FD, 0x1400, 0x1600, True, (
        PdoField("ControlWord", 0x6040, 0, bits=CONTROL_BITS),
        PdoField("SpoolSetpoint", 0x6300, 1, 1 / p.SPOOL_FULL_SCALE),
        *(_dummy(c) for _ in range(p.FD_NODES - 1)
          for c in (p.DUMMY_UNSIGNED16, p.DUMMY_INTEGER16)),
        PdoField("E2ECounter", p.E2E_COUNTER_SETPOINTS, 0),
        _dummy(p.DUMMY_UNSIGNED8),
        PdoField("E2ECrc", p.E2E_CRC_SETPOINTS, 0),
    ), per_node=False, fd=True),
    Pdo("TPDO1", p.TPDO_FD_BASE, p.TPDO_FD, 0x1800, 0x1A00, False, (
        PdoField("StatusWord", 0x6041, 0, bits=STATUS_BITS),
        PdoField("PositionActual", 0x6601, 1, p.POSITION_UNIT_M, "m"),
        PdoField("SpoolActual", 0x6301, 1, 1 / p.SPOOL_FULL_SCALE),
        PdoField("PressureA", 0x6381, 1, p.PRESSURE_UNIT_PA, "Pa"),
        PdoField("PressureB", PRESSURE_B_INDEX, 1, p.PRESSURE_UNIT_PA, "Pa"),
        PdoField("E2ECounter", p.E2E_COUNTER_TPDO, 0),
        _dummy(p.DUMMY_UNSIGNED8),
        PdoField("E2ECrc", p.E2E_CRC_TPDO, 0),
    ), fd=True),
)  # fmt: skip

_E2E_OBJECTS: dict[int, tuple[str, object]] = {
    p.E2E_COUNTER_TPDO: ("E2E counter TPDO", ("E2E counter TPDO", UNSIGNED8, "ro", "0", True)),
    p.E2E_CRC_TPDO: ("E2E CRC TPDO", ("E2E CRC TPDO", UNSIGNED16, "ro", "0", True)),
    p.E2E_COUNTER_SETPOINTS: (
        "E2E counter setpoints",
        ("E2E counter setpoints", UNSIGNED8, "rw", "0", True),
    ),
    p.E2E_CRC_SETPOINTS: ("E2E CRC setpoints", ("E2E CRC setpoints", UNSIGNED16, "rw", "0", True)),
}

# index -> (name, object type, {sub: var} or var)
_OBJECTS: dict[int, tuple[str, object]] = {
    0x1000: ("Device type", ("Device type", UNSIGNED32, "ro", f"0x{p.DEVICE_TYPE:08X}", False)),
    0x1001: ("Error register", ("Error register", UNSIGNED8, "ro", "0", True)),
    0x1008: (
        "Manufacturer device name",
        ("Manufacturer device name", VISIBLE_STRING, "const", "hvsc cylinder drive", False),
    ),
    0x1005: ("COB-ID SYNC", ("COB-ID SYNC", UNSIGNED32, "rw", f"0x{p.SYNC_ID:08X}", False)),
    0x1014: ("COB-ID EMCY", ("COB-ID EMCY", UNSIGNED32, "rw", f"$NODEID+0x{p.EMCY_BASE:X}", False)),
    # Off until the master configures it (its node id and consumer time).
    0x1016: (
        "Consumer heartbeat time",
        {
            0: ("Number of entries", UNSIGNED8, "ro", "1", False),
            1: ("Consumer heartbeat time 1", UNSIGNED32, "rw", "0x00000000", False),
        },
    ),
    0x1017: (
        "Producer heartbeat time",
        ("Producer heartbeat time", UNSIGNED16, "rw", "100", False),
    ),
    0x1018: (
        "Identity object",
        {
            0: ("Number of entries", UNSIGNED8, "ro", "4", False),
            1: ("Vendor-ID", UNSIGNED32, "ro", "0x00000000", False),
            2: ("Product code", UNSIGNED32, "ro", "0x00000408", False),
            3: ("Revision number", UNSIGNED32, "ro", "0x00010000", False),
            4: ("Serial number", UNSIGNED32, "ro", "0x00000000", False),
        },
    ),
    0x2000: ("Setpoint timeout ms", ("Setpoint timeout ms", UNSIGNED16, "rw", "20", False)),
    0x2001: (
        "Malformed frames received",
        ("Malformed frames received", UNSIGNED32, "ro", "0", False),
    ),
    p.FAULT_REACTION_INDEX: (
        "Fault reaction",
        ("Fault reaction", UNSIGNED8, "ro", str(p.FAULT_REACTION_FLOAT), False),
    ),
    0x6040: ("Control word", ("Control word", UNSIGNED16, "rw", "0", True)),
    0x6041: ("Status word", ("Status word", UNSIGNED16, "ro", "0", True)),
    0x6042: ("Device mode", ("Device mode", INTEGER8, "rw", "1", False)),
    0x6043: ("Control mode", ("Control mode", INTEGER8, "rw", "1", False)),
    # CiA 408 defines these as records: sub-index 0 the number of entries,
    # then the value(s); a profile-aware master reads the PDO mapping so.
    0x6300: _record("Spool position setpoint", ("Setpoint (16384 is 100 %)", INTEGER16, "rw")),
    0x6301: _record(
        "Spool position actual value", ("Actual value (16384 is 100 %)", INTEGER16, "ro")
    ),
    0x6381: ("Pressure actual value", _pressure_record("port A")),
    PRESSURE_B_INDEX: ("Pressure B actual value", _pressure_record("port B")),
    0x6500: _record("Velocity setpoint", ("Setpoint (1 um/s)", INTEGER32, "rw")),
    0x6501: _record("Velocity actual value", ("Actual value (1 um/s)", INTEGER32, "ro")),
    0x6601: _record("Axis position actual value", ("Actual value (1 um)", INTEGER32, "ro")),
}
_OBJECTS_FD = dict(_OBJECTS)
for _pdo in PDOS:
    _OBJECTS.update(_pdo_objects(_pdo))
# The FD drive keeps TPDO2's parameters (the master switches it off: COB-ID bit 31).
_OBJECTS_FD.update(_E2E_OBJECTS)
# The dummy objects its mapping uses (CiA 301 7.4.7.1): data type entries that
# are mappable, so that a tool finds the object of every mapping entry.
for _code, _name in (
    (INTEGER16, "INTEGER16"),
    (UNSIGNED8, "UNSIGNED8"),
    (UNSIGNED16, "UNSIGNED16"),
):
    _OBJECTS_FD[_code] = (_name, (_name, _code, "ro", "0", True))
for _pdo in (*PDOS_FD, PDOS[2]):
    _OBJECTS_FD.update(_pdo_objects(_pdo))


def _var_lines(name: str, var: _Var) -> list[str]:
    _, dtype, access, default, pdo = var
    return [
        f"ParameterName={name}",
        "ObjectType=0x7",
        f"DataType=0x{dtype:04X}",
        f"AccessType={access}",
        f"DefaultValue={default}",
        f"PDOMapping={int(pdo)}",
    ]


def eds_text(fd: bool = False) -> str:
    """The drive's EDS (``fd``: with the CAN FD mapping, :data:`PDOS_FD`)."""
    objects = _OBJECTS_FD if fd else _OBJECTS
    pdos = PDOS_FD if fd else PDOS
    mandatory = [i for i in (0x1000, 0x1001, 0x1018) if i in objects]
    optional = [i for i in objects if 0x1000 <= i < 0x2000 and i not in mandatory]
    manufacturer = [i for i in objects if 0x2000 <= i < 0x6000]
    profile = [i for i in objects if i >= 0x6000]
    used = {f.index for pdo in pdos for f in pdo.fields if f.index < 0x1000}
    out = [
        "[FileInfo]",
        f"FileName={EDS_FD_NAME if fd else EDS_NAME}",
        "FileVersion=1",
        "FileRevision=0",
        "EDSVersion=4.0",
        "Description=hvsc emulated servo-valve cylinder drive (CiA 408 style)",
        f"CreationTime={EDS_CREATED[1]}",
        f"CreationDate={EDS_CREATED[0]}",
        "CreatedBy=hvsc",
        f"ModificationTime={EDS_MODIFIED[1]}",
        f"ModificationDate={EDS_MODIFIED[0]}",
        "ModifiedBy=hvsc (hil/device_files.py)",
        "",
        "[DeviceInfo]",
        "VendorName=hvsc",
        "VendorNumber=0x00000000",
        "ProductName=hvsc cylinder drive",
        "ProductNumber=0x00000408",
        "RevisionNumber=0x00010000",
        "OrderCode=hvsc-cylinder-drive",
        # The emulated drive runs at any rate [hil] bitrate allows (10 kbit/s-1 Mbit/s).
        *(f"BaudRate_{k}=1" for k in (10, 20, 50, 125, 250, 500, 800, 1000)),
        "SimpleBootUpSlave=1",
        "SimpleBootUpMaster=0",
        "Granularity=8",
        "DynamicChannelsSupported=0",
        "GroupMessaging=0",
        f"NrOfRXPDO={sum(x.to_drive for x in pdos)}",
        f"NrOfTXPDO={sum(not x.to_drive for x in pdos)}",
        "LSS_Supported=0",
        "",
        "[Comments]",
        "Lines=1",
        "Line1=Generated by hil/device_files.py from hil/protocol.py; do not edit.",
        "",
        "[DummyUsage]",
        *(f"Dummy{k:04X}={int(k in used)}" for k in range(1, 8)),
        "",
    ]
    for title, group in (
        ("MandatoryObjects", mandatory),
        ("OptionalObjects", optional + profile),
        ("ManufacturerObjects", manufacturer),
    ):
        out.append(f"[{title}]")
        out.append(f"SupportedObjects={len(group)}")
        out += [f"{k + 1}=0x{idx:04X}" for k, idx in enumerate(group)]
        out.append("")
    for idx in sorted(objects):
        name, body = objects[idx]
        out.append(f"[{idx:04X}]")
        if isinstance(body, dict):
            array = idx == 0x1016
            kind = "0x8" if array else "0x9"
            out += [f"ParameterName={name}", f"ObjectType={kind}", f"SubNumber={len(body)}", ""]
            for sub, var in body.items():
                out.append(f"[{idx:04X}sub{sub:X}]")  # hex (CiA 306)
                out += _var_lines(var[0], var)
                out.append("")
        else:
            out += _var_lines(name, body)  # type: ignore[arg-type,unused-ignore]
            out.append("")
    return "\n".join(out)


def _signal(name: str, start: int, length: int, scale: float = 1.0, **kw: Any) -> Any:
    """A cantools signal with a linear scale (and value names, ``choices``)
    and the range its encoding can carry (minimum/maximum in physical units)."""
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    choices = kw.pop("choices", None)
    signed = kw.get("is_signed", False)
    lo, hi = (-(2 ** (length - 1)), 2 ** (length - 1) - 1) if signed else (0, 2**length - 1)
    kw.setdefault("minimum", lo * scale)
    kw.setdefault("maximum", hi * scale)
    conv = BaseConversion.factory(scale=scale, offset=0, choices=choices, is_float=False)
    return Signal(name, start, length, conversion=conv, **kw)


def _pdo_message(pdo: Pdo, n: int, cycle_ms: int) -> Any:
    """Drive n's frame of ``pdo``: one signal per mapped object (a word as
    its named bits), at the offsets the packing struct gives."""
    from cantools.database.can import Message

    drive = f"Drive{n}"
    to = [drive] if pdo.to_drive else ["Controller"]
    signals, offset = [], 0
    for f, (bits, signed) in zip(pdo.fields, pdo.widths(), strict=True):
        where = f"0x{f.index:04X}.{f.sub}"
        if f.index < 0x1000:  # a dummy entry: bytes no signal of this frame uses
            pass
        elif f.bits:
            signals += [_signal(b.name, offset + b.start, b.length, choices=b.choices,
                                receivers=to, comment=f"{f.signal} {where}")
                        for b in f.bits]  # fmt: skip
        else:
            signals.append(_signal(f.signal, offset, bits, f.scale, is_signed=signed,
                                   unit=f.unit, receivers=to, comment=where))  # fmt: skip
        offset += bits
    return Message(frame_id=pdo.cob_base + n, name=f"{pdo.name}_Drive{n}",
                   length=pdo.layout.size, senders=["Controller" if pdo.to_drive else drive],
                   signals=signals, cycle_time=cycle_ms, is_fd=pdo.fd)  # fmt: skip


def _setpoints_fd_message(pdo: Pdo, n_nodes: int, cycle_ms: int) -> Any:
    """The FD setpoint frame: every drive's slot (drive k's signals end in
    ``_Drive{k}``), then the E2E counter and CRC."""
    from cantools.database.can import Message

    own = pdo.fields[:2]
    widths = pdo.widths()
    signals, offset = [], 0
    for k in range(1, n_nodes + 1):
        to = [f"Drive{k}"]
        for f, (bits, signed) in zip(own, widths[:2], strict=True):
            where = f"0x{f.index:04X}.{f.sub}"
            if f.bits:
                signals += [_signal(f"{b.name}_Drive{k}", offset + b.start, b.length,
                                    choices=b.choices, receivers=to,
                                    comment=f"{f.signal} {where}") for b in f.bits]  # fmt: skip
            else:
                signals.append(_signal(f"{f.signal}_Drive{k}", offset, bits, f.scale,
                                       is_signed=signed, receivers=to, comment=where))  # fmt: skip
            offset += bits
    drives = [f"Drive{k}" for k in range(1, n_nodes + 1)]
    tail = list(zip(pdo.fields, widths, strict=True))[-3:]
    for f, (bits, _signed) in tail:
        if f.index >= 0x1000:
            signals.append(_signal(f.signal, offset, bits, receivers=drives,
                                   comment=f"0x{f.index:04X}.{f.sub}"))  # fmt: skip
        offset += bits
    return Message(frame_id=pdo.cob_base, name="Setpoints", length=pdo.layout.size,
                   senders=["Controller"], signals=signals, cycle_time=cycle_ms,
                   is_fd=True)  # fmt: skip


#: Command specifiers of the expedited SDO transfers this master and the
#: drives use (CiA 301): byte 0 of a request (0x600 + n) or response (0x580 + n).
SDO_REQUEST_NAMES = {
    0x40: "Upload", 0x2F: "Download1Byte", 0x2B: "Download2Bytes", 0x27: "Download3Bytes",
    0x23: "Download4Bytes", 0x80: "Abort",
}  # fmt: skip
SDO_RESPONSE_NAMES = {
    0x4F: "Upload1Byte", 0x4B: "Upload2Bytes", 0x47: "Upload3Bytes", 0x43: "Upload4Bytes",
    0x60: "DownloadDone", 0x80: "Abort",
}  # fmt: skip


def _sdo_messages(n: int) -> list[Any]:
    """Drive n's SDO request and response: command, index, sub-index, data
    (an abort's data is its abort code)."""
    from cantools.database.can import Message

    drive = f"Drive{n}"
    out = []
    for base, name, sender, to, commands in (
        (p.SDO_RX_BASE, f"SDO_Request_Drive{n}", "Controller", drive, SDO_REQUEST_NAMES),
        (p.SDO_TX_BASE, f"SDO_Response_Drive{n}", drive, "Controller", SDO_RESPONSE_NAMES),
    ):
        signals = [
            _signal("Command", 0, 8, choices=commands, receivers=[to]),
            _signal("Index", 8, 16, receivers=[to]),
            _signal("SubIndex", 24, 8, receivers=[to]),
            _signal("Data", 32, 32, receivers=[to]),
        ]
        out.append(Message(frame_id=base + n, name=name, length=8, senders=[sender],
                           signals=signals))  # fmt: skip
    return out


def dbc_text(n_nodes: int = 4, fd: bool = False) -> str:
    """DBC of every frame of the protocol, physical values in SI units; the
    cyclic frames' GenMsgCycleTime is [hil] rate_hz's default period
    (``fd``: the CAN FD bus's, its PDOs as FD frames)."""
    import cantools.database as cdb
    from cantools.database.can import Message

    cycle_ms = round(1000.0 / HilParams().rate_hz)
    msgs = [Message(frame_id=p.SYNC_ID, name="SYNC", length=0, signals=[],
                    senders=["Controller"], cycle_time=cycle_ms)]  # fmt: skip
    if fd:
        msgs.append(_setpoints_fd_message(PDOS_FD[0], n_nodes, cycle_ms))
    for n in range(1, n_nodes + 1):
        msgs += [_pdo_message(pdo, n, cycle_ms) for pdo in (PDOS_FD[1:] if fd else PDOS)]
        msgs += _sdo_messages(n)
    msgs += _nmt_frames(Message, _signal, n_nodes)
    nodes = [cdb.can.Node("Controller")] + [
        cdb.can.Node(f"Drive{n}") for n in range(1, n_nodes + 1)
    ]
    db = cdb.can.Database(messages=msgs, nodes=nodes, dbc_specifics=_fd_bus() if fd else None)
    return str(db.as_dbc_string()).replace("\r\n", "\n")


def _fd_bus() -> Any:
    """DBC attributes of a CAN FD bus (``BusType "CAN FD"``): cantools then
    writes each FD message's ``VFrameFormat`` (``StandardCAN_FD``)."""
    from collections import OrderedDict

    from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
    from cantools.database.can.formats.dbc.dbc_attribute_definition import (
        DbcAttributeDefinition,
    )
    from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics

    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    return DbcSpecifics(
        attributes=OrderedDict(BusType=DbcAttribute("CAN FD", bus_type)),
        attribute_definitions=OrderedDict(BusType=bus_type),
    )


EMCY_NAMES = {
    p.EMCY_RESET: "NoError",
    p.EMCY_SETPOINT_TIMEOUT: "SetpointTimeout",
    p.EMCY_OVER_PRESSURE: "OverPressure",
    p.EMCY_END_STOP: "EndStop",
    0xFF00: "DriveFault",
}
NMT_COMMAND_NAMES = {
    p.NMT_START: "Start",
    p.NMT_STOP: "Stop",
    p.NMT_PRE_OPERATIONAL: "EnterPreOperational",
    p.NMT_RESET_NODE: "ResetNode",
    p.NMT_RESET_COMMUNICATION: "ResetCommunication",
}


def _nmt_frames(message: Any, signal: Any, n_nodes: int) -> list[Any]:
    """NMT (0x000), the master's heartbeat (0x77F), and per drive its heartbeat
    (0x700 + n) and EMCY (0x080 + n)."""
    msgs = [
        message(
            frame_id=p.NMT_ID,
            name="NMT",
            length=2,
            senders=["Controller"],
            signals=[
                signal("Command", 0, 8, is_signed=False, choices=NMT_COMMAND_NAMES),
                signal("NodeId", 8, 8, is_signed=False, choices={0: "AllNodes"}),
            ],
        ),
        message(
            frame_id=p.HEARTBEAT_BASE + p.MASTER_NODE_ID,
            name="Heartbeat_Controller",
            length=1,
            senders=["Controller"],
            cycle_time=p.MASTER_HEARTBEAT_MS,
            signals=[
                signal("NmtState", 0, 7, is_signed=False, choices=dict(p.NMT_STATE_NAMES)),
            ],
        ),
    ]
    for n in range(1, n_nodes + 1):
        drive = f"Drive{n}"
        msgs.append(
            message(
                frame_id=p.HEARTBEAT_BASE + n,
                name=f"Heartbeat_Drive{n}",
                length=1,
                senders=[drive],
                cycle_time=p.HEARTBEAT_MS,
                signals=[
                    signal(
                        "NmtState",
                        0,
                        7,
                        is_signed=False,
                        choices=dict(p.NMT_STATE_NAMES),
                        receivers=["Controller"],
                    ),
                ],
            )  # fmt: skip
        )
        msgs.append(
            message(
                frame_id=p.EMCY_BASE + n,
                name=f"EMCY_Drive{n}",
                length=8,
                senders=[drive],
                signals=[
                    signal(
                        "ErrorCode",
                        0,
                        16,
                        is_signed=False,
                        choices=EMCY_NAMES,
                        receivers=["Controller"],
                    ),
                    signal("ErrorRegister", 16, 8, is_signed=False, receivers=["Controller"]),
                    signal("ManufacturerData", 24, 40, is_signed=False, receivers=["Controller"]),
                ],
            )  # fmt: skip
        )
    return msgs


def write_files(directory: Path = DATA_DIR) -> list[Path]:
    """Write the four files into ``directory`` (checked first: an OutputError
    naming it), each under a temporary name renamed over the old one, so a
    full disk leaves each file old or new, never half (engine.outputs). All
    four are tried; one WriteError names those the disk refused (the first in
    full, the others by name)."""
    prepare_out(directory, "--out")
    texts = {
        EDS_NAME: eds_text(),
        DBC_NAME: dbc_text(),
        EDS_FD_NAME: eds_text(fd=True),
        DBC_FD_NAME: dbc_text(fd=True),
    }
    written, refused = [], []
    for name, text in texts.items():
        try:
            write_text_atomic(directory / name, text)
            written.append(directory / name)
        except WriteError as exc:
            refused.append(exc)
    if refused:
        raise WriteError(one_line(*refused), refused[0].path)
    return written


PROG = "python -m hil.device_files"


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.device_files [--out DIR]``: 0 written, 2 a folder that
    cannot be written (nothing written), 1 a disk that refused a file."""
    import argparse

    ap = argparse.ArgumentParser(prog=PROG, description="Write the drive's EDS and the bus's DBC "
                                 "(classic and CAN FD) from hil.protocol.")  # fmt: skip
    ap.add_argument("--out", type=Path, default=DATA_DIR,
                    help=f"folder to write them to (default: {DATA_DIR})")  # fmt: skip
    args = ap.parse_args(argv)
    try:
        paths = write_files(args.out)
    except WriteError as exc:  # a full disk: a run of the tool that failed
        print_error(PROG, str(exc))
        return 1
    except OutputError as exc:  # the folder: bad input, before anything was written
        print_error(PROG, str(exc))
        return 2
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
