"""The lockstep bus segment: master, drives and machine on one bus, stepped
by simulation time (implements the DriveLink protocol of the closed loop).

Determinism comes from the arbiter: it knows every frame it put on the
wire, so each side is pumped until it has received exactly those (plus
whatever other nodes on a real bus sent in between, which is handled as it
arrives but never awaited). No wall-clock timeout decides anything; over a
real SocketCAN channel a frame the kernel has not delivered within a second
is an error of the machine, not of the run.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import can
import canopen
import numpy as np
from numpy.typing import NDArray

from engine.hil_params import HilParams
from engine.scenario import FaultConfig
from hil import protocol as p
from hil.buses import ScreenCounts, open_bus, screen
from hil.busmodel import OUTSIDE_NODE, Arbiter, BusParams, FrameRecord, ModeledBus
from hil.drive import drive_emulators
from hil.link import CanDriveLink, StartupError
from hil.machine import Machine
from hil.plausibility import ParityCheck, PlausibilityLimits
from plant.params import PlantConfig

F64 = NDArray[np.float64]
STARTUP_S = 1.0
"""The start-up runs in [-STARTUP_S, 0) of bus time."""
STARTUP_POLL_S = 1e-3


def _provokes_reply(rec: FrameRecord) -> bool:
    """Frames another node answers at once: SYNC (the drives' TPDOs), NMT
    (boot-up), SDO requests and responses (the next segment, the next job)."""
    cob = rec.cob_id
    return cob in (p.SYNC_ID, p.NMT_ID) or cob & 0x780 in (p.SDO_RX_BASE, p.SDO_TX_BASE)


def _key(msg: can.Message) -> tuple[int, bytes, bool]:
    return msg.arbitration_id, bytes(msg.data), msg.is_extended_id


MAX_FOREIGN_PER_PUMP = 256
"""Frames a pump reads once it has everything it waits for (see LockstepSegment._pump)."""


class LockstepSegment:
    """Controller, drives and machine on one bus segment."""

    def __init__(
        self,
        bus_spec: str,
        machine: Machine,
        plant: PlantConfig,
        hil: HilParams,
        seed: int = 0,
        fault: FaultConfig | None = None,
        period_s: float = 1e-3,
    ) -> None:
        self.period_s = period_s
        self.arbiter = Arbiter(
            BusParams(
                bitrate=hil.bitrate,
                faults=hil.faults,
                seed=seed,
                tx_queue_frames=hil.tx_queue_frames,
            )
        )
        self.clock_t = -STARTUP_S
        self.wait_s = 0.0 if bus_spec.startswith("virtual") else 1.0
        self._raw_master = open_bus(bus_spec)
        self._raw_drives = open_bus(bus_spec)
        self._raw_outside: can.BusABC | None = None
        if any(f.kind in ("foreign", "nmt", "sdo_write") or (f.kind == "spoof" and f.period_s > 0)
               for f in hil.faults):  # fmt: skip
            self._raw_outside = open_bus(bus_spec)
            self.arbiter.outside = self._raw_outside
        clock = lambda: self.clock_t  # noqa: E731
        self.master_bus = ModeledBus(self._raw_master, self.arbiter, True, clock)
        self.drive_bus = ModeledBus(self._raw_drives, self.arbiter, False, clock)
        self.drive_net = canopen.Network(self.drive_bus)
        self.machine = machine
        self.drive_net.subscribe(p.SYNC_ID, self._machine_sync)
        self.drives = drive_emulators(
            self.drive_net, machine, plant.cylinder.stroke_m, fault or FaultConfig()
        )
        self.link = CanDriveLink(
            self._send_from_master,
            PlausibilityLimits.for_cylinder(plant.cylinder, plant.sensors),
            ParityCheck(plant.geometry, hil.consistency_threshold_m),
        )
        self.fault = fault or FaultConfig()
        self.drive_screen = ScreenCounts()
        # Frames each side still has to receive: key -> their times on the wire.
        self._expect: dict[str, dict[tuple[int, bytes, bool], deque[float]]] = {
            "master": {},
            "drives": {},
        }
        self._waiting = {"master": 0, "drives": 0}
        self._sent_at = 0.0  # wall time the frames waited for went on a real wire
        self.k = 0

    def _send_from_master(self, cob_id: int, data: bytes) -> None:
        self.master_bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def _machine_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        self.machine.sample(self.k)

    # -- start-up ----------------------------------------------------------
    def start(self) -> dict[int, dict[str, Any]]:
        """Boot and configure the drives in bus time before t = 0."""
        self.arbiter.passthrough = False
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
        self._deliver(self.clock_t)
        return self.clock_t

    # -- the wire ------------------------------------------------------------
    def _deliver(self, until: float) -> list[FrameRecord]:
        """Put pending frames on the wire until ``until`` and hand each to the
        sides that hear it before the next one is arbitrated, so that frames
        sent in reaction compete for the bus from the moment they are sent."""
        out: list[FrameRecord] = []
        while True:
            recs = self.arbiter.flush(until, stop_after=_provokes_reply)
            if not recs:
                return out
            out += recs
            for r in recs:
                key = (r.cob_id, r.data, r.extended)
                for side in ("master", "drives"):
                    if (side == "master") != (r.node == 0) or r.node == OUTSIDE_NODE:
                        self._expect[side].setdefault(key, deque()).append(r.t_end)
                        self._waiting[side] += 1
            self._sent_at = time.time()  # the clock of SocketCAN's receive timestamps
            self._pump(self._raw_drives, "drives")
            self._pump(self._raw_master, "master")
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
            if times:
                # One of the segment's own frames: it arrives at its wire time.
                self.clock_t = max(self.clock_t, times.popleft())
                self._waiting[side] -= 1
                if not times:
                    del expect[_key(msg)]
            if side == "master":
                self.link.receive(msg)
            else:
                screen(self.drive_net, msg, self.drive_screen)

    def _drain_outside(self) -> None:
        if self._raw_outside is not None:
            while self._raw_outside.recv(0.0) is not None:
                pass

    # -- DriveLink -------------------------------------------------------
    def read(self, x: F64, k: int, t: float, meas_out: F64, health_out: F64) -> None:
        self.k = k
        self.clock_t = t
        self.machine.x = x
        leg = self.fault.failed_leg(t)
        if leg:
            self.drives[leg - 1].inject_fault()
        for d in self.drives:
            d.tick(t)
        self.link.begin_cycle(t)
        self.link.sync()
        self.arbiter.inject(t, t + self.period_s)
        recs = self._deliver(until=t + self.period_s)
        tpdo_ends = [
            r.t_end
            for r in recs
            if r.cob_id & 0x780 in (p.TPDO1_BASE, p.TPDO2_BASE) and 1 <= r.cob_id & 0x7F <= 4
            and r.node != OUTSIDE_NODE
        ]  # fmt: skip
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
        for b in (self.master_bus, self.drive_bus, self._raw_outside):
            if b is not None:
                b.shutdown()
