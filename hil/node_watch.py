"""What the CANopen master (hil.link) keeps: per drive (``NodeWatch``) and
for the link (``LinkStats``). Plain records; the services that read and
change them are hil.health (health), hil.judge (the readings'
plausibility), hil.recovery (restarts, fault resets), hil.configuration
(SDO objects) and hil.link (the cycle). The cycle's TPDOs themselves are
hil.intake's (``CycleReadings``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hil import protocol as p
from hil.plausibility import FlowWindow, ResponseWindow, SpoolFollowWindow


@dataclass
class LinkStats:
    frames: dict[str, int] = field(default_factory=lambda: dict.fromkeys(p.FRAME_CLASSES, 0))
    """Received frames by class (protocol.FRAME_CLASSES)."""
    emcy: list[tuple[float, int, int]] = field(default_factory=list)
    """(time, node, code) of every EMCY received."""
    lost_at: dict[int, float] = field(default_factory=dict)
    recovered_at: dict[int, float] = field(default_factory=dict)
    sync_to_tpdo_s: list[float] = field(default_factory=list)
    events: list[tuple[float, int, str]] = field(default_factory=list)
    """(time, node, what) of everything the master noticed and did."""
    fault_resets: list[dict[str, Any]] = field(default_factory=list)
    """One per fault-reset edge the master sent (hil.recovery.fault_reset):
    ``node``, ``t_s`` (the cycle whose setpoint frame carried the reset bit),
    ``cause`` (the drive's last fault EMCY before it) and ``result``: taken
    (the drive's next status left FAULT), refused (still in FAULT) or
    pending (no answer seen: the drive went down, or the run ended)."""
    counters: dict[str, int] = field(default_factory=dict)
    """What the master counted, by name. ``second_tpdo_in_cycle`` counts
    drive-cycles, not frames: one for a drive whose cycle had two TPDOs on
    one identifier, one for a drive whose TPDOs came after the cycle's
    readings were taken (its two classic TPDOs count once, as its one FD
    TPDO does)."""
    safe_hold_at: float | None = None
    """When the master asked for a safe hold (sensors inconsistent)."""

    def count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    @property
    def malformed_frames(self) -> int:
        return self.frames["malformed"]

    @property
    def implausible_frames(self) -> int:
        return self.frames["implausible"]

    @property
    def unknown_frames(self) -> int:
        return self.frames["unknown"]


@dataclass
class NodeWatch:
    """What the master knows of one drive."""

    phase: str = "starting"  # starting, configuring, up, down, failed
    booted: bool = False
    nmt_state: int = -1
    last_heartbeat: float = -1.0
    started_at: float | None = None
    """When the master sent the drive its NMT start (s), until a heartbeat
    of the drive says OPERATIONAL (then None): a heartbeat the drive sent
    before it took the start still says PRE-OPERATIONAL (hil.recovery)."""
    status: int = 0
    fault: str = "none"  # none, suspect, confirmed
    fault_cycles: int = 0
    recheck: bool = False
    """The master restarted the drive since its fault was confirmed: a
    status other than FAULT for two cycles clears the fault."""
    misses: int = 0
    x_accepted: float | None = None
    t_accepted: float = 0.0
    setpoints: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    spool_bad: int = 0
    step_bad_at: float = -1.0
    step_rejects: int = 0
    sensor_fault: bool = False
    frozen: int = 0
    """Cycles in a row whose readings repeated the previous ones bit for bit."""
    last_readings: tuple[Any, Any] = (None, None)
    response: ResponseWindow = field(default_factory=ResponseWindow)
    spool_follow: SpoolFollowWindow = field(default_factory=SpoolFollowWindow)
    flow: FlowWindow = field(default_factory=FlowWindow)
    response_fault: str = "none"
    """none; floating or blocked: the leg did not respond to its valve
    command (plausibility.ResponseCheck), its spool did not follow its
    setpoints (plausibility.SpoolFollowCheck) or its readings did not obey
    its valve's flow (plausibility.FlowCheck), its chambers near tank or not."""
    flow_fault: bool = False
    """The response fault is the flow check's: it is judged anew once the
    drive has been restarted (hil.configuration.started), not latched until
    a boot as the other two checks' are."""
    blocks_on_fault: bool = False
    """The drive's fault reaction (0x2002, read at configuration): in FAULT its
    spool centres (the cylinder is locked) instead of opening the bypass."""
    recoveries: int = 0
    restart_at: float = -1.0
    """When the master re-configures the drive (s; -1: none scheduled)."""
    backoff_s: float = 0.0
    restore_tries: int = 0
    last_restart_t: float = -1e9
    following: bool = True
    """Whether the master follows the drive (its last health was 1)."""
    reset_at: float = -1.0
    """When the master sends the next fault reset (s; -1: none planned; hil.recovery)."""
    reset_backoff_s: float = 0.0
    last_reset_t: float = -1e9
    reset_edge: bool = False
    """Put the fault-reset bit in this cycle's control word."""
    reset_sent: bool = False
    """A fault reset went out; the drive's next status says whether it took it."""
    fault_resets: int = 0
    config: dict[str, Any] = field(default_factory=dict)
    audit_next: float = 0.0
    audit_k: int = 0
