"""The lockstep bus segment: master, drives and machine on one bus, stepped
by simulation time (implements the DriveLink protocol of the closed loop).

The arbiter puts one frame on the wire at a time, and every node that hears
it has handled it before the next is arbitrated: a frame sent in reaction
(a drive's TPDOs after SYNC, an SDO response, the master's NMT after a
boot-up) is queued at the end of the frame it answers and competes from
then on, and the master's setpoints are queued when the master really
sends them: once this cycle's TPDOs are in (or at its collect deadline),
before any later frame of another node has gone on the wire. So frames
cross the modelled wire in the order a real bus would carry them.

Over the python-can ``virtual`` bus the segment hands each frame to its
receivers in the process (``in_process``): no python-can queue, thread
lock or Message copy per frame; a tap on the channel hears other
python-can nodes there and lets them hear the segment. Over a real
SocketCAN channel every frame goes through the kernel, and each side is
pumped until it has received exactly the frame the arbiter put on the wire
(plus whatever other nodes sent in between, which is handled as it arrives
but never awaited). No wall-clock timeout decides anything; over SocketCAN
a frame the kernel has not delivered within a second is an error of the
machine, not of the run.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import can
import canopen

from engine.hil_params import HilParams
from engine.scenario import EVENT_TOL_S, FaultConfig
from hil import protocol as p
from hil.buses import ScreenCounts, open_bus, screen
from hil.busmodel import OUTSIDE_NODE, Arbiter, BusParams, WireFrame, heard_record
from hil.drive import drive_emulators
from hil.link import CanDriveLink, StartupError
from hil.machine import Machine
from hil.plausibility import ParityCheck, PlausibilityLimits
from plant.params import PlantConfig
from plant.state import U
from plant.types import F64

STARTUP_S = 1.0
"""The start-up runs in [-STARTUP_S, 0) of bus time."""
STARTUP_POLL_S = 1e-3
NODES = (1, 2, 3, 4)


def _key(msg: Any) -> tuple[int, bytes, bool]:
    return msg.arbitration_id, bytes(msg.data), msg.is_extended_id


MAX_FOREIGN_PER_PUMP = 256
"""Frames a pump reads once it has everything it waits for (see LockstepSegment._pump)."""


def collect_window_s(
    period_s: float,
    bitrate: float,
    n_nodes: int = len(NODES),
    fd: bool = False,
    data_bitrate: float = HilParams.data_bitrate,
) -> float:
    """How long after SYNC the master waits at most for the cycle's TPDOs:
    the latest time from which its setpoints (one RPDO per drive; on a CAN
    FD bus, ``fd``, one frame for all) still end before the next SYNC, even
    behind a longest frame of the protocol already on the wire (CAN does not
    pre-empt)."""
    if fd:
        tail_s = p.frame_time_s(p.SETPOINTS_FD_ID, p.SETPOINTS_FD.size, bitrate, True,
                                data_bitrate)  # fmt: skip
        longest = p.frame_time_s(p.TPDO_FD_BASE + 1, p.TPDO_FD.size, bitrate, True, data_bitrate)
        return period_s - tail_s - max(longest, p.frame_bits(8) / bitrate)
    tail_bits = n_nodes * p.frame_bits(p.RPDO1.size) + p.frame_bits(8)
    return period_s - tail_bits / bitrate


class _DriveNetwork(canopen.Network):
    """The drives' canopen network: what the emulators send goes to the
    segment's arbiter (as one of its nodes' frames), not to a python-can bus."""

    def __init__(self, segment: LockstepSegment) -> None:
        super().__init__(None)
        self._segment = segment

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        seg = self._segment
        seg.arbiter.submit_frame("drives", can_id, bytes(data), seg.clock_t, can_id & 0x7F)


class LockstepSegment:
    """Controller, drives and machine on one bus segment."""

    command_delay_cycles = p.SETPOINT_DELAY_CYCLES
    """A setpoint acts from the next SYNC (synchronous RPDOs): the loop's one
    cycle of computation delay is the bus's (engine.closed_loop.DriveLink)."""

    def __init__(
        self,
        bus_spec: str,
        machine: Machine,
        plant: PlantConfig,
        hil: HilParams,
        seed: int = 0,
        fault: FaultConfig | None = None,
        period_s: float = 1e-3,
        in_process: bool | None = None,
    ) -> None:
        self.period_s = period_s
        self.arbiter = Arbiter(
            BusParams(
                bitrate=hil.bitrate,
                faults=hil.faults,
                seed=seed,
                tx_queue_frames=hil.tx_queue_frames,
                data_bitrate=hil.data_bitrate,
                fd=hil.bus == "fd",
            )
        )
        self.arbiter.passthrough = False
        self.fd = fd_bus = hil.bus == "fd"
        self.collect_s = collect_window_s(
            period_s, hil.bitrate, fd=fd_bus, data_bitrate=hil.data_bitrate
        )
        self.clock_t = -STARTUP_S
        self.in_process = bus_spec.startswith("virtual") if in_process is None else in_process
        self.wait_s = 0.0 if bus_spec.startswith("virtual") else 1.0
        self._raw_master: can.BusABC | None = None
        self._raw_drives: can.BusABC | None = None
        self._raw_outside: can.BusABC | None = None
        self._raw_tap: can.BusABC | None = None
        if self.in_process:
            self._raw_tap = open_bus(bus_spec)
        else:
            self._raw_master = open_bus(bus_spec, fd_bus)
            self._raw_drives = open_bus(bus_spec, fd_bus)
            outside = ("foreign", "nmt", "sdo_write")
            if any(f.kind in outside or (f.kind == "spoof" and f.period_s > 0) for f in hil.faults):
                self._raw_outside = open_bus(bus_spec, fd_bus)
        self.drive_net = _DriveNetwork(self)
        self.machine = machine
        self.drive_net.subscribe(p.SYNC_ID, self._machine_sync)
        self.drives = drive_emulators(
            self.drive_net, machine, plant.cylinder.stroke_m, fault or FaultConfig(), fd_bus
        )
        self.link = CanDriveLink(
            self._send_from_master,
            PlausibilityLimits.for_cylinder(plant.cylinder, plant.sensors),
            ParityCheck(plant.geometry, hil.consistency_threshold_m),
            fd=fd_bus,
        )
        self.fault = fault or FaultConfig()
        self.live_faults: list[tuple[int, float]] = []
        """(leg, from t s) of each fault a live client asked for (:meth:`live_drive_fault`)."""
        self.drive_screen = ScreenCounts()
        # Frames each side still has to receive (SocketCAN): key -> their times on the wire.
        self._expect: dict[str, dict[tuple[int, bytes, bool], deque[float]]] = {
            "master": {},
            "drives": {},
        }
        self._waiting = {"master": 0, "drives": 0}
        self._sent_at = 0.0  # wall time the frames waited for went on a real wire
        self.k = 0
        # The cycle's TPDOs by identifier, as the master waits for them.
        bases = (p.TPDO_FD_BASE,) if fd_bus else (p.TPDO1_BASE, p.TPDO2_BASE)
        self._tpdo_bit = {b + n: 1 << (len(bases) * i + j) for i, n in enumerate(NODES)
                          for j, b in enumerate(bases)}  # fmt: skip
        self._tpdo_all = (1 << len(bases) * len(NODES)) - 1
        self._tpdo_seen = 0
        self._tpdo_end: float | None = None
        self._send_at = 0.0
        self._hear = self._hear_in_process if self.in_process else self._hear_socket
        # The receive queues of a python-can virtual channel (ours among them).
        self._tap_peers: list[Any] = getattr(self._raw_tap, "channel", None) or []

    def _send_from_master(self, cob_id: int, data: bytes) -> None:
        self.arbiter.submit_frame("master", cob_id, bytes(data), self.clock_t, 0)

    def _machine_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        self.machine.sample(self.k)

    # -- start-up ----------------------------------------------------------
    def start(self) -> dict[int, dict[str, Any]]:
        """Boot and configure the drives in bus time before t = 0."""
        self.arbiter.bus_free_s = self.clock_t
        for d in self.drives:
            d.boot(self.clock_t)
        for _ in range(5):  # the power-on boot-ups go by before the master resets
            self._poll()
        budget = int(0.45 * STARTUP_S / STARTUP_POLL_S)
        info = self.link.start_up(self._poll, budget)
        while self.clock_t < -4 * STARTUP_POLL_S - 1e-12:
            self._poll()
        # Enable last, so that the setpoint watchdogs see the first SYNC in time.
        for cw in (p.CW_ENABLE, p.CW_ENABLE | p.CW_ACTIVE):
            self.link.send_control_word(cw)
            self._poll()
        for w in self.link.nodes.values():
            w.audit_next = self.link.heartbeat_ms / 1000.0
        while self.clock_t < -STARTUP_POLL_S - 1e-12:
            self._poll()
        self.arbiter.busy_s, self.arbiter.t0 = 0.0, None
        bad = [d.id for d in self.drives if d.state != p.STATE_ACTIVE]
        if bad:
            raise StartupError(f"drive(s) {bad} did not reach ACTIVE")
        return info

    def _poll(self) -> float:
        self.clock_t += STARTUP_POLL_S
        for d in self.drives:
            d.tick(self.clock_t)
        self.link.now = self.clock_t
        self.link.sdo.poll(self.clock_t)
        self._run_wire(self.clock_t)
        return self.clock_t

    # -- the wire ------------------------------------------------------------
    def _run_wire(self, until: float, collecting: bool = False) -> None:
        """Put pending frames on the wire, one at a time, until ``until``;
        each is handled by every node that hears it before the next is
        arbitrated. ``collecting``: stop as soon as the master has every
        TPDO of the cycle (it computes and sends its setpoints then)."""
        if self._raw_tap is not None:
            self._hear_others()
        step, hear = self.arbiter.step, self._hear
        while True:
            f = step(until)
            if f is None:
                return
            hear(f)
            if collecting and self._tpdo_seen == self._tpdo_all:
                return

    def _to_master(self, f: Any) -> None:
        cls = self.link.receive(f)
        bit = self._tpdo_bit.get(f.arbitration_id)
        if bit is not None and cls != "foreign":  # foreign: not of the bus's frame format
            self._tpdo_seen |= bit

    def _hear_in_process(self, f: WireFrame) -> None:
        node = f.node
        t = f.timestamp
        if t > self.clock_t:
            self.clock_t = t
        if node == 0 or node == OUTSIDE_NODE:
            screen(self.drive_net, f, self.drive_screen, self.fd)
        if node != 0:  # _to_master, inline (every frame of a drive)
            bit = self._tpdo_bit.get(f.arbitration_id)
            if bit is not None and node != OUTSIDE_NODE:
                self._tpdo_end = t  # a drive's TPDO: the SYNC-to-TPDO latency
            if self.link.receive(f) != "foreign" and bit is not None:
                self._tpdo_seen |= bit
        if len(self._tap_peers) > 1:  # other python-can nodes on the channel hear the bus
            self._raw_tap.send(f.message())  # type: ignore[union-attr]

    def _hear_others(self) -> None:
        """Frames of other python-can nodes on the channel (not modelled: they
        arrive when read), handed to both sides."""
        tap = self._raw_tap
        assert tap is not None
        q = getattr(tap, "queue", None)
        if q is not None and not q.queue:
            return  # python-can's virtual bus: nothing waiting
        for _ in range(MAX_FOREIGN_PER_PUMP):
            msg = tap.recv(0.0)
            if msg is None:
                return
            self.arbiter.records.append(heard_record(msg, self.clock_t))
            screen(self.drive_net, msg, self.drive_screen, self.fd)
            self._to_master(msg)

    def _hear_socket(self, f: WireFrame) -> None:
        if f.node not in (0, OUTSIDE_NODE) and f.arbitration_id in self._tpdo_bit:
            self._tpdo_end = f.timestamp
        key = (f.arbitration_id, f.data, f.is_extended_id)
        for side in ("master", "drives"):
            if (side == "master") != (f.node == 0) or f.node == OUTSIDE_NODE:
                self._expect[side].setdefault(key, deque()).append(f.timestamp)
                self._waiting[side] += 1
        raw = {"master": self._raw_master, "drives": self._raw_drives}.get(f.target)
        (raw or self._raw_outside).send(f.message())  # type: ignore[union-attr]
        self._sent_at = time.time()  # the clock of SocketCAN's receive timestamps
        self._pump(self._raw_drives, "drives")  # type: ignore[arg-type]
        self._pump(self._raw_master, "master")  # type: ignore[arg-type]
        self._drain_outside()

    def _pump(self, raw: can.BusABC, side: str) -> None:
        expect = self._expect[side]
        idle = 0
        while True:
            waiting = self._waiting[side]
            if not waiting:
                # Foreign traffic (another node flooding a real bus) can arrive as
                # fast as a slow machine reads it: take a bounded share per pump
                # and leave the rest in the socket for the next one, or the
                # lockstep would never get past this loop.
                idle += 1
                if idle > MAX_FOREIGN_PER_PUMP:
                    return
            msg = raw.recv(self.wait_s if waiting else 0.0)
            if msg is None:
                if waiting:
                    raise StartupError(f"the bus did not deliver {waiting} frame(s) to the {side}")
                return
            times = expect.get(_key(msg))
            if (
                waiting
                and not times
                and self.wait_s
                and msg.timestamp > self._sent_at + self.wait_s
            ):
                # A socket delivers in wire order: a frame that went on the wire
                # a second after the awaited ones means the kernel dropped them
                # (receive queue overflow); a flooding node would keep this loop
                # busy for ever.
                raise StartupError(
                    f"the bus lost {waiting} frame(s) to the {side}: other nodes' traffic "
                    "overflowed the socket's receive queue"
                )
            own = times is not None and len(times) > 0
            if times:
                # One of the segment's own frames: it arrives at its wire time.
                self.clock_t = max(self.clock_t, times.popleft())
                self._waiting[side] -= 1
                if not times:
                    del expect[_key(msg)]
            if side == "master":
                if not own:  # another node's frame (both sides hear it: record it once)
                    self.arbiter.records.append(heard_record(msg, self.clock_t))
                self._to_master(msg)
            else:
                screen(self.drive_net, msg, self.drive_screen, self.fd)

    def _drain_outside(self) -> None:
        if self._raw_outside is not None:
            while self._raw_outside.recv(0.0) is not None:
                pass

    def live_nmt(self, command: int, node: int, t: float) -> str | None:
        """An NMT command from outside the protocol at ``t`` (a live client,
        engine.closed_loop.LiveControl.nmt): the frame a scenario ``nmt``
        fault sends, submitted by the outside node."""
        from engine.hil_params import BusFault
        from hil.busmodel import one_shot_frame

        if not self.in_process and self._raw_outside is None:
            return "nmt: over a real bus only with an outside node (a scenario nmt fault)"
        msg = one_shot_frame(
            BusFault(kind="nmt", command=command, target=node, start_s=max(t, 0.0))
        )
        self.arbiter.submit(None, msg, t, OUTSIDE_NODE)
        return None

    def live_drive_fault(self, leg: int, fail_safe: str, t: float) -> str | None:
        """An internal fault of drive ``leg`` from ``t`` on (a live client,
        engine.closed_loop.LiveControl.drive_fault), latched as the
        scenario's is: the master learns of it from the bus. The drive's
        fail-safe is its build (the master read it at start-up): a request
        for the other one is refused."""
        built = self.drives[leg - 1].fail_safe
        if fail_safe != built:
            return (f"drive_fault: drive {leg} is built to {built} on a fault (its fault "
                    f"reaction, read by the master at start-up), not to {fail_safe}")  # fmt: skip
        self.live_faults.append((leg, t))
        return None

    # -- DriveLink -------------------------------------------------------
    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        # The loop's times are numpy scalars: as a Python float the same
        # number, but every time the bus, the drives and the master derive
        # from it costs float arithmetic, not numpy's, and pickles as one
        # (the frame records' times; measured, 0.3 s of a 10 s run's pickling).
        t = float(t)
        self.k = k
        self.clock_t = t
        self.machine.x = x
        leg = self.fault.failed_leg(t)
        if leg:
            self.drives[leg - 1].inject_fault()
        for leg, t_on in self.live_faults:
            if t >= t_on - EVENT_TOL_S:
                self.drives[leg - 1].inject_fault()
        for d in self.drives:
            d.tick(t)
        self.link.begin_cycle(t)
        self._tpdo_seen, self._tpdo_end = 0, None
        self.link.sync()
        self.arbiter.inject(t, t + self.period_s)
        deadline = t + self.collect_s
        self._run_wire(deadline, collecting=True)
        # The master computes and sends once it has the cycle's TPDOs, at the
        # latest at its deadline.
        self._send_at = self.clock_t if self._tpdo_seen == self._tpdo_all else deadline
        if self._tpdo_end is not None:
            self.link.stats.sync_to_tpdo_s.append(self._tpdo_end - t)
        self.link.collect(meas_out, health_out)

    def write(self, u_cmd: F64, t: float, valve_out: F64, bypass_out: F64, hold_out: F64) -> None:
        t = float(t)  # (see read)
        self.clock_t = self._send_at
        self.link.send_setpoints(u_cmd)
        self._run_wire(t + self.period_s)
        # The drives applied their previous setpoints at this cycle's SYNC.
        valve_out[:] = self.machine.inputs[U.valve : U.valve + 4]
        bypass_out[:] = self.machine.inputs[U.bypass : U.bypass + 4]
        hold_out[:] = self.machine.inputs[U.hold : U.hold + 4]

    def shutdown(self) -> None:
        for b in (self._raw_master, self._raw_drives, self._raw_outside, self._raw_tap):
            if b is not None:
                b.shutdown()
