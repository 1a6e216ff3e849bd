"""Generate the drive's EDS (CiA 306) and the cyclic frames' DBC from
:mod:`hil.protocol`. The shipped files under ``hil/data/`` are these
outputs; ``python -m hil.device_files`` writes them anew and a test checks
that they are current.

The EDS is written here, not by canopen's ``export_eds`` (tried with
canopen 2.4.1 on the same objects): it writes PDOMapping as ``0x0``/``0x1``
where CiA 306 has a boolean ``0``/``1`` (our independent parser's check
fails on it), adds ``EdsVersion=4.2`` beside a given ``EDSVersion``, and
stamps the day it runs, so the shipped file could never be current.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil import protocol as p

DATA_DIR = Path(__file__).parent / "data"
EDS_NAME = "cylinder_drive.eds"
DBC_NAME = "cylinder_drives.dbc"

BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x1, 0x2, 0x3, 0x4
UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING = 0x5, 0x6, 0x7, 0x9

_Var = tuple[str, int, str, str, bool]  # name, data type, access, default, PDO-mappable


def _record(name: str, *values: tuple[str, int, str]) -> tuple[str, object]:
    """A CiA 408 record: sub 0 the number of entries, then PDO-mappable values."""
    subs: dict[int, _Var] = {0: ("Number of entries", UNSIGNED8, "ro", str(len(values)), False)}
    for k, (sub_name, dtype, access) in enumerate(values, start=1):
        subs[k] = (sub_name, dtype, access, "0", True)
    return name, subs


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
    0x1400: (
        "RPDO1 communication parameter",
        {
            0: ("Highest sub-index supported", UNSIGNED8, "ro", "2", False),
            1: ("COB-ID used by RPDO", UNSIGNED32, "rw", f"$NODEID+0x{p.RPDO1_BASE:X}", False),
            2: ("Transmission type", UNSIGNED8, "rw", "1", False),
        },
    ),
    0x1600: (
        "RPDO1 mapping parameter",
        {
            0: ("Number of mapped objects", UNSIGNED8, "rw", "2", False),
            1: ("Mapped object 1", UNSIGNED32, "rw", f"0x{p.RPDO1_MAPPING[0]:08X}", False),
            2: ("Mapped object 2", UNSIGNED32, "rw", f"0x{p.RPDO1_MAPPING[1]:08X}", False),
        },
    ),
    0x1800: (
        "TPDO1 communication parameter",
        {
            0: ("Highest sub-index supported", UNSIGNED8, "ro", "2", False),
            1: ("COB-ID used by TPDO", UNSIGNED32, "rw", f"$NODEID+0x{p.TPDO1_BASE:X}", False),
            2: ("Transmission type", UNSIGNED8, "rw", "1", False),
        },
    ),
    0x1801: (
        "TPDO2 communication parameter",
        {
            0: ("Highest sub-index supported", UNSIGNED8, "ro", "2", False),
            1: ("COB-ID used by TPDO", UNSIGNED32, "rw", f"$NODEID+0x{p.TPDO2_BASE:X}", False),
            2: ("Transmission type", UNSIGNED8, "rw", "1", False),
        },
    ),
    0x1A00: (
        "TPDO1 mapping parameter",
        {
            0: ("Number of mapped objects", UNSIGNED8, "rw", "3", False),
            1: ("Mapped object 1", UNSIGNED32, "rw", f"0x{p.TPDO1_MAPPING[0]:08X}", False),
            2: ("Mapped object 2", UNSIGNED32, "rw", f"0x{p.TPDO1_MAPPING[1]:08X}", False),
            3: ("Mapped object 3", UNSIGNED32, "rw", f"0x{p.TPDO1_MAPPING[2]:08X}", False),
        },
    ),
    0x1A01: (
        "TPDO2 mapping parameter",
        {
            0: ("Number of mapped objects", UNSIGNED8, "rw", "2", False),
            1: ("Mapped object 1", UNSIGNED32, "rw", f"0x{p.TPDO2_MAPPING[0]:08X}", False),
            2: ("Mapped object 2", UNSIGNED32, "rw", f"0x{p.TPDO2_MAPPING[1]:08X}", False),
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
    0x6381: _record(
        "Pressure actual value",
        ("Pressure A (1 kPa)", INTEGER16, "ro"),
        ("Pressure B (1 kPa)", INTEGER16, "ro"),
    ),
    0x6500: _record("Velocity setpoint", ("Setpoint (1 um/s)", INTEGER32, "rw")),
    0x6501: _record("Velocity actual value", ("Actual value (1 um/s)", INTEGER32, "ro")),
    0x6601: _record("Axis position actual value", ("Actual value (1 um)", INTEGER32, "ro")),
}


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


def eds_text() -> str:
    mandatory = [i for i in (0x1000, 0x1001, 0x1018) if i in _OBJECTS]
    optional = [i for i in _OBJECTS if i < 0x2000 and i not in mandatory]
    manufacturer = [i for i in _OBJECTS if 0x2000 <= i < 0x6000]
    profile = [i for i in _OBJECTS if i >= 0x6000]
    out = [
        "[FileInfo]",
        "FileName=cylinder_drive.eds",
        "FileVersion=1",
        "FileRevision=0",
        "EDSVersion=4.0",
        "Description=hvsc emulated servo-valve cylinder drive (CiA 408 style)",
        "CreatedBy=hvsc",
        "",
        "[DeviceInfo]",
        "VendorName=hvsc",
        "VendorNumber=0x00000000",
        "ProductName=hvsc cylinder drive",
        "ProductNumber=0x00000408",
        "RevisionNumber=0x00010000",
        "BaudRate_1000=1",
        "SimpleBootUpSlave=1",
        "SimpleBootUpMaster=0",
        "Granularity=8",
        "DynamicChannelsSupported=0",
        "GroupMessaging=0",
        "NrOfRXPDO=1",
        "NrOfTXPDO=2",
        "LSS_Supported=0",
        "",
        "[Comments]",
        "Lines=1",
        "Line1=Generated by hil/device_files.py from hil/protocol.py; do not edit.",
        "",
        "[DummyUsage]",
        "Dummy0001=0",
        "Dummy0002=0",
        "Dummy0003=0",
        "Dummy0004=0",
        "Dummy0005=0",
        "Dummy0006=0",
        "Dummy0007=0",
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
    for idx in sorted(_OBJECTS):
        name, body = _OBJECTS[idx]
        out.append(f"[{idx:04X}]")
        if isinstance(body, dict):
            array = idx == 0x1016
            kind = "0x8" if array else "0x9"
            out += [f"ParameterName={name}", f"ObjectType={kind}", f"SubNumber={len(body)}", ""]
            for sub, var in body.items():
                out.append(f"[{idx:04X}sub{sub}]")
                out += _var_lines(var[0], var)
                out.append("")
        else:
            out += _var_lines(name, body)  # type: ignore[arg-type,unused-ignore]
            out.append("")
    return "\n".join(out)


def _signal(name: str, start: int, length: int, scale: float = 1.0, **kw: Any) -> Any:
    """A cantools signal with a linear scale (and value names, ``choices``)."""
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    choices = kw.pop("choices", None)
    conv = BaseConversion.factory(scale=scale, offset=0, choices=choices, is_float=False)
    return Signal(name, start, length, conversion=conv, **kw)


def _rpdo1(n: int) -> Any:
    """Controller -> drive n: control word and spool setpoint."""
    from cantools.database.can import Message

    drive = [f"Drive{n}"]
    spool = _signal("SpoolSetpoint", 16, 16, 1 / p.SPOOL_FULL_SCALE, is_signed=True,
                    minimum=-2.0, maximum=2.0, receivers=drive)  # fmt: skip
    control = _signal("ControlWord", 0, 16, is_signed=False, receivers=drive)
    return Message(frame_id=p.RPDO1_BASE + n, name=f"RPDO1_Drive{n}", length=4,
                   senders=["Controller"], signals=[control, spool])  # fmt: skip


def _tpdo1(n: int) -> Any:
    """Drive n -> controller: state, setpoint timeout, position, spool."""
    from cantools.database.can import Message

    to = ["Controller"]
    signals = [
        _signal("DeviceState", 0, 3, is_signed=False, choices=dict(p.STATE_NAMES), receivers=to),
        _signal("SetpointTimeout", 4, 1, is_signed=False, receivers=to),
        _signal(
            "PositionActual", 16, 32, p.POSITION_UNIT_M, is_signed=True, unit="m", receivers=to
        ),
        _signal("SpoolActual", 48, 16, 1 / p.SPOOL_FULL_SCALE, is_signed=True, receivers=to),
    ]
    return Message(frame_id=p.TPDO1_BASE + n, name=f"TPDO1_Drive{n}", length=8,
                   senders=[f"Drive{n}"], signals=signals)  # fmt: skip


def _tpdo2(n: int) -> Any:
    """Drive n -> controller: the two chamber pressures."""
    from cantools.database.can import Message

    signals = [
        _signal(
            f"Pressure{side}",
            start,
            16,
            p.PRESSURE_UNIT_PA,
            is_signed=True,
            unit="Pa",
            receivers=["Controller"],
        )  # fmt: skip
        for side, start in (("A", 0), ("B", 16))
    ]
    return Message(frame_id=p.TPDO2_BASE + n, name=f"TPDO2_Drive{n}", length=4,
                   senders=[f"Drive{n}"], signals=signals)  # fmt: skip


def dbc_text(n_nodes: int = 4) -> str:
    """DBC of the cyclic frames, physical values in SI units."""
    import cantools.database as cdb
    from cantools.database.can import Message

    msgs = [Message(frame_id=p.SYNC_ID, name="SYNC", length=0, signals=[], senders=["Controller"])]
    for n in range(1, n_nodes + 1):
        msgs += [_rpdo1(n), _tpdo1(n), _tpdo2(n)]
    msgs += _nmt_frames(Message, _signal, n_nodes)
    nodes = [cdb.can.Node("Controller")] + [
        cdb.can.Node(f"Drive{n}") for n in range(1, n_nodes + 1)
    ]
    db = cdb.can.Database(messages=msgs, nodes=nodes)
    return str(db.as_dbc_string()).replace("\r\n", "\n")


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
    """NMT (0x000), and per drive its heartbeat (0x700 + n) and EMCY (0x080 + n)."""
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
        )
    ]
    for n in range(1, n_nodes + 1):
        drive = f"Drive{n}"
        msgs.append(
            message(
                frame_id=p.HEARTBEAT_BASE + n,
                name=f"Heartbeat_Drive{n}",
                length=1,
                senders=[drive],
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
    directory.mkdir(parents=True, exist_ok=True)
    eds, dbc = directory / EDS_NAME, directory / DBC_NAME
    eds.write_text(eds_text())
    dbc.write_text(dbc_text())
    return [eds, dbc]


if __name__ == "__main__":
    for path in write_files():
        print(f"wrote {path}")
