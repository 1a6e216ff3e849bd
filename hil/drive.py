"""Emulated cylinder drive: a CANopen node (canopen.LocalNode from the EDS)
with a CiA 408 style device state machine in front of one cylinder.

* NMT: boot-up on start, heartbeat every 0x1017 ms *of simulation or bus
  time* (ticked by the owner, so lockstep runs stay deterministic).
* Device states INIT, DISABLED, HOLD, ACTIVE, FAULT from the control word,
  reported in the status word. Only ACTIVE follows the spool setpoint;
  HOLD and DISABLED centre the spool; FAULT goes to the fail-safe (bypass
  open, "float", or spool centred, "block").
* Watchdogs on the drive's own clock, checked at every tick (not only at
  SYNC: a master that is silent, bus-off or drowned out by a babbling node
  sends no SYNC either): no RPDO for 0x2000 ms (EMCY 0x8250), or no
  heartbeat of the master for its consumer time 0x1016.1 (EMCY 0x8130)
  -> HOLD, spool centred at once. While the master's heartbeat is missing
  no setpoint makes the drive ACTIVE again, and no fault reset is taken.
* Setpoints from one producer only: a synchronous RPDO (CiA 301) is
  actuated at the next SYNC, control word included. A second RPDO in one
  SYNC period (another node sends on the drive's identifier) means neither
  is actuated, whichever came first: the drive goes to HOLD at once (EMCY
  0xFF03) and the next period starts afresh. So a forged frame sent ahead
  of the master's cannot enable the drive or reset its fault.
* On SYNC (NMT operational): apply the last setpoint, sample the sensors
  and send TPDO1 and TPDO2. Over-pressure and end-stop contact fault the
  drive with an EMCY.
* FAULT is left only by a fault-reset edge of the control word (CiA 402
  style), and only once the fault's cause is gone: the chambers below the
  supply pressure after an over-pressure, the piston off the end stop; an
  internal fault (``inject_fault``) is latched. A refused reset leaves the
  drive in FAULT, its fail-safe unchanged.
* Frames it cannot use (wrong length) are counted in 0x2001, never fatal.
* On a CAN FD bus (``fd``, docs/can_fd.md) it sends one FD TPDO with an E2E
  counter and CRC per SYNC, and takes its slot of the master's setpoint
  frame (0x200); a setpoint frame whose CRC fails, or whose counter repeats
  or steps back (a replay), is not applied and is counted in 0x2001.

Cyclic PDOs are packed with struct straight from hil.protocol's mapping
rather than through canopen's PDO objects (see the closing note of the HIL
issue for the measured cost); SDO, NMT and the object dictionary are
canopen's.
"""

from __future__ import annotations

import functools
import os
import pickle
from typing import Literal

import canopen
from canopen.nmt import NmtSlave

from engine.scenario import FaultConfig
from hil import protocol as p
from hil.device_files import DATA_DIR, EDS_FD_NAME, EDS_NAME
from hil.e2e import E2E_BACK, E2E_REPEATED, CounterCheck
from hil.machine import Machine
from plant.hydraulics import CylinderParams

EPS_S = 1e-9
OVER_PRESSURE_SHARE = 0.75
"""Where between supply and relief pressure the drive's over-pressure trip
sits: above anything the supply alone produces, below the relief valve's
setting, so that a cylinder driven against the relief valve faults first
(22.5 MPa for the default 21 MPa supply, 23 MPa relief)."""


def over_pressure_limit_pa(cyl: CylinderParams) -> float:
    """The drive's over-pressure trip (Pa) from its cylinder's supply and relief pressures."""
    supply, relief = cyl.supply_pressure_pa, cyl.relief_pressure_pa
    return supply + OVER_PRESSURE_SHARE * (relief - supply)


SDO_BLOCK_DOWNLOAD = 0xC0
"""Client command specifier (bits 5-7 of byte 0) of an SDO block download (CiA 301)."""
SDO_ABORT_COMMAND_SPECIFIER = 0x05040001
"""CiA 301 abort code: client/server command specifier not valid or unknown."""


def object_dictionary(path: os.PathLike[str] | str, node_id: int) -> canopen.ObjectDictionary:
    """The EDS's object dictionary for ``node_id``, a drive's own copy: the
    file is parsed once per node id (7.7 ms; four drives a HIL run) and each
    drive gets it unpickled (0.3 ms), as canopen.import_od would build it."""
    st = os.stat(path)
    od = pickle.loads(_pickled_od(os.fspath(path), node_id, st.st_mtime_ns, st.st_size))
    assert isinstance(od, canopen.ObjectDictionary)
    return od


@functools.lru_cache(maxsize=16)
def _pickled_od(path: str, node_id: int, mtime_ns: int, size: int) -> bytes:
    del mtime_ns, size  # (the key: a file written anew is parsed anew)
    return pickle.dumps(canopen.import_od(path, node_id))


class _SimTimeNmtSlave(NmtSlave):
    """canopen's NMT slave, but with the heartbeat ticked by the emulator
    instead of a wall-clock periodic task, and resets that boot the node."""

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self._heartbeat_time_ms = heartbeat_time_ms

    def stop_heartbeat(self) -> None:
        self._heartbeat_time_ms = 0

    def update_heartbeat(self) -> None:
        pass

    def on_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        cmd, node = data[0], data[1]
        if node not in (0, self.id):
            return
        before = self._state
        if cmd in (p.NMT_RESET_NODE, p.NMT_RESET_COMMUNICATION):
            if self.on_reset is not None:
                self.on_reset(cmd)
            self.send_command(0x81)  # INITIALISING: sends the boot-up message
            self.send_command(0x80)  # then PRE-OPERATIONAL
            self.start_heartbeat(int(self._local_node.sdo[0x1017].raw))  # type: ignore[union-attr,unused-ignore]
        elif cmd in (p.NMT_START, p.NMT_STOP, p.NMT_PRE_OPERATIONAL):
            super().on_command(can_id, data, timestamp)
        if self.on_state is not None and self._state != before:
            self.on_state(before, self._state)

    on_reset = None
    on_state = None


class DriveEmulator:
    """One drive on a canopen Network, acting on leg ``node_id - 1`` of a Machine."""

    def __init__(
        self,
        node_id: int,
        network: canopen.Network,
        machine: Machine,
        half_stroke_m: float,
        fail_safe: Literal["float", "block"] = "float",
        fd: bool = False,
        load_holding: bool = False,
    ) -> None:
        self.id = node_id
        self.fd = fd
        self.leg = node_id - 1
        self.machine = machine
        self.half_stroke_m = half_stroke_m
        self.fail_safe = fail_safe
        self.load_holding = load_holding
        """Built with load-holding valves: its "block" closes them (FaultConfig.load_holding)."""
        self.over_pressure_pa = over_pressure_limit_pa(machine.plant.config.cylinder)
        """Chamber pressure above which the drive faults (EMCY 0xFF01), Pa."""
        self.reset_below_pa = machine.plant.config.cylinder.supply_pressure_pa
        """After an over-pressure fault, a fault reset is accepted once both
        chambers are below this (the supply pressure: no longer compressed), Pa."""
        self.fault_code = 0
        """EMCY code of the fault the drive is in (0: none)."""
        self.resets_refused = 0
        node = canopen.LocalNode(
            node_id, object_dictionary(DATA_DIR / (EDS_FD_NAME if fd else EDS_NAME), node_id)
        )
        nmt = _SimTimeNmtSlave(node_id, node)
        node._write_callbacks = [cb for cb in node._write_callbacks if cb != node.nmt.on_write]
        node.nmt = nmt
        node.add_write_callback(nmt.on_write)
        nmt.on_reset = self._on_reset  # type: ignore[assignment]
        nmt.on_state = self._on_nmt_state  # type: ignore[assignment]
        self.node = node
        network.add_node(node)
        # In STOPPED a CiA 301 node serves no SDO: screen the server's requests.
        network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
        network.subscribe(node.sdo.rx_cobid, self._on_sdo_request)
        nmt.network = network
        self.network = network
        network.subscribe(p.SYNC_ID, self.on_sync)
        if fd:
            network.subscribe(p.SETPOINTS_FD_ID, self.on_setpoints_fd)
        else:
            network.subscribe(p.RPDO1_BASE + node_id, self.on_rpdo)
        self.tpdo_counter = 0
        """E2E counter of the next FD TPDO."""
        self.setpoint_counter = CounterCheck()
        network.subscribe(p.HEARTBEAT_BASE + p.MASTER_NODE_ID, self.on_master_heartbeat)
        self.state = p.STATE_INIT
        self.control_word = 0
        self.setpoint = 0.0
        self.last_setpoint_t = -1.0
        self.timed_out = False
        self.malformed = 0
        self.now = 0.0
        self._next_heartbeat = 0.0
        self.emcy_sent: list[tuple[float, int]] = []
        self.fail_safe_at: list[tuple[float, str]] = []
        """(drive time s, why) of every fail-safe hold the drive's own checks took."""
        self.fail_safe_since: list[float] = []
        """Per hold of ``fail_safe_at``: the drive time its expired watchdog
        counted from (the last setpoint taken; the master's last heartbeat
        heard), or the hold's own time when no watchdog expired."""
        self.timeout_s = 0.0
        self.consumer_node = 0
        self.consumer_s = 0.0
        """Consumer heartbeat time of the master (0x1016.1; 0: not watched), s."""
        self.master_heartbeat_t = -1.0
        """When the master's heartbeat was last heard (-1: not yet; the watch starts with it)."""
        self.rpdos_in_period = -1
        """RPDOs since the last SYNC (-1: no SYNC since the drive became operational)."""
        self.pending: tuple[int, float] | None = None
        """(control word, setpoint) of the period's one RPDO, actuated at the next SYNC."""
        self.second_producer = False
        self._load_settings()
        node.add_write_callback(self._on_write)
        node.add_read_callback(self._on_read)

    def _load_settings(self) -> None:
        """The watchdog settings from the object dictionary (at power on and reset)."""
        sdo = self.node.sdo
        self.timeout_s = float(sdo[0x2000].raw) / 1000.0  # type: ignore[union-attr,unused-ignore]
        self._set_consumer(int(sdo[0x1016][1].raw))  # type: ignore[union-attr,index,unused-ignore]
        self.master_heartbeat_t = -1.0

    def _set_consumer(self, entry: int) -> None:
        self.consumer_node = (entry >> 16) & 0x7F
        self.consumer_s = (entry & 0xFFFF) / 1000.0 if self.consumer_node else 0.0

    def _on_write(
        self, index: int, subindex: int = 0, od: object = None, data: bytes = b"", **_: object
    ) -> None:
        if index == 0x2000:
            self.timeout_s = int.from_bytes(bytes(data[:2]), "little") / 1000.0
        elif index == 0x1016 and subindex == 1:
            self._set_consumer(int.from_bytes(bytes(data[:4]), "little"))
            self.master_heartbeat_t = -1.0  # the watch starts with the next heartbeat (CiA 301)

    # -- NMT --------------------------------------------------------------
    def boot(self, t: float) -> None:
        """Power on: INIT -> PRE-OPERATIONAL with the boot-up message."""
        self.now = t
        self.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(0x80)  # then PRE-OPERATIONAL, heartbeat from 0x1017
        self.state = p.STATE_DISABLED
        self.machine.set_valve(self.leg, 0.0, 0.0)
        self._next_heartbeat = t

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        """The fault reaction is the drive's build, not a stored setting: a
        reset does not change it."""
        if index == p.FAULT_REACTION_INDEX:
            block = self.fail_safe == "block"
            return p.FAULT_REACTION_BLOCK if block else p.FAULT_REACTION_FLOAT
        return None

    def _on_reset(self, cmd: int) -> None:
        """Reset node restores every object to its EDS default, reset
        communication the communication profile (0x1000-0x1FFF)."""
        store = self.node.data_store
        for index in list(store):
            if cmd == p.NMT_RESET_NODE or 0x1000 <= index <= 0x1FFF:
                del store[index]
        self._load_settings()
        self._go_safe()
        self.control_word = 0
        self.setpoint = 0.0
        self.timed_out = False
        self.second_producer = False
        self.pending = None
        self._next_heartbeat = self.now
        self.tpdo_counter = 0
        self.setpoint_counter.reset()

    def _on_nmt_state(self, before: int, after: int) -> None:
        """Leaving OPERATIONAL: stop following setpoints and centre the spool at
        once (the valve's own fail-safe), not at the next SYNC, which a
        non-operational node ignores; the heartbeat shows the new state."""
        if before == p.NMT_OPERATIONAL and after != p.NMT_OPERATIONAL:
            self._go_safe()
        self.rpdos_in_period = -1
        self.pending = None
        self._next_heartbeat = self.now  # report the change with the next tick

    def _go_safe(self) -> None:
        if self.state != p.STATE_FAULT:
            self.state = p.STATE_DISABLED
            self.machine.set_valve(self.leg, 0.0, 0.0)
        else:
            self._fail_safe_valve()

    def _fail_safe_valve(self) -> None:
        """The fault reaction's valve: bypass open (float) or spool centred
        (block), with the load-holding valves closed if the drive has them."""
        block = self.fail_safe == "block"
        hold = 1.0 if block and self.load_holding else 0.0
        self.machine.set_valve(self.leg, 0.0, 0.0 if block else 1.0, hold)

    def _on_sdo_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt._state == p.NMT_STOPPED:
            return
        if len(data) == 8 and data[0] & 0xE0 == SDO_BLOCK_DOWNLOAD:
            # Not supported (as canopen's server), answered on the bus with an
            # abort for the object named; canopen would also log an error line
            # for each, which another node's traffic turns into console noise.
            server = self.node.sdo
            server._index = int.from_bytes(bytes(data[1:3]), "little")
            server._subindex = data[3]
            server.abort(SDO_ABORT_COMMAND_SPECIFIER)
            return
        self.node.sdo.on_request(can_id, data, timestamp)

    def inject_fault(self, code: int = p.EMCY_INTERNAL) -> None:
        """An internal drive fault (e.g. valve electronics): FAULT with its EMCY."""
        self._fault(code)

    @property
    def nmt_state(self) -> int:
        return int(self.node.nmt._state)

    @property
    def operational(self) -> bool:
        return self.nmt_state == p.NMT_OPERATIONAL

    def tick(self, t: float) -> None:
        """Advance the drive's clock: its watchdogs are checked and heartbeats
        are due by ``t``."""
        self.now = t
        self._watch()
        period = float(self.node.nmt._heartbeat_time_ms) / 1000.0
        if period > 0 and t + 1e-12 >= self._next_heartbeat:
            self.network.send_message(p.HEARTBEAT_BASE + self.id, bytes([self.node.nmt._state]))
            self._next_heartbeat = t + period

    # -- watchdogs ----------------------------------------------------------
    def master_alive(self) -> bool:
        """The master's heartbeat is not overdue (or not watched, or not yet heard)."""
        t_hb = self.master_heartbeat_t
        return self.consumer_s <= 0 or t_hb < 0 or self.now - t_hb <= self.consumer_s + EPS_S

    def _watch(self) -> None:
        """The time-based watchdogs of an ACTIVE drive (every tick)."""
        if self.state != p.STATE_ACTIVE or self.node.nmt._state != p.NMT_OPERATIONAL:
            return
        now = self.now
        if self.timeout_s > 0 and now - self.last_setpoint_t > self.timeout_s + EPS_S:
            self.timed_out = True
            self._hold(p.EMCY_SETPOINT_TIMEOUT, "setpoint timeout", self.last_setpoint_t)
            return
        # master_alive, inline (twice a cycle per drive)
        t_hb, limit = self.master_heartbeat_t, self.consumer_s
        if not (limit <= 0 or t_hb < 0 or now - t_hb <= limit + EPS_S):
            self._hold(p.EMCY_HEARTBEAT, "master heartbeat lost", t_hb)

    def _hold(self, code: int, why: str, since: float | None = None) -> None:
        """Fail-safe hold: an ACTIVE drive to HOLD with the spool centred now
        (not at the next SYNC, which may never come), and the EMCY saying
        why. A drive already safe stays as it is: DISABLED is not enabled,
        FAULT keeps its fail-safe valve. A setpoint received before the hold
        is dropped: the hold is the newer decision."""
        self.pending = None
        self._stop_following()
        self.fail_safe_at.append((self.now, why))
        self.fail_safe_since.append(self.now if since is None else since)
        self.node.emcy.send(code, 0x10)
        self.emcy_sent.append((self.now, code))

    def _stop_following(self) -> None:
        if self.state == p.STATE_FAULT:
            return
        if self.state == p.STATE_ACTIVE:
            self.state = p.STATE_HOLD
        self.machine.set_valve(self.leg, 0.0, 0.0)

    def on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.consumer_node == p.MASTER_NODE_ID and len(data) == 1:
            self.master_heartbeat_t = self.now

    # -- device state machine ---------------------------------------------
    def _apply_control_word(self, cw: int) -> None:
        prev = self.control_word
        self.control_word = cw
        if self.state == p.STATE_FAULT:
            if cw & p.CW_RESET_FAULT and not prev & p.CW_RESET_FAULT:
                if self.fault_present():
                    self.resets_refused += 1
                    return
                self.state = p.STATE_DISABLED
                self.fault_code = 0
                self.node.emcy.reset()
            return
        if not cw & p.CW_ENABLE:
            self.state = p.STATE_DISABLED
        elif cw & p.CW_ACTIVE:
            self.state = p.STATE_ACTIVE
        else:
            self.state = p.STATE_HOLD

    def fault_present(self) -> bool:
        """Whether the cause of the drive's fault is still there (a fault
        reset is refused): over-pressure until both chambers are below the
        supply pressure, the end stop until the piston is off it; any other
        fault (internal) is latched."""
        pos, pa, pb, _ = self.machine.reading(self.leg)
        if self.fault_code == p.EMCY_OVER_PRESSURE:
            return max(pa, pb) >= self.reset_below_pa
        if self.fault_code == p.EMCY_END_STOP:
            return abs(pos) > self.half_stroke_m
        return True

    def _fault(self, code: int) -> None:
        if self.state != p.STATE_FAULT:
            self.fault_code = code
            self.state = p.STATE_FAULT
            self.node.sdo[0x1001].raw = 0x01  # type: ignore[union-attr,unused-ignore]
            self.node.emcy.send(code, 0x01)
            self.emcy_sent.append((self.now, code))

    def status_word(self) -> int:
        sw = self.state & p.SW_STATE_MASK
        if self.timed_out:
            sw |= p.SW_SETPOINT_TIMEOUT
        t_hb, limit = self.master_heartbeat_t, self.consumer_s  # master_alive, inline
        if not (limit <= 0 or t_hb < 0 or self.now - t_hb <= limit + EPS_S):
            sw |= p.SW_MASTER_LOST
        if self.second_producer:
            sw |= p.SW_SECOND_PRODUCER
        return sw

    # -- frames -----------------------------------------------------------
    def _count_malformed(self) -> None:
        self.malformed += 1
        self.node.data_store.setdefault(0x2001, {})[0] = self.malformed.to_bytes(4, "little")

    def on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != p.RPDO1.size:
            self._count_malformed()
            return
        if self.node.nmt._state == p.NMT_OPERATIONAL:
            self._take_setpoint(*p.unpack_rpdo1(data))  # (struct reads the bytearray as it is)

    def on_setpoints_fd(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """This drive's slot of the master's FD setpoint frame, after its E2E check."""
        if len(data) != p.SETPOINTS_FD.size:
            self._count_malformed()
            return
        if not self.operational:
            return
        cw, sp, counter, crc_ok = p.unpack_setpoint_fd(bytes(data), self.id)
        if not crc_ok or self.setpoint_counter.check(counter) in (E2E_REPEATED, E2E_BACK):
            self._count_malformed()
            return
        self._take_setpoint(cw, sp)

    def _take_setpoint(self, cw: int, sp: float) -> None:
        if self.rpdos_in_period >= 0:
            self.rpdos_in_period += 1
            if self.rpdos_in_period > 1:
                # The master sends one setpoint per SYNC period: a second one
                # means another producer, and the drive cannot tell which is
                # the master's. Neither is followed in this period.
                self.pending = None
                if not self.second_producer:
                    self.second_producer = True
                    self._hold(p.EMCY_SECOND_PRODUCER, "second setpoint producer")
                else:
                    self._stop_following()
                return
        self.last_setpoint_t = self.now
        if self.timed_out:
            self.timed_out = False
        if self.rpdos_in_period < 0:
            self._actuate(cw, sp)  # no SYNC yet: no period to judge it by
        else:
            self.pending = (cw, sp)

    def _actuate(self, cw: int, sp: float) -> None:
        """Follow one setpoint and its control word."""
        if not self.master_alive():
            # No setpoint is followed, and no fault reset taken (the fault's
            # fail-safe stays), while the master is missing.
            cw &= ~(p.CW_ACTIVE | p.CW_RESET_FAULT)
        self.setpoint = max(-1.0, min(1.0, sp))
        self._apply_control_word(cw)

    def on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt._state != p.NMT_OPERATIONAL:
            return
        if self.rpdos_in_period == 1 and self.second_producer:
            self.second_producer = False  # a period with the master's setpoint alone
        if self.pending is not None:
            self._actuate(*self.pending)
            self.pending = None
        self.rpdos_in_period = 0
        self.setpoint_counter.new_period()
        self._watch()
        pos, pa, pb, spool = self.machine.reading(self.leg)
        if max(pa, pb) > self.over_pressure_pa:
            self._fault(p.EMCY_OVER_PRESSURE)
        if abs(pos) > self.half_stroke_m:
            self._fault(p.EMCY_END_STOP)
        if self.state == p.STATE_ACTIVE:
            self.machine.set_valve(self.leg, self.setpoint, 0.0)
        elif self.state == p.STATE_FAULT:
            self._fail_safe_valve()
        else:
            self.machine.set_valve(self.leg, 0.0, 0.0)
        if self.fd:
            cob_id = p.TPDO_FD_BASE + self.id
            frame = p.pack_tpdo_fd(cob_id, self.status_word(), pos, spool, pa, pb,
                                   self.tpdo_counter)  # fmt: skip
            self.tpdo_counter = (self.tpdo_counter + 1) & 0xFF
            self.network.send_message(cob_id, frame)
            return
        self.network.send_message(
            p.TPDO1_BASE + self.id, p.pack_tpdo1(self.status_word(), pos, spool)
        )
        self.network.send_message(p.TPDO2_BASE + self.id, p.pack_tpdo2(pa, pb))


def drive_emulators(
    network: canopen.Network,
    machine: Machine,
    stroke_m: float,
    fault: FaultConfig,
    fd: bool = False,
) -> list[DriveEmulator]:
    """The platform's four drives (nodes 1-4) on ``network``, each with the
    fail-safe the scenario's fault gives it (engine.scenario.FaultConfig);
    ``fd``: on a CAN FD bus (its PDO mapping)."""
    return [
        DriveEmulator(n, network, machine, stroke_m / 2, fault.fail_safe(n), fd, fault.load_holding)
        for n in (1, 2, 3, 4)
    ]
