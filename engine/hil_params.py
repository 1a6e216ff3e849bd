"""HIL parameters of a scenario: table ``[hil]`` and its ``[[hil.faults]]``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from plant.config import ParameterError, require_non_negative, require_positive
from plant.ranges import Range, check_ranges

FaultKind = Literal[
    "drop",
    "delay",
    "corrupt",
    "wrong_dlc",
    "silent",
    "babble",
    "bus_off",
    "foreign",
    "nmt",
    "sdo_write",
    "spoof",
]
FrameFormat = Literal["classic", "extended", "remote", "fd", "error"]
BusKind = Literal["classic", "fd"]

#: Fields of the drives' frames a ``spoof`` fault may change, by frame base id.
SPOOF_FIELDS = {
    0x180: ("status_word", "position_m", "spool"),
    0x280: ("p_a_pa", "p_b_pa"),
    0x080: ("emcy_code",),
    0x700: ("nmt_state",),
}
NMT_COMMANDS = (0x01, 0x02, 0x80, 0x81, 0x82)
MAX_EXTENDED_ID = 0x1FFFFFFF


@dataclass(frozen=True)
class BusFault:
    """One injected fault; scenario table ``[[hil.faults]]``.

    Bus faults act on the frames of the segment's own nodes: ``drop``,
    ``delay``, ``corrupt``, ``wrong_dlc``, ``silent``, ``bus_off``,
    ``babble``. Attacks come from a node outside the protocol:

    * ``foreign``: frames on ``cob_id`` (through ``cob_id_last``, cycling)
      every ``period_s`` with ``payload`` (hex) in ``frame_format``;
    * ``nmt``: NMT ``command`` to ``target`` (0 = all) at ``start_s``;
    * ``sdo_write``: an expedited SDO download of ``value`` (``size``
      bytes) to ``index``/``subindex`` of drive ``target`` at ``start_s``;
    * ``spoof``: a drive frame ``cob_id`` with ``field`` set to ``value``
      or moved by ``offset``; with ``period_s`` > 0 a second producer sends
      the forged copy every period, with ``period_s`` = 0 every real frame
      is altered on its way (a faulty sensor or a man in the middle);
      ``spoof_copy = "setpoint"`` makes a forged TPDO1's spool the master's
      last setpoint to the drive as well.
    """

    kind: FaultKind = "drop"
    node: int = -1
    """Transmitting node (0 = controller, 1-4 drives, -1 = any)."""
    cob_id: int = -1
    """Only frames with this identifier (-1 = any); foreign/spoof: the identifier sent."""
    start_s: float = 0.0
    end_s: float = 1e9
    probability: float = 1.0
    """drop / corrupt / wrong_dlc: chance per frame."""
    burst: int = 1
    """drop: frames lost in a row once a drop triggers."""
    delay_s: float = 0.0
    jitter_s: float = 0.0
    babble_id: int = 0x001
    """babble: the identifier the babbling node floods (wins arbitration)."""
    cob_id_last: int = -1
    """foreign: last identifier of a range starting at cob_id (-1: cob_id only)."""
    period_s: float = 0.0
    """foreign: interval between frames; spoof: see above."""
    payload: str = ""
    """foreign: payload as hex (up to 8 bytes, 64 for fd)."""
    frame_format: FrameFormat = "classic"
    command: int = 0x02
    """nmt: 0x01 start, 0x02 stop, 0x80 pre-operational, 0x81 reset node, 0x82 reset comm."""
    target: int = 0
    """nmt / sdo_write: the addressed node (nmt: 0 = all)."""
    index: int = 0x2000
    subindex: int = 0
    size: int = 2
    """sdo_write: bytes written (1, 2 or 4)."""
    value: float | None = None
    """sdo_write: the value written; spoof: the forged field value (SI units)."""
    offset: float = 0.0
    """spoof: added to the field (SI units)."""
    spoof_field: str = ""
    """spoof: the field of the frame to forge (see SPOOF_FIELDS)."""
    spoof_copy: str = ""
    """spoof of a TPDO1 with ``period_s`` > 0: ``"setpoint"`` also puts the
    master's last setpoint to that drive, as heard on the bus, into the
    forged spool (a replay whose spool follows its setpoints); "": not."""

    RANGES: ClassVar[dict[str, Range]] = {
        "start_s": Range(0.0, 3600.0, "s", "within the longest run"),
        "end_s": Range(0.0, 1e9, "s", "end of the fault window"),
        "delay_s": Range(0.0, 10.0, "s", "frame delays"),
        "jitter_s": Range(0.0, 10.0, "s", "frame jitter"),
        "period_s": Range(
            0.0, 3600.0, "s", "interval of injected frames (10 us at least when used)"
        ),
        "offset": Range(-1e9, 1e9, "", "forged field offset (SI units of the field)"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        if not -1 <= self.node <= 127:
            raise ParameterError("node", f"must be -1..127, got {self.node}")
        top = MAX_EXTENDED_ID if self.frame_format == "extended" else 0x7FF
        if not -1 <= self.cob_id <= top:
            raise ParameterError(
                "cob_id", f"must be -1 or an identifier 0..{top:#x}, got {self.cob_id}"
            )
        if not 0.0 <= self.probability <= 1.0:
            raise ParameterError("probability", "must be in [0, 1]")
        if self.burst < 1:
            raise ParameterError("burst", "must be at least 1")
        require_non_negative("delay_s", self.delay_s)
        require_non_negative("jitter_s", self.jitter_s)
        require_non_negative("start_s", self.start_s)
        require_non_negative("period_s", self.period_s)
        if math.isnan(self.end_s) or self.end_s < self.start_s:
            raise ParameterError("end_s", "must not precede start_s")
        check = getattr(self, f"_check_{self.kind}", None)
        if check is not None:
            check()

    def _check_foreign(self) -> None:
        if self.cob_id < 0:
            raise ParameterError("cob_id", "a foreign fault needs the identifier it sends")
        if self.cob_id_last >= 0 and self.cob_id_last < self.cob_id:
            raise ParameterError("cob_id_last", "must not be below cob_id")
        if not self.period_s >= 1e-5:
            raise ParameterError(
                "period_s", f"a foreign node needs a period >= 10 us, got {self.period_s}"
            )
        try:
            data = bytes.fromhex(self.payload)
        except ValueError:
            raise ParameterError("payload", f"must be hex bytes, got {self.payload!r}") from None
        limit = 64 if self.frame_format == "fd" else 8
        if len(data) > limit:
            raise ParameterError("payload", f"at most {limit} bytes, got {len(data)}")

    def _check_nmt(self) -> None:
        if self.command not in NMT_COMMANDS:
            known = ", ".join(f"{c:#04x}" for c in NMT_COMMANDS)
            raise ParameterError("command", f"must be one of {known}, got {self.command:#x}")
        if not 0 <= self.target <= 127:
            raise ParameterError("target", f"must be 0 (all) or a node 1..127, got {self.target}")

    def _check_sdo_write(self) -> None:
        if not 1 <= self.target <= 127:
            raise ParameterError("target", f"must be a node 1..127, got {self.target}")
        if not 0 <= self.index <= 0xFFFF or not 0 <= self.subindex <= 0xFF:
            raise ParameterError("index", "index 0..0xFFFF and subindex 0..0xFF")
        if self.size not in (1, 2, 4):
            raise ParameterError("size", f"must be 1, 2 or 4 bytes, got {self.size}")
        if self.value is None or self.value != int(self.value):
            raise ParameterError("value", "an sdo_write needs an integer value")
        if not 0 <= int(self.value) < 2 ** (8 * self.size):
            raise ParameterError("value", f"does not fit in {self.size} unsigned bytes")

    def _check_spoof(self) -> None:
        base = self.cob_id & 0x780 if self.cob_id >= 0 else -1
        fields = SPOOF_FIELDS.get(base, ())
        node = self.cob_id & 0x7F
        if not fields or not 1 <= node <= 127:
            raise ParameterError(
                "cob_id",
                f"a spoof needs a drive's TPDO1/TPDO2/EMCY/heartbeat id, got {self.cob_id}",
            )
        if self.spoof_field not in fields:
            raise ParameterError(
                "spoof_field", f"must be one of {', '.join(fields)} for {self.cob_id:#x}"
            )
        if self.value is not None and not math.isfinite(self.value):
            raise ParameterError("value", "must be finite")
        if self.spoof_copy not in ("", "setpoint"):
            raise ParameterError("spoof_copy", f'must be "" or "setpoint", got {self.spoof_copy!r}')
        if self.spoof_copy and ("spool" not in fields or self.period_s <= 0):
            raise ParameterError(
                "spoof_copy",
                "copies the setpoint into the spool of a TPDO1 that a second producer sends"
                " (period_s > 0)",
            )

    def applies(self, t: float, node: int, cob_id: int) -> bool:
        return (
            self.start_s <= t < self.end_s
            and (self.node < 0 or self.node == node)
            and (self.cob_id < 0 or self.cob_id == cob_id)
        )


@dataclass(frozen=True)
class HilParams:
    """Scenario table ``[hil]``."""

    rate_hz: float = 500.0
    """Control cycle over CAN (SYNC rate); replaces the scenario's period_s."""
    bitrate: float = 1e6
    """Nominal (arbitration) bit rate, bit/s."""
    bus: BusKind = "classic"
    """``classic``: CAN 2.0 frames, two TPDOs and one RPDO per drive;
    ``fd``: CAN FD with bit-rate switch, one 16-byte TPDO per drive and the
    four setpoints in one frame, both with E2E counter and CRC (docs/can_fd.md)."""
    data_bitrate: float = 5e6
    """CAN FD data-phase bit rate, bit/s (``bus = "fd"`` only; the
    arbitration phase runs at ``bitrate``)."""
    faults: tuple[BusFault, ...] = field(default_factory=tuple)
    tx_queue_frames: int = 32
    """Frames a node's CAN controller queues for sending; more are dropped (overrun)."""
    consistency_threshold_m: float = 5e-4
    """Leg-length parity residual above which the four position sensors disagree."""
    allow_overload: bool = False
    """Run even when the cyclic traffic exceeds the bus capacity."""

    MAX_ITEMS: ClassVar[dict[str, int]] = {"faults": 256}  # each frame is checked against all
    RANGES: ClassVar[dict[str, Range]] = {
        "rate_hz": Range(1.0, 5000.0, "Hz", "above 5 kHz no classic CAN bus carries the cycle"),
        "bitrate": Range(10e3, 1e6, "bit/s", "classic CAN bit rates"),
        "data_bitrate": Range(1e6, 8e6, "bit/s", "CAN FD data phase (transceivers up to 8 Mbit/s)"),
        "tx_queue_frames": Range(1, 4096, "frames", "a CAN controller and driver queue"),
        "consistency_threshold_m": Range(1e-5, 0.05, "m", "leg-length parity threshold"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        require_positive("rate_hz", self.rate_hz)
        require_positive("bitrate", self.bitrate)
        if not 10e3 <= self.bitrate <= 1e6:
            raise ParameterError(
                "bitrate", f"classic CAN runs at 10 kbit/s..1 Mbit/s, got {self.bitrate:g}"
            )
        if self.bus not in ("classic", "fd"):
            raise ParameterError("bus", f"must be 'classic' or 'fd', got {self.bus!r}")
        if self.bus == "fd" and self.data_bitrate < self.bitrate:
            raise ParameterError(
                "data_bitrate",
                f"the CAN FD data phase must not be slower than the arbitration phase "
                f"({self.bitrate:g} bit/s), got {self.data_bitrate:g}",
            )
        if not 1.0 <= self.rate_hz <= 5000:
            raise ParameterError(
                "rate_hz",
                f"must be 1..5000 Hz (above 5 kHz no classic CAN bus carries the cycle), "
                f"got {self.rate_hz:g}",
            )
        if not 1 <= self.tx_queue_frames <= 4096:
            raise ParameterError("tx_queue_frames", f"must be 1..4096, got {self.tx_queue_frames}")
        if not 1e-5 <= self.consistency_threshold_m <= 0.05:
            raise ParameterError(
                "consistency_threshold_m",
                f"must be 10 um..50 mm, got {self.consistency_threshold_m}",
            )
