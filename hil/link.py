"""Controller side of the CAN link, and the lockstep bus segment.

``CanDriveLink`` is a ``DriveLink`` (see hvsc.closed_loop): the closed loop
and the controller are the same as with the direct link. Per cycle it
produces SYNC, collects every drive's TPDOs into the controller's
measurement vector, judges each drive's health, and sends the setpoints.

Health of a drive is lost when: its TPDOs are missing for ``miss_limit``
cycles in a row (silent, dropped, bus-off), its heartbeat is older than
the consumer time, it reports a fault (EMCY, status FAULT) or is not ACTIVE
(HOLD after a setpoint timeout). It comes back when its frames do and it is
ACTIVE again. Malformed frames (wrong length) and implausible values
(position beyond the stroke, pressure out of range) are counted and
ignored; unknown identifiers are counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
import numpy as np
from numpy.typing import NDArray

from hil import protocol as p
from hil.busmodel import Arbiter, BusParams, ModeledBus
from hil.device_files import DATA_DIR, EDS_NAME
from hil.drive import DriveEmulator
from hil.machine import Machine

F64 = NDArray[np.float64]
MAX_PRESSURE_PLAUSIBLE_PA = 30e6


class StartupError(RuntimeError):
    """The drives did not come up (no boot-up, wrong device, SDO failure)."""


@dataclass
class LinkStats:
    unknown_frames: int = 0
    malformed_frames: int = 0
    implausible_frames: int = 0
    emcy: list[tuple[float, int, int]] = field(default_factory=list)
    """(time, node, code) of every EMCY received."""
    lost_at: dict[int, float] = field(default_factory=dict)
    recovered_at: dict[int, float] = field(default_factory=dict)
    sync_to_tpdo_s: list[float] = field(default_factory=list)


class CanDriveLink:
    """Controller-side CANopen master for the four drives."""

    def __init__(
        self,
        network: canopen.Network,
        node_ids: tuple[int, ...] = (1, 2, 3, 4),
        half_stroke_m: float = 0.05,
        heartbeat_ms: int = 50,
        setpoint_timeout_ms: int = 20,
        miss_limit: int = 3,
    ) -> None:
        self.network = network
        self.node_ids = node_ids
        self.half_stroke_m = half_stroke_m
        self.heartbeat_ms = heartbeat_ms
        self.setpoint_timeout_ms = setpoint_timeout_ms
        self.miss_limit = miss_limit
        self.nodes = {n: network.add_node(n, str(DATA_DIR / EDS_NAME)) for n in node_ids}
        self.stats = LinkStats()
        n = len(node_ids)
        self.meas = np.zeros(16)
        self._tpdo1: dict[int, p.Tpdo1 | None] = dict.fromkeys(node_ids)
        self._tpdo2: dict[int, p.Tpdo2 | None] = dict.fromkeys(node_ids)
        self._got1 = dict.fromkeys(node_ids, False)
        self._got2 = dict.fromkeys(node_ids, False)
        self.misses = dict.fromkeys(node_ids, 0)
        self.faulted = dict.fromkeys(node_ids, False)
        self.last_heartbeat = dict.fromkeys(node_ids, -1.0)
        self.status = dict.fromkeys(node_ids, 0)
        self.health = np.ones(n)
        self.now = 0.0
        self.sync_time = 0.0
        self.last_tpdo_time = 0.0
        self.cw = p.CW_ENABLE | p.CW_ACTIVE
        self.booted: set[int] = set()
        known = {p.SYNC_ID, p.NMT_ID}
        for nid in node_ids:
            network.subscribe(p.TPDO1_BASE + nid, self._on_tpdo1)
            network.subscribe(p.TPDO2_BASE + nid, self._on_tpdo2)
            network.subscribe(p.EMCY_BASE + nid, self._on_emcy)
            network.subscribe(p.HEARTBEAT_BASE + nid, self._on_heartbeat)
            known |= {
                p.TPDO1_BASE + nid,
                p.TPDO2_BASE + nid,
                p.EMCY_BASE + nid,
                p.HEARTBEAT_BASE + nid,
                p.SDO_TX_BASE + nid,
                p.SDO_RX_BASE + nid,
                p.RPDO1_BASE + nid,
            }
        self._known = known

    # -- start-up (SDO/NMT with canopen's blocking clients) ---------------
    def configure(self) -> dict[int, dict[str, Any]]:
        """NMT reset, boot-up, SDO check and configuration, NMT start.

        Needs a running notifier on the network (canopen's SDO client blocks).
        Returns what was read from each node.
        """
        info = {}
        self.booted.clear()
        self.network.nmt.send_command(0x82)  # reset communication, all nodes
        deadline = time.monotonic() + 2.0
        while len(self.booted) < len(self.node_ids) and time.monotonic() < deadline:
            time.sleep(0.005)
        missing = sorted(set(self.node_ids) - self.booted)
        if missing:
            raise StartupError(f"drive(s) {missing}: no boot-up message within 2 s")
        for nid, node in self.nodes.items():
            try:
                device_type = node.sdo[0x1000].raw
                name = node.sdo[0x1008].raw
                node.sdo[0x1017].raw = self.heartbeat_ms
                node.sdo[0x2000].raw = self.setpoint_timeout_ms
                hb = node.sdo[0x1017].raw
                cob = node.sdo[0x1800][1].raw
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
                raise StartupError(f"drive {nid}: SDO configuration failed: {exc}") from None
            if device_type != p.DEVICE_TYPE:
                raise StartupError(
                    f"drive {nid}: device type 0x{device_type:08X}, expected 0x{p.DEVICE_TYPE:08X}"
                )
            if hb != self.heartbeat_ms or cob != p.TPDO1_BASE + nid:
                raise StartupError(f"drive {nid}: configuration did not stick (0x1017={hb})")
            info[nid] = {"device_type": device_type, "name": name, "heartbeat_ms": hb}
        self.network.nmt.send_command(0x01)  # start all: OPERATIONAL
        return info

    # -- frame handlers ----------------------------------------------------
    def _on_tpdo1(self, can_id: int, data: bytearray, ts: float) -> None:
        nid = can_id - p.TPDO1_BASE
        if len(data) != p.TPDO1.size:
            self.stats.malformed_frames += 1
            return
        t1 = p.unpack_tpdo1(bytes(data))
        if abs(t1.position_m) > self.half_stroke_m + 0.01 or abs(t1.spool) > 1.2:
            self.stats.implausible_frames += 1
            return
        self._tpdo1[nid] = t1
        self._got1[nid] = True
        self.status[nid] = t1.status_word
        self.last_tpdo_time = max(self.last_tpdo_time, ts)

    def _on_tpdo2(self, can_id: int, data: bytearray, ts: float) -> None:
        nid = can_id - p.TPDO2_BASE
        if len(data) != p.TPDO2.size:
            self.stats.malformed_frames += 1
            return
        t2 = p.unpack_tpdo2(bytes(data))
        if not (
            -0.2e6 <= t2.p_a_pa <= MAX_PRESSURE_PLAUSIBLE_PA
            and -0.2e6 <= t2.p_b_pa <= MAX_PRESSURE_PLAUSIBLE_PA
        ):
            self.stats.implausible_frames += 1
            return
        self._tpdo2[nid] = t2
        self._got2[nid] = True
        self.last_tpdo_time = max(self.last_tpdo_time, ts)

    def _on_emcy(self, can_id: int, data: bytearray, ts: float) -> None:
        nid = can_id - p.EMCY_BASE
        if len(data) != 8:
            self.stats.malformed_frames += 1
            return
        code = int.from_bytes(bytes(data[0:2]), "little")
        self.stats.emcy.append((self.now, nid, code))
        # A setpoint timeout is a warning (the drive holds and resumes on new
        # setpoints); anything else is a fault until the drive is reset.
        if code not in (p.EMCY_RESET, p.EMCY_SETPOINT_TIMEOUT):
            self.faulted[nid] = True
        elif code == p.EMCY_RESET:
            self.faulted[nid] = False

    def _on_heartbeat(self, can_id: int, data: bytearray, ts: float) -> None:
        nid = can_id - p.HEARTBEAT_BASE
        if len(data) != 1:
            self.stats.malformed_frames += 1
            return
        if data[0] == 0:
            self.booted.add(nid)
        self.last_heartbeat[nid] = self.now

    def on_unknown(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self._known:
            self.stats.unknown_frames += 1

    # -- per cycle ---------------------------------------------------------
    def begin_cycle(self, t: float) -> None:
        self.now = t
        for nid in self.node_ids:
            self._got1[nid] = self._got2[nid] = False

    def sync(self) -> None:
        self.sync_time = self.now
        self.network.send_message(p.SYNC_ID, b"")

    def collect(self, meas_out: F64, health_out: F64) -> None:
        """Fold this cycle's TPDOs into the measurement vector and judge health."""
        hb_limit = 1.5 * self.heartbeat_ms / 1000.0 + 1e-9
        for k, nid in enumerate(self.node_ids):
            ok = self._got1[nid] and self._got2[nid]
            self.misses[nid] = 0 if ok else self.misses[nid] + 1
            t1, t2 = self._tpdo1[nid], self._tpdo2[nid]
            if t1 is not None:
                self.meas[k], self.meas[12 + k] = t1.position_m, t1.spool
            if t2 is not None:
                self.meas[4 + k], self.meas[8 + k] = t2.p_a_pa, t2.p_b_pa
            state = self.status[nid] & p.SW_STATE_MASK
            silent = self.misses[nid] >= self.miss_limit
            hb_old = (
                self.last_heartbeat[nid] >= 0 and self.now - self.last_heartbeat[nid] > hb_limit
            )
            healthy = not (silent or hb_old or self.faulted[nid]) and state == p.STATE_ACTIVE
            if state == p.STATE_FAULT:
                self.faulted[nid] = True
                healthy = False
            was = self.health[k] > 0
            if was and not healthy:
                self.stats.lost_at.setdefault(nid, self.now)
            elif healthy and not was:
                self.stats.recovered_at[nid] = self.now
            self.health[k] = 1.0 if healthy else 0.0
        meas_out[:] = self.meas
        health_out[:] = self.health

    def send_setpoints(self, u_cmd: F64) -> None:
        for k, nid in enumerate(self.node_ids):
            self.network.send_message(p.RPDO1_BASE + nid, p.pack_rpdo1(self.cw, float(u_cmd[k])))

    def send_control_word(self, cw: int) -> None:
        for nid in self.node_ids:
            self.network.send_message(p.RPDO1_BASE + nid, p.pack_rpdo1(cw, 0.0))


# --------------------------------------------------------------------------
# Lockstep segment: both sides in one process, simulation time drives all
# --------------------------------------------------------------------------


def dispatch(
    net: canopen.Network,
    msg: can.Message,
    link: CanDriveLink | None = None,
    counter: list[int] | None = None,
) -> bool:
    """Hand one received frame to a canopen network, screening it first: a
    frame whose length the protocol does not allow is counted and dropped
    (canopen's own handlers would raise on it); a handler that still fails
    on odd content is counted too. Never raises. Returns whether dispatched."""
    want = p.expected_dlc(msg.arbitration_id)
    if link is not None:
        link.on_unknown(msg)
    if msg.is_error_frame or msg.is_remote_frame or (want is not None and msg.dlc != want):
        if link is not None:
            link.stats.malformed_frames += 1
        if counter is not None:
            counter[0] += 1
        return False
    try:
        net.notify(msg.arbitration_id, msg.data, msg.timestamp)
    except Exception:  # a malformed payload must never stop the run
        if link is not None:
            link.stats.malformed_frames += 1
        if counter is not None:
            counter[0] += 1
        return False
    return True


def open_bus(spec: str, **kwargs: Any) -> can.BusABC:
    """``virtual`` / ``virtual:NAME`` or ``socketcan:CHANNEL``."""
    kind, _, channel = spec.partition(":")
    if kind == "virtual":
        return can.Bus(
            interface="virtual", channel=channel or "hvsc", preserve_timestamps=True, **kwargs
        )
    if kind == "socketcan":
        if not channel:
            raise ValueError("socketcan needs a channel, e.g. socketcan:vcan0")
        return can.Bus(interface="socketcan", channel=channel, **kwargs)
    raise ValueError(f"unknown bus {spec!r}: use virtual[:NAME] or socketcan:CHANNEL")


class LockstepSegment:
    """Controller network, drive network and machine on one bus, stepped by
    simulation time; implements the DriveLink protocol of hvsc.closed_loop."""

    def __init__(
        self,
        bus_spec: str,
        machine: Machine,
        half_stroke_m: float,
        bus_params: BusParams | None = None,
        fail_safe: str = "float",
        drive_fault: tuple[int, float] | None = None,
        recv_timeout_s: float = 0.0,
        period_s: float = 1e-3,
    ) -> None:
        self.period_s = period_s
        self.arbiter = Arbiter(bus_params)
        self.clock_t = 0.0
        self.recv_timeout_s = recv_timeout_s
        self._raw_master = open_bus(bus_spec)
        self._raw_drives = open_bus(bus_spec)
        clock = lambda: self.clock_t  # noqa: E731
        self.master_bus = ModeledBus(self._raw_master, self.arbiter, True, clock)
        self.drive_bus = ModeledBus(self._raw_drives, self.arbiter, False, clock)
        self.master_net = canopen.Network(self.master_bus)
        self.drive_net = canopen.Network(self.drive_bus)
        for net in (self.master_net, self.drive_net):
            net.NOTIFIER_CYCLE = 0.02  # quick notifier shutdown after start-up
        self.machine = machine
        self.drive_net.subscribe(p.SYNC_ID, self._machine_sync)
        self.drives = [
            DriveEmulator(n, self.drive_net, machine, half_stroke_m, fail_safe)  # type: ignore[arg-type]
            for n in (1, 2, 3, 4)
        ]
        self.link = CanDriveLink(self.master_net, half_stroke_m=half_stroke_m)
        self.drive_fault = drive_fault
        self.drive_malformed = [0]
        self.k = 0

    def _machine_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        self.machine.sample(self.k)

    def start(self) -> dict[int, dict[str, Any]]:
        """Boot and configure the drives (SDO/NMT through canopen's blocking
        clients on notifier threads), then switch to stepped operation."""
        self.master_net.connect()
        self.drive_net.connect()
        try:
            for d in self.drives:
                d.boot(0.0)
            info = self.link.configure()
            time.sleep(0.05)
        finally:
            for net in (self.master_net, self.drive_net):
                if net.notifier is not None:
                    net.notifier.stop()
                    net.notifier = None
        time.sleep(0.05)
        self._pump(self._raw_drives, self.drive_net, None)
        self._pump(self._raw_master, self.master_net, self.link)
        self.arbiter.passthrough = False
        # Control word sequence DISABLED -> HOLD -> ACTIVE, checked below.
        for cw in (p.CW_ENABLE, p.CW_ENABLE | p.CW_ACTIVE):
            self.link.send_control_word(cw)
            self._deliver()
        return info

    def _pump(
        self,
        raw: can.BusABC,
        net: canopen.Network,
        link: CanDriveLink | None,
        expected: int | None = None,
    ) -> int:
        """Dispatch received frames: ``expected`` of them (waiting up to a
        second for each; they were just delivered), or whatever is queued."""
        n = 0
        while expected is None or n < expected:
            msg = raw.recv(1.0 if expected is not None else 0.0)
            if msg is None:
                if expected is not None:
                    raise StartupError(f"bus delivered {n} of {expected} frames")
                return n
            n += 1
            dispatch(net, msg, link, None if link is not None else self.drive_malformed)
        return n

    def _deliver(self, until: float | None = None) -> list[Any]:
        """Put pending frames on the wire and dispatch each at the other side
        (a frame reaches every socket but its sender's)."""
        records = self.arbiter.flush(until)
        from_controller = sum(1 for r in records if r.node == 0)
        self._pump(self._raw_drives, self.drive_net, None, from_controller)
        self._pump(self._raw_master, self.master_net, self.link, len(records) - from_controller)
        return records

    # -- DriveLink -------------------------------------------------------
    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        self.k = k
        self.clock_t = t
        self.machine.x = x
        if self.drive_fault and t >= self.drive_fault[1] - 1e-12:
            self.drives[self.drive_fault[0] - 1].inject_fault()
        for d in self.drives:
            d.tick(t)
        self.link.begin_cycle(t)
        self.link.sync()
        self.arbiter.babble(t, t + self.period_s)
        # SYNC reaches the drives; they sample and answer.
        self._deliver(until=t + self.period_s)
        self.clock_t = self.arbiter.bus_free_s
        recs = self._deliver(until=t + self.period_s)
        tpdo_ends = [
            r.t_end
            for r in recs
            if p.TPDO1_BASE < r.cob_id <= p.TPDO2_BASE + 0x7F
            and r.cob_id & 0x780 in (p.TPDO1_BASE, p.TPDO2_BASE)
        ]
        if tpdo_ends:
            self.link.stats.sync_to_tpdo_s.append(max(tpdo_ends) - t)
        self.link.collect(meas_out, health_out)

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64) -> None:
        self.clock_t = max(self.arbiter.bus_free_s, t)
        self.link.send_setpoints(u_cmd)
        self._deliver(until=t + self.period_s)
        # The drives applied their previous setpoints at this cycle's SYNC.
        valve_out[:] = self.machine.inputs[0:4]
        bypass_out[:] = self.machine.inputs[7:11]

    def shutdown(self) -> None:
        for b in (self.master_bus, self.drive_bus):
            b.shutdown()
