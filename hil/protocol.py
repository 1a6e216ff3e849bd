"""The CANopen interface of a cylinder drive: identifiers, objects, PDO
mapping and scaling (docs/model.md §6). The one source of truth from which the
EDS and the DBC are generated and the cyclic frames are packed.

Cyclic frames per control cycle (node id n = 1..4):

    SYNC    0x080        0 bytes                       controller -> all
    RPDO1   0x200 + n    4 bytes  control word  0x6040  UNSIGNED16
                                  spool setpoint 0x6300.1 INTEGER16, 16384 = 100 %
    TPDO1   0x180 + n    8 bytes  status word   0x6041  UNSIGNED16
                                  position actual 0x6601.1 INTEGER32, 1 um
                                  spool actual  0x6301.1 INTEGER16, 16384 = 100 %
    TPDO2   0x280 + n    4 bytes  pressure A    0x6381.1 INTEGER16, 1 kPa
                                  pressure B    0x2381.1 INTEGER16, 1 kPa

RPDO1 is synchronous (transmission type 1): the drive applies the last
setpoint it received at the next SYNC, then samples its sensors and sends
TPDO1 and TPDO2 (synchronous, type 1). Little-endian, as CANopen.
Heartbeat 0x700 + n, EMCY 0x080 + n, SDO 0x600 + n / 0x580 + n.

On a CAN FD bus (``[hil] bus = "fd"``) the cyclic PDOs are the FD frames of
the "CAN FD mapping" section below (docs/can_fd.md).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, NamedTuple

from engine.hil_params import HilParams
from hil.e2e import e2e_crc
from plant.sensors import MEAS

SYNC_ID = 0x080
NMT_ID = 0x000
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700

DEVICE_TYPE = 0x00010198  # CiA 408 (0x198 = 408), additional info: valve
SPOOL_FULL_SCALE = 16384  # 16384 = 100 %
POSITION_UNIT_M = 1e-6
PRESSURE_UNIT_PA = 1e3

# Control word (0x6040) bits, CiA 408 style device state machine.
CW_ENABLE = 0x0001  # DISABLED -> HOLD
CW_ACTIVE = 0x0002  # HOLD -> ACTIVE (follow the setpoint)
CW_RESET_FAULT = 0x0008  # FAULT -> DISABLED (edge)
# Status word (0x6041): device state in bits 0-2, setpoint timeout bit 4.
STATE_INIT, STATE_DISABLED, STATE_HOLD, STATE_ACTIVE, STATE_FAULT = 0, 1, 2, 3, 4
STATE_NAMES = {0: "INIT", 1: "DISABLED", 2: "HOLD", 3: "ACTIVE", 4: "FAULT"}
SW_STATE_MASK = 0x0007
SW_SETPOINT_TIMEOUT = 0x0010
SW_MASTER_LOST = 0x0020  # the master's heartbeat is missing (0x1016)
SW_SECOND_PRODUCER = 0x0040  # two setpoints in one SYNC period: another node sends RPDOs

# EMCY error codes (CiA 301 ranges; fluid-power specifics in the manufacturer range).
EMCY_OVER_PRESSURE = 0xFF01
EMCY_END_STOP = 0xFF02
EMCY_SETPOINT_TIMEOUT = 0x8250  # RPDO timeout (CiA 301)
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error (CiA 301)
EMCY_SECOND_PRODUCER = 0xFF03  # a second producer of the drive's setpoint RPDO
#: EMCY codes that report a drive's fail-safe hold, not a fault of the drive.
EMCY_WARNINGS = (EMCY_SETPOINT_TIMEOUT, EMCY_HEARTBEAT, EMCY_SECOND_PRODUCER)
EMCY_RESET = 0x0000
EMCY_INTERNAL = 0xFF00  # an internal drive fault (e.g. valve electronics)
EMCY_NAMES = {
    EMCY_OVER_PRESSURE: "over-pressure",
    EMCY_END_STOP: "end stop",
    EMCY_INTERNAL: "internal fault",
    EMCY_SETPOINT_TIMEOUT: "setpoint timeout",
    EMCY_HEARTBEAT: "master heartbeat lost",
    EMCY_SECOND_PRODUCER: "second setpoint producer",
}

# NMT (CiA 301): commands of the master's frame 0x000, and the node states a
# heartbeat reports.
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL = 0x01, 0x02, 0x80
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP_STATE = 0x00, 0x04, 0x05, 0x7F
NMT_STATE_NAMES = {0x00: "BOOTUP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

#: PDO mapping entries (CiA 301: index << 16 | subindex << 8 | bit length) of
#: the frames above, in frame order; the EDS defaults and what the master writes.
RPDO1_MAPPING = (0x60400010, 0x63000110)
TPDO1_MAPPING = (0x60410010, 0x66010120, 0x63010110)
# Pressure B is the manufacturer object 0x2381.1 (0x6381 sub 2 is the SI unit
# in CiA 408); hil.device_files.PDOS is the table these entries must equal.
TPDO2_MAPPING = (0x63810110, 0x23810110)
SYNCHRONOUS = 1
SETPOINT_DELAY_CYCLES = 1
"""Cycles a setpoint waits before it acts: a synchronous RPDO acts from the
next SYNC (CiA 301), in lockstep and in real time alike."""
"""PDO transmission type: acyclic synchronous, every SYNC (0x1400/0x18xx sub 2)."""


PDO_NOT_VALID = 0x80000000
"""Bit 31 of a PDO's COB-ID (0x14xx/0x18xx sub 1): the PDO does not exist (CiA 301)."""


def pdo_configuration(node_id: int, fd: bool = False) -> dict[tuple[int, int], tuple[int, int]]:
    """(index, subindex) -> (value, size in bytes) of a drive's PDO
    communication and mapping parameters, as the master writes them
    (``fd``: the CAN FD mapping; TPDO2 is switched off there)."""
    out: dict[tuple[int, int], tuple[int, int]] = {}
    pdos: tuple[tuple[int, int, int, tuple[int, ...]], ...]
    if fd:
        pdos = (
            (0x1400, 0x1600, SETPOINTS_FD_ID, setpoints_fd_mapping(node_id)),
            (0x1800, 0x1A00, TPDO_FD_BASE + node_id, TPDO_FD_MAPPING),
        )
    else:
        pdos = (
            (0x1400, 0x1600, RPDO1_BASE + node_id, RPDO1_MAPPING),
            (0x1800, 0x1A00, TPDO1_BASE + node_id, TPDO1_MAPPING),
            (0x1801, 0x1A01, TPDO2_BASE + node_id, TPDO2_MAPPING),
        )
    for comm, mapping, cob_id, entries in pdos:
        out[(comm, 1)] = (cob_id, 4)
        out[(comm, 2)] = (SYNCHRONOUS, 1)
        out[(mapping, 0)] = (len(entries), 1)
        for k, entry in enumerate(entries, start=1):
            out[(mapping, k)] = (entry, 4)
    if fd:
        out[(0x1801, 1)] = (PDO_NOT_VALID | (TPDO2_BASE + node_id), 4)
    return out


RPDO1 = struct.Struct("<Hh")
TPDO1 = struct.Struct("<Hih")
TPDO2 = struct.Struct("<hh")


def _dlc_table() -> dict[int, int]:
    table = {SYNC_ID: 0, NMT_ID: 2}
    sizes = {
        EMCY_BASE: 8,
        TPDO1_BASE: TPDO1.size,
        RPDO1_BASE: RPDO1.size,
        TPDO2_BASE: TPDO2.size,
        SDO_TX_BASE: 8,
        SDO_RX_BASE: 8,
        HEARTBEAT_BASE: 1,
    }
    for base, size in sizes.items():
        for node in range(1, 128):
            table.setdefault(base + node, size)
    return table


_EXPECTED_DLC = _dlc_table()


def _fd_dlc_table() -> dict[int, int]:
    table = dict(_EXPECTED_DLC)
    for node in range(1, 128):
        table[TPDO1_BASE + node] = 16
        del table[TPDO2_BASE + node], table[RPDO1_BASE + node]
    table[RPDO1_BASE] = 20
    return table


def expected_dlc(cob_id: int, fd: bool = False) -> int | None:
    """Payload length the protocol defines for an identifier (None: any/unknown);
    a table lookup (every received frame is checked against it)."""
    return (_EXPECTED_DLC_FD if fd else _EXPECTED_DLC).get(cob_id)


_EXPECTED_DLC_FD: dict[int, int] = {}  # filled below the FD mapping


def clamp_int(v: float, lo: int, hi: int) -> int:
    """``v`` rounded (half to even) and clamped to [lo, hi]; NaN and inf raise
    as ``round`` does. (Branches instead of max/min: every TPDO packs three.)"""
    r = round(v)
    return hi if r > hi else lo if r < lo else int(r)


def encode_spool(u: float) -> int:
    """Normalised spool command/position [-1, 1] -> INTEGER16 counts."""
    return clamp_int(u * SPOOL_FULL_SCALE, -32768, 32767)


def decode_spool(counts: int) -> float:
    return counts / SPOOL_FULL_SCALE


def pack_rpdo1(control_word: int, spool: float) -> bytes:
    sp = round(spool * SPOOL_FULL_SCALE)  # encode_spool, inline (four setpoints a cycle)
    sp = 32767 if sp > 32767 else -32768 if sp < -32768 else sp
    return RPDO1.pack(control_word & 0xFFFF, sp)


_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def pack_tpdo1(status_word: int, position_m: float, spool: float) -> bytes:
    # clamp_int and encode_spool, inline (four drives a SYNC)
    pos = round(position_m / POSITION_UNIT_M)
    pos = _INT32_MAX if pos > _INT32_MAX else _INT32_MIN if pos < _INT32_MIN else pos
    sp = round(spool * SPOOL_FULL_SCALE)
    sp = 32767 if sp > 32767 else -32768 if sp < -32768 else sp
    return TPDO1.pack(status_word & 0xFFFF, pos, sp)


def pack_tpdo2(p_a_pa: float, p_b_pa: float) -> bytes:
    # clamp_int, inline (four drives a SYNC)
    a, b = round(p_a_pa / PRESSURE_UNIT_PA), round(p_b_pa / PRESSURE_UNIT_PA)
    a = 32767 if a > 32767 else -32768 if a < -32768 else a
    b = 32767 if b > 32767 else -32768 if b < -32768 else b
    return TPDO2.pack(a, b)


class Tpdo1(NamedTuple):
    """A drive's TPDO1 in SI (a tuple: the master unpacks eight a cycle)."""

    status_word: int
    position_m: float
    spool: float


class Tpdo2(NamedTuple):
    p_a_pa: float
    p_b_pa: float


# The master unpacks eight TPDOs a cycle, the drives four RPDOs: the tuples
# are built by tuple.__new__ (a NamedTuple's own __new__ is Python code) and
# decode_spool is inline.
_new_tuple = tuple.__new__


def unpack_tpdo1(data: bytes) -> Tpdo1:
    sw, pos, sp = TPDO1.unpack(data)
    return _new_tuple(Tpdo1, (sw, pos * POSITION_UNIT_M, sp / SPOOL_FULL_SCALE))


def unpack_tpdo2(data: bytes) -> Tpdo2:
    pa, pb = TPDO2.unpack(data)
    return _new_tuple(Tpdo2, (pa * PRESSURE_UNIT_PA, pb * PRESSURE_UNIT_PA))


def unpack_rpdo1(data: bytes | bytearray) -> tuple[int, float]:
    cw, sp = RPDO1.unpack(data)
    return cw, sp / SPOOL_FULL_SCALE


def quantise_measurements(meas: list[float] | tuple[float, ...], n_legs: int = 4) -> list[float]:
    """What a measurement vector (positions, p_A, p_B, spool) looks like after
    a round trip through the TPDO scaling (for comparisons with the direct link)."""
    out = list(meas)
    for i in range(n_legs):
        t1 = unpack_tpdo1(pack_tpdo1(0, meas[MEAS.x + i], meas[MEAS.spool + i]))
        t2 = unpack_tpdo2(pack_tpdo2(meas[MEAS.pa + i], meas[MEAS.pb + i]))
        out[MEAS.x + i], out[MEAS.spool + i] = t1.position_m, t1.spool
        out[MEAS.pa + i], out[MEAS.pb + i] = t2.p_a_pa, t2.p_b_pa
    return out


# ------------------------------------------------------- CAN FD mapping

# CAN FD (``[hil] bus = "fd"``, docs/can_fd.md): every drive sends one
# 16-byte TPDO, the master sends the four setpoints in one 20-byte frame;
# both end with an E2E counter and CRC (hil.e2e). SYNC, NMT, heartbeats,
# EMCY and SDO stay classic frames. canopen's PDO classes are not used for
# the cyclic frames (as on the classic bus, see hil.drive): they are packed
# here, with structs built from the mapping tables below.

TPDO_FD_BASE = TPDO1_BASE
"""COB-ID of drive n's FD TPDO: 0x180 + n (TPDO1's communication parameter, 0x1800)."""
SETPOINTS_FD_ID = RPDO1_BASE
"""COB-ID of the master's setpoint frame: 0x200, which no node id uses
(node ids are 1..127), and which wins arbitration over every drive's TPDO."""
E2E_COUNTER_TPDO, E2E_CRC_TPDO = 0x2010, 0x2011
"""Manufacturer objects of the drive's FD TPDO E2E counter and CRC."""
E2E_COUNTER_SETPOINTS, E2E_CRC_SETPOINTS = 0x2012, 0x2013
"""Manufacturer objects of the received setpoint frame's E2E counter and CRC."""
DUMMY_UNSIGNED8, DUMMY_INTEGER16, DUMMY_UNSIGNED16 = 0x0005, 0x0003, 0x0006
"""CiA 301 dummy objects: a mapping entry that skips bytes of the frame."""

_CODE_BITS = {"B": 8, "H": 16, "h": 16, "i": 32}

#: (field, index, subindex, struct code) of the FD TPDO, in frame order.
TPDO_FD_FIELDS = (
    ("status_word", 0x6041, 0, "H"),
    ("position", 0x6601, 1, "i"),
    ("spool", 0x6301, 1, "h"),
    ("p_a", 0x6381, 1, "h"),
    ("p_b", 0x2381, 1, "h"),
    ("counter", E2E_COUNTER_TPDO, 0, "B"),
    ("reserved", DUMMY_UNSIGNED8, 0, "B"),
    ("crc", E2E_CRC_TPDO, 0, "H"),
)
#: The setpoint frame: per drive slot (control word, spool setpoint), then E2E.
SETPOINT_SLOT = (("control_word", 0x6040, 0, "H"), ("spool_setpoint", 0x6300, 1, "h"))
SETPOINT_SLOT_DUMMY = ((DUMMY_UNSIGNED16, 0, "H"), (DUMMY_INTEGER16, 0, "h"))
SETPOINTS_E2E = (
    ("counter", E2E_COUNTER_SETPOINTS, 0, "B"),
    ("reserved", DUMMY_UNSIGNED8, 0, "B"),
    ("crc", E2E_CRC_SETPOINTS, 0, "H"),
)
FD_NODES = 4
"""Drive slots in the setpoint frame (nodes 1..4)."""


def _entry(index: int, sub: int, code: str) -> int:
    return index << 16 | sub << 8 | _CODE_BITS[code]


TPDO_FD = struct.Struct("<" + "".join(f[3] for f in TPDO_FD_FIELDS))
TPDO_FD_MAPPING = tuple(_entry(i, s, c) for _, i, s, c in TPDO_FD_FIELDS)
SETPOINTS_FD = struct.Struct(
    "<" + "".join(c for _, _, _, c in SETPOINT_SLOT) * FD_NODES
    + "".join(c for _, _, _, c in SETPOINTS_E2E)
)  # fmt: skip


def setpoints_fd_mapping(node_id: int) -> tuple[int, ...]:
    """Drive ``node_id``'s RPDO mapping of the setpoint frame: its own slot,
    dummy entries over the other drives' slots, then the E2E fields."""
    out: list[int] = []
    for slot in range(1, FD_NODES + 1):
        if slot == node_id:
            out += [_entry(i, s, c) for _, i, s, c in SETPOINT_SLOT]
        else:
            out += [_entry(i, s, c) for i, s, c in SETPOINT_SLOT_DUMMY]
    return tuple(out) + tuple(_entry(i, s, c) for _, i, s, c in SETPOINTS_E2E)


def setpoint_ids(drive_ids: tuple[int, ...], fd: bool) -> list[int]:
    """Identifiers the master's setpoints go out on: each drive's RPDO1, or on
    a CAN FD bus (``fd``) the one setpoint frame for all."""
    return [SETPOINTS_FD_ID] if fd else [RPDO1_BASE + n for n in drive_ids]


FD_IDS = frozenset([SETPOINTS_FD_ID] + [TPDO_FD_BASE + n for n in range(1, 128)])
"""Identifiers that carry CAN FD frames on an FD bus (every other one stays classic)."""


def pack_tpdo_fd(
    cob_id: int,
    status_word: int,
    position_m: float,
    spool: float,
    p_a_pa: float,
    p_b_pa: float,
    counter: int,
) -> bytes:
    """Drive frame on ``cob_id`` with its E2E counter and CRC (hil.e2e)."""
    pos = clamp_int(position_m / POSITION_UNIT_M, -(2**31), 2**31 - 1)
    pa = clamp_int(p_a_pa / PRESSURE_UNIT_PA, -32768, 32767)
    pb = clamp_int(p_b_pa / PRESSURE_UNIT_PA, -32768, 32767)
    body = TPDO_FD.pack(status_word & 0xFFFF, pos, encode_spool(spool), pa, pb,
                        counter & 0xFF, 0, 0)[:-2]  # fmt: skip
    return body + e2e_crc(cob_id, body).to_bytes(2, "little")


@dataclass(frozen=True)
class TpdoFd:
    """A received FD TPDO: its readings, its counter, whether its CRC holds."""

    tpdo1: Tpdo1
    tpdo2: Tpdo2
    counter: int
    crc_ok: bool


def unpack_tpdo_fd(cob_id: int, data: bytes) -> TpdoFd:
    sw, pos, sp, pa, pb, counter, _, crc = TPDO_FD.unpack(data)
    return TpdoFd(
        Tpdo1(sw, pos * POSITION_UNIT_M, decode_spool(sp)),
        Tpdo2(pa * PRESSURE_UNIT_PA, pb * PRESSURE_UNIT_PA),
        counter,
        crc == e2e_crc(cob_id, data[:-2]),
    )


def pack_setpoints_fd(control_words: Any, spools: Any, counter: int) -> bytes:
    """The master's setpoint frame: drive 1..4's (control word, spool) slots,
    counter and CRC."""
    vals: list[int] = []
    for cw, u in zip(control_words, spools, strict=True):
        vals += [int(cw) & 0xFFFF, encode_spool(float(u))]
    body = SETPOINTS_FD.pack(*vals, counter & 0xFF, 0, 0)[:-2]
    return body + e2e_crc(SETPOINTS_FD_ID, body).to_bytes(2, "little")


def unpack_setpoint_fd(data: bytes, node_id: int) -> tuple[int, float, int, bool]:
    """(control word, spool setpoint, counter, CRC holds) of drive
    ``node_id``'s slot of a setpoint frame."""
    vals = SETPOINTS_FD.unpack(data)
    k = 2 * (node_id - 1)
    crc_ok = vals[-1] == e2e_crc(SETPOINTS_FD_ID, data[:-2])
    return vals[k], decode_spool(vals[k + 1]), vals[-3], crc_ok


_EXPECTED_DLC_FD.update(_fd_dlc_table())
assert TPDO_FD.size == 16 and SETPOINTS_FD.size == 20  # CAN FD lengths (FD_DLC_LENGTHS)


def frame_format_ok(msg: Any, fd: bool) -> bool:
    """The frame format the protocol uses on the identifier: CAN FD (11-bit,
    data) on :data:`FD_IDS` of an FD bus, classic 11-bit data frames elsewhere."""
    if fd and msg.arbitration_id in FD_IDS:
        return bool(msg.is_fd) and not (
            msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
        )
    return is_classic_data_frame(msg)


# ------------------------------------------------------------------ frames


def frame_bits(dlc: int, extended: bool = False) -> int:
    """Classic data frame length in bits with worst-case bit stuffing, including
    the 3-bit interframe space: 8n + 47 + floor((34 + 8n - 1) / 4) for 11-bit
    identifiers (Davis et al.), 8n + 67 + floor((54 + 8n - 1) / 4) for 29-bit."""
    if extended:
        return 8 * dlc + 67 + (54 + 8 * dlc - 1) // 4
    return 8 * dlc + 47 + (34 + 8 * dlc - 1) // 4


FD_ARBITRATION_BITS = {False: 17, True: 36}
"""Bits of a CAN FD frame up to and including BRS (ISO 11898-1:2015 §10.4):
SOF, identifier (11, or 11 + SRR + IDE + 18), RRS, IDE (base format), FDF,
res, BRS."""
FD_TRAILER_BITS = 13
"""CRC delimiter, ACK slot, ACK delimiter, EOF (7) and intermission (3), at
the nominal rate (the bit rate switches back at the CRC delimiter's sample
point; counted whole at the slower rate, an upper bound)."""
FD_DLC_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""Payload lengths a CAN FD DLC codes (ISO 11898-1:2015 Table 5)."""


def fd_frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD data frame with the
    bit-rate switch, worst-case stuffing (ISO 11898-1:2015 §10.5):

    * dynamic stuffing (a stuff bit after five equal bits) from SOF to the
      end of the data field, ``L = A + 5 + 8 n`` bits (``A`` arbitration
      bits to BRS, 17 or 36; ESI and DLC 5): at most ``floor((L - 1) / 4)``
      stuff bits (a first after 5 bits, then one per 4 when each stuff bit
      starts the next run; the bound Davis et al. use for classic CAN); the
      ``floor((A - 1) / 4)`` of them that fall in the arbitration phase at
      the nominal rate;
    * the CRC field: stuff count (3 bits Gray code + parity), CRC-17 for up
      to 16 bytes, CRC-21 above; fixed stuff bits, one before the stuff
      count and one after every fourth bit: ``1 + floor((4 + crc) / 4)``
      (6 for CRC-17, 7 for CRC-21);
    * :data:`FD_TRAILER_BITS` after it, at the nominal rate.

    ``n_bytes`` must be a CAN FD length (:data:`FD_DLC_LENGTHS`)."""
    if n_bytes not in FD_DLC_LENGTHS:
        raise ValueError(f"{n_bytes} bytes is no CAN FD length (one of {FD_DLC_LENGTHS})")
    arb = FD_ARBITRATION_BITS[extended]
    stuffed = arb + 5 + 8 * n_bytes
    dynamic = (stuffed - 1) // 4
    dynamic_nominal = (arb - 1) // 4
    crc = 17 if n_bytes <= 16 else 21
    fixed = 1 + (4 + crc) // 4
    nominal = arb + dynamic_nominal + FD_TRAILER_BITS
    data = 5 + 8 * n_bytes + (dynamic - dynamic_nominal) + 4 + crc + fixed
    return nominal, data


def fd_frame_time_s(
    n_bytes: int, extended: bool, bitrate: float, data_bitrate: float, brs: bool
) -> float:
    """Duration of a CAN FD frame on the wire (s): :func:`fd_frame_bits`'
    nominal bits at ``bitrate``, its data-phase bits at ``data_bitrate`` with
    the bit-rate switch (at ``bitrate`` without). A length between two FD
    lengths is sent padded to the next one."""
    n = next(k for k in FD_DLC_LENGTHS if k >= min(n_bytes, 64))
    nominal, data = fd_frame_bits(n, extended)
    return nominal / bitrate + data / (data_bitrate if brs else bitrate)


def message_time_s(msg: Any, bitrate: float, data_bitrate: float | None = None) -> float:
    """Time a python-can Message occupies the wire: remote frames carry no data
    bits, error frames are 6 + 8 + 3 bits (flag, delimiter, interframe space),
    FD frames as :func:`fd_frame_time_s`."""
    if msg.is_error_frame:
        return 17 / bitrate
    if msg.is_fd:
        return fd_frame_time_s(
            len(msg.data), msg.is_extended_id, bitrate, data_bitrate or bitrate, msg.bitrate_switch
        )
    n = 0 if msg.is_remote_frame else len(msg.data)
    return frame_bits(n, msg.is_extended_id) / bitrate


def cycle_frames(n_nodes: int = 4, fd: bool = False) -> list[tuple[str, int, int]]:
    """(name, id, payload bytes) of every frame of one control cycle (``fd``:
    on a CAN FD bus; its PDOs are FD frames, :data:`FD_IDS`)."""
    frames = [("SYNC", SYNC_ID, 0)]
    if fd:
        frames += [("SETPOINTS", SETPOINTS_FD_ID, SETPOINTS_FD.size)]
        frames += [(f"TPDO_{n}", TPDO_FD_BASE + n, TPDO_FD.size) for n in range(1, n_nodes + 1)]
        return frames
    for n in range(1, n_nodes + 1):
        frames += [(f"RPDO1_{n}", RPDO1_BASE + n, RPDO1.size)]
    for n in range(1, n_nodes + 1):
        frames += [
            (f"TPDO1_{n}", TPDO1_BASE + n, TPDO1.size),
            (f"TPDO2_{n}", TPDO2_BASE + n, TPDO2.size),
        ]
    return frames


def frame_time_s(
    cob_id: int,
    n_bytes: int,
    bitrate: float,
    fd: bool = False,
    data_bitrate: float = HilParams.data_bitrate,
) -> float:
    """Wire time of one of the protocol's frames (s): an FD frame with the
    bit-rate switch on :data:`FD_IDS` of an FD bus, else a classic 11-bit one."""
    if fd and cob_id in FD_IDS:
        return fd_frame_time_s(n_bytes, False, bitrate, data_bitrate, True)
    return frame_bits(n_bytes) / bitrate


FAULT_REACTION_INDEX = 0x2002
"""What the drive's valve does in FAULT (read-only, set by the drive's build):"""
FAULT_REACTION_FLOAT, FAULT_REACTION_BLOCK = 0, 1
"""bypass open (the cylinder is passive) / spool centred (the cylinder is locked)."""

HEARTBEAT_MS = 50
"""Heartbeat producer time the master configures (0x1017)."""
SETPOINT_TIMEOUT_MS = 20
"""Setpoint watchdog the master configures (0x2000)."""
MASTER_NODE_ID = 0x7F
"""The master's node id: its heartbeat is 0x700 + this."""
MASTER_HEARTBEAT_MS = 20
"""The master's heartbeat producer time."""
MASTER_HEARTBEAT_TIMEOUT_MS = 100
"""Consumer heartbeat time the master configures in every drive (0x1016.1):
five of the master's heartbeat periods, so that lost frames on a noisy bus
(30 % in tests/hil/test_faults.py) do not trip it; a silent master is
caught sooner by the setpoint watchdog (0x2000), this is its second line
(setpoints from another node, or a watchdog switched off)."""


def consumer_heartbeat_entry(node_id: int, time_ms: int) -> int:
    """0x1016 sub-entry (CiA 301): node id in bits 16-23, time in ms in bits 0-15."""
    return ((node_id & 0x7F) << 16) | (time_ms & 0xFFFF)


AUDIT_HEARTBEATS = 2
"""The master reads back one watched object of each node every this many heartbeat periods."""


def configured_bus_load(
    cycle_hz: float,
    bitrate: float = HilParams.bitrate,
    n_nodes: int = 4,
    heartbeat_ms: float = HEARTBEAT_MS,
    fd: bool = False,
    data_bitrate: float = HilParams.data_bitrate,
) -> float:
    """Fraction of the bus the configured cyclic traffic occupies, computed (not
    measured: the bus model measures, hil.busmodel): the cycle's frames, the
    heartbeats (the drives' and the master's), and the master's configuration
    audit (one SDO read, request and response, per node every AUDIT_HEARTBEATS
    heartbeat periods); ``fd``: on a CAN FD bus with ``data_bitrate``."""
    busy = cycle_hz * sum(
        frame_time_s(cid, n, bitrate, fd, data_bitrate) for _, cid, n in cycle_frames(n_nodes, fd)
    )
    bits = 0.0
    if heartbeat_ms > 0:
        per_s = 1000.0 / heartbeat_ms
        bits += n_nodes * (frame_bits(1) + 2 * frame_bits(8) / AUDIT_HEARTBEATS) * per_s
        bits += frame_bits(1) * 1000.0 / MASTER_HEARTBEAT_MS
    return busy + bits / bitrate


# ----------------------------------------------------- frame classification

#: Every frame the master receives is counted in exactly one of these.
FRAME_CLASSES = ("valid", "malformed", "unknown", "implausible", "foreign", "intruding")
"""valid: a protocol frame from its producer, well formed and plausible;
malformed: a protocol identifier with a length the protocol does not allow;
unknown: an 11-bit data frame on an identifier the protocol does not use;
implausible: well formed, but its values are impossible or inconsistent;
foreign: not a classic 11-bit data frame (29-bit, remote, CAN FD, error);
intruding: a protocol identifier from a producer other than the protocol's
(NMT, SYNC, RPDO or SDO requests not sent by this master, a second producer
of a drive's TPDO in one cycle, an SDO response nobody asked for)."""


def is_classic_data_frame(msg: Any) -> bool:
    """An 11-bit classic CAN data frame: the only kind this protocol uses."""
    return not (msg.is_extended_id or msg.is_remote_frame or msg.is_fd or msg.is_error_frame)
