"""HIL parameters of a scenario: table ``[hil]`` and its ``[[hil.faults]]``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from plant.config import ParameterError, require_non_negative, require_positive

FaultKind = Literal["drop", "delay", "corrupt", "wrong_dlc", "silent", "babble", "bus_off"]


@dataclass(frozen=True)
class BusFault:
    """One injected fault; scenario table ``[[hil.faults]]``."""

    kind: FaultKind = "drop"
    node: int = -1
    """Transmitting node (0 = controller, 1-4 drives, -1 = any)."""
    cob_id: int = -1
    """Only frames with this identifier (-1 = any)."""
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

    def __post_init__(self) -> None:
        if not -1 <= self.node <= 127:
            raise ParameterError("node", f"must be -1..127, got {self.node}")
        if not -1 <= self.cob_id <= 0x7FF:
            raise ParameterError(
                "cob_id", f"must be -1 or a standard identifier, got {self.cob_id}"
            )
        if not 0.0 <= self.probability <= 1.0:
            raise ParameterError("probability", "must be in [0, 1]")
        if self.burst < 1:
            raise ParameterError("burst", "must be at least 1")
        require_non_negative("delay_s", self.delay_s)
        require_non_negative("jitter_s", self.jitter_s)
        if self.end_s < self.start_s:
            raise ParameterError("end_s", "must not precede start_s")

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
    faults: tuple[BusFault, ...] = field(default_factory=tuple)
    realtime_cycles_per_log_row: int = 1

    def __post_init__(self) -> None:
        require_positive("rate_hz", self.rate_hz)
        require_positive("bitrate", self.bitrate)
        if self.rate_hz > 5000:
            raise ParameterError("rate_hz", "above 5 kHz no classic CAN bus can carry the cycle")
