"""Controller side of the CAN link: a careful CANopen master for the four drives.

``CanDriveLink`` is a ``DriveLink`` (see engine.closed_loop): the closed loop
and the controller are the same as with the direct link. Per cycle it
produces SYNC, collects every drive's TPDOs into the controller's
measurement vector, judges each drive's health, and sends the setpoints.

It shares the bus with nodes it does not know, so it trusts nothing by
identifier alone. Every received frame is counted in exactly one class of
``protocol.FRAME_CLASSES``; only valid frames reach the measurement vector.

* A drive is lost when its TPDOs are missing (or untrusted) for
  ``miss_limit`` cycles in a row, its heartbeat is stale or reports a state
  other than OPERATIONAL, it is not ACTIVE, its fault is confirmed, or its
  position sensor disagrees with the other three.
* A fault report is confirmed by a second, independent indication (EMCY and
  a FAULT status word, or FAULT in two cycles); one that the drive's next
  TPDOs contradict is counted and the drive kept. A confirmed fault stays
  until the drive boots again and is re-configured.
* A drive that boots (reset by any node), or is stopped or put into
  pre-operational by another node, is re-configured over SDO, checked and
  started again (recovery, with its time in ``stats.events``).
* SDO writes by other nodes to the objects the master configures (0x1016.1, 0x1017,
  0x2000) are seen on the bus and undone at once; an audit reads one of
  them per node and heartbeat period.
* A drive in FAULT gets fault resets with back-off; one that takes it (its
  cause gone) is re-configured and taken back.

Services live in their own modules: hil.frames (classification),
hil.intake (TPDO intake: the cycle's readings), hil.judge (the readings'
plausibility judgement, against the limits of hil.plausibility),
hil.recovery (NMT/heartbeat watch, restarts, fault resets),
hil.configuration (SDO configuration and audit, start-up), hil.health
(judging a drive), hil.fault_report (confirming a fault report); this
class holds the state and runs the cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from hil import configuration, recovery
from hil import protocol as p
from hil.configuration import StartupError, configured_objects
from hil.e2e import StreamGuard
from hil.fault_report import CONTRADICTED_FAULT_CYCLES, StatusVerdict, judge_status
from hil.fault_report import NOTHING as NO_STATUS_ACTION
from hil.frames import Classifier
from hil.health import drive_healthy, dropped_drive_is_locked
from hil.intake import TpdoIntake
from hil.judge import UNKNOWN_LEG, ReadingJudge
from hil.node_watch import LinkStats, NodeWatch
from hil.plausibility import ParityCheck, PlausibilityLimits
from hil.recovery import (
    RESTART_BACKOFF_MAX_S,
    RESTART_BACKOFF_MIN_S,
    RESTART_CALM_S,
)
from hil.sdo import SdoClient, is_download_request
from plant.sensors import MEAS
from plant.types import F64

__all__ = [
    "CONTRADICTED_FAULT_CYCLES",
    "RESTART_BACKOFF_MAX_S",
    "RESTART_BACKOFF_MIN_S",
    "RESTART_CALM_S",
    "CanDriveLink",
    "LinkStats",
    "NodeWatch",
    "StartupError",
    "configured_objects",
    "dropped_drive_is_locked",
]


class CanDriveLink:
    """Controller-side CANopen master for the four drives."""

    def __init__(
        self,
        send: Callable[[int, bytes], None],
        limits: PlausibilityLimits,
        parity: ParityCheck,
        node_ids: tuple[int, ...] = (1, 2, 3, 4),
        heartbeat_ms: int = p.HEARTBEAT_MS,
        setpoint_timeout_ms: int = p.SETPOINT_TIMEOUT_MS,
        miss_limit: int = 3,
        sdo_timeout_s: float = 0.05,
        fd: bool = False,
    ) -> None:
        self._send = send
        self.fd = fd
        """A CAN FD bus: one FD TPDO per drive and one setpoint frame, with E2E."""
        self.e2e = {n: StreamGuard.new() for n in node_ids}
        """Per drive: the E2E check of its FD TPDO."""
        self._setpoint_counter = 0
        self.limits = limits
        self.parity = parity
        self.node_ids = node_ids
        self.heartbeat_ms = heartbeat_ms
        self.setpoint_timeout_ms = setpoint_timeout_ms
        self.miss_limit = miss_limit
        self.sdo = SdoClient(send, timeout_s=sdo_timeout_s)
        self.config_objects = {
            n: configured_objects(n, heartbeat_ms, setpoint_timeout_ms, fd) for n in node_ids
        }
        """Per drive: (index, subindex) -> (value, size in bytes) the master writes."""
        self._next_master_heartbeat = 0.0
        self.stats = LinkStats()
        self.nodes = {n: NodeWatch() for n in node_ids}
        self.meas = np.zeros(16)
        self.health = np.ones(len(node_ids))
        self.now = 0.0
        self.cw = p.CW_ENABLE | p.CW_ACTIVE
        self.hold_requested = False
        self.running = False
        """Start-up is over: failed configurations are retried (at start-up they are errors)."""
        self.period_s = 2e-3
        """The cycle, as the times passed to begin_cycle show it."""
        self.judge = ReadingJudge(
            limits, parity, miss_limit, self.nodes, self.e2e, self.stats, self.event
        )
        """The readings' plausibility (hil.judge): which are taken, which legs dropped."""
        self.intake = TpdoIntake(node_ids, limits, self.stats, self.event, self.judge.e2e_ok)
        """The drives' TPDOs of the cycle (hil.intake)."""
        self._handlers: dict[int, Callable[[int, bytes], str]] = self.intake.handlers(fd)
        for nid in node_ids:
            if not fd:
                self._handlers[p.RPDO1_BASE + nid] = self._on_master_frame
            self._handlers[p.EMCY_BASE + nid] = self._on_emcy
            self._handlers[p.HEARTBEAT_BASE + nid] = self._on_heartbeat
            self._handlers[p.SDO_TX_BASE + nid] = self._on_sdo_response
            self._handlers[p.SDO_RX_BASE + nid] = self._on_sdo_request
        if fd:
            self._handlers[p.SETPOINTS_FD_ID] = self._on_master_frame
        self._handlers[p.SYNC_ID] = self._on_master_frame
        self._handlers[p.HEARTBEAT_BASE + p.MASTER_NODE_ID] = self._on_master_frame
        self._handlers[p.NMT_ID] = self._on_nmt
        self._classify = Classifier(self._handlers, fd)

    def event(self, node: int, what: str) -> None:
        self.stats.events.append((float(self.now), node, what))

    # -- receiving ----------------------------------------------------------
    def receive(self, msg: Any) -> str:
        """Classify and handle one received frame (a ``can.Message``, or
        anything with its frame attributes: the lockstep's wire frames);
        returns its class. Never raises."""
        cls = self._classify(msg)
        self.stats.frames[cls] += 1
        return cls

    def _on_master_frame(self, cob_id: int, data: bytes) -> str:
        # Only this master sends SYNC, RPDOs and its heartbeat, and a socket
        # does not receive its own frames: another producer is on the bus.
        what = {p.SYNC_ID: "sync", p.HEARTBEAT_BASE + p.MASTER_NODE_ID: "master_heartbeat"}
        self.stats.count(f"foreign_{what.get(cob_id, 'rpdo')}")
        return "intruding"

    def _on_nmt(self, cob_id: int, data: bytes) -> str:
        return recovery.on_nmt(self, cob_id, data)

    def _on_sdo_request(self, cob_id: int, data: bytes) -> str:
        nid = cob_id - p.SDO_RX_BASE
        self.stats.count("foreign_sdo")
        mux = is_download_request(data)
        if mux is not None and mux in self.config_objects[nid] and self.nodes[nid].phase == "up":
            self.event(nid, f"SDO write to 0x{mux[0]:04X} by another node: restoring")
            self.stats.count("config_tampered")
            self._write_config(nid, then_start=False)
        return "intruding"

    def _on_sdo_response(self, cob_id: int, data: bytes) -> str:
        nid = cob_id - p.SDO_TX_BASE
        if self.sdo.on_response(nid, data, self.now):
            return "valid"
        return "intruding"

    def _on_emcy(self, cob_id: int, data: bytes) -> str:
        nid = cob_id - p.EMCY_BASE
        code = int.from_bytes(data[0:2], "little")
        self.stats.emcy.append((self.now, nid, code))
        w = self.nodes[nid]
        # A watchdog's hold is a warning (the drive holds and resumes on new
        # setpoints); a reset is no proof of health; anything else is a fault
        # report that the drive's own status word must confirm.
        if code not in (p.EMCY_RESET, *p.EMCY_WARNINGS) and w.fault == "none":
            w.fault, w.fault_cycles = "suspect", 0
        return "valid"

    def _on_heartbeat(self, cob_id: int, data: bytes) -> str:
        return recovery.on_heartbeat(self, cob_id, data)

    # -- configuration and recovery ------------------------------------------
    def _node_down(self, nid: int, why: str, booted: bool = False) -> None:
        recovery.node_down(self, nid, why, booted)

    def _schedule_restart(self, nid: int) -> None:
        recovery.schedule_restart(self, nid)

    def _restart_due(self) -> None:
        recovery.restart_due(self)

    def configure_node(self, nid: int) -> None:
        configuration.configure_node(self, nid)

    def _write_config(self, nid: int, then_start: bool) -> None:
        configuration.write_config(self, nid, then_start)

    def start_up(self, poll: Callable[[], float], max_polls: int) -> dict[int, dict[str, Any]]:
        return configuration.start_up(self, poll, max_polls)

    # -- per cycle ---------------------------------------------------------
    def begin_cycle(self, t: float) -> None:
        if t > self.now:
            self.period_s = t - self.now
        self.now = t
        self.intake.begin_cycle()
        if self.fd:  # the E2E guards judge FD TPDOs only
            for guard in self.e2e.values():
                guard.counter.new_period()

    def sync(self) -> None:
        self._send(p.SYNC_ID, b"")

    def collect(self, meas_out: F64, health_out: F64) -> None:
        """Fold this cycle's TPDOs into the measurement vector and judge health."""
        hb_limit = 1.5 * self.heartbeat_ms / 1000.0 + 1e-9
        all_fresh = True
        for k, nid in enumerate(self.node_ids):
            w = self.nodes[nid]
            all_fresh = self._accept(k, nid, w) and all_fresh
            healthy = drive_healthy(w, self.now, hb_limit, self.miss_limit)
            self._set_health(k, nid, healthy, locked=dropped_drive_is_locked(w))
        self._check_parity(all_fresh)
        self._restart_due()
        if self.hold_requested:
            self.health[:] = 0.0
        meas_out[:] = self.meas
        health_out[:] = self.health
        self._audit()

    def _accept(self, k: int, nid: int, w: NodeWatch) -> bool:
        """Take this cycle's TPDOs of a drive when they are unique and
        plausible (hil.intake, hil.judge)."""
        intake, judge = self.intake, self.judge
        r = intake.readings[nid]
        readings = intake.take(nid, r)
        ok = readings is not None and judge.plausible(nid, w, readings, self.now, self.period_s)
        if ok and readings is not None:
            t1, t2 = readings
            judge.accepted(w, t1.position_m, self.now)
            verdict = judge_status(w, t1.status_word)
            if verdict is not NO_STATUS_ACTION:
                self._act_on_status(nid, verdict)
            meas = self.meas
            meas[MEAS.x + k], meas[MEAS.spool + k] = t1.position_m, t1.spool
            meas[MEAS.pa + k], meas[MEAS.pb + k] = t2.p_a_pa, t2.p_b_pa
            judge.response(nid, w, t1, t2, self.period_s)
            judge.spool_follows(nid, w, t1, t2, self.period_s)
            if judge.flows(nid, w, t1, t2, self.period_s):
                self._node_down(nid, "readings contradict the valve's flow: restart")
        else:
            judge.missed(w)
        intake.close(r)
        return ok

    def _act_on_status(self, nid: int, verdict: StatusVerdict) -> None:
        if verdict.contradicted:
            self.stats.count("fault_report_contradicted")
        if verdict.event is not None:
            self.event(nid, verdict.event)
        if verdict.restart:
            self._node_down(nid, "confirmed fault contradicted by its status: restart")

    def _set_health(self, k: int, nid: int, healthy: bool, locked: bool = False) -> None:
        """1 healthy; -1 dropped, holding its cylinder (locked); 0 dropped, passive."""
        w = self.nodes[nid]
        was, w.following = w.following, healthy
        if was and not healthy:
            self.stats.lost_at.setdefault(nid, self.now)
            self.event(nid, "lost")
        elif healthy and not was:
            self.stats.recovered_at[nid] = self.now
            self.event(nid, "recovered")
        self.health[k] = 1.0 if healthy else (-1.0 if locked else 0.0)

    def _check_parity(self, all_fresh: bool) -> None:
        """All four positions fresh and trusted: they must agree with one pose
        (hil.judge); a leg found at fault is dropped, else a safe hold."""
        leg = self.judge.parity(
            all_fresh, self.health, self.meas[MEAS.x : MEAS.x + 4], self.node_ids, self.now
        )
        if leg is None:
            return
        if leg != UNKNOWN_LEG:
            self._set_health(leg, self.node_ids[leg], False)
        elif not self.hold_requested:
            self.hold_requested = True
            self.stats.safe_hold_at = self.now
            self.event(
                0,
                f"position sensors disagree (residual {self.judge.residual_m * 1e3:.2f} mm), "
                "leg unknown: safe hold",
            )

    def _audit(self) -> None:
        configuration.audit(self)

    def send_setpoints(self, u_cmd: F64) -> None:
        cws = [self.cw] * len(self.node_ids)
        for k, nid in enumerate(self.node_ids):
            w = self.nodes[nid]
            u = float(u_cmd[k])
            w.setpoints = [w.setpoints[1], w.setpoints[2], u]
            w.spool_follow.push(u)
            # A fault reset is the rising edge of its bit (CiA 402): one cycle.
            cws[k] = self.cw | (p.CW_RESET_FAULT if w.reset_edge else 0)
            w.reset_edge = False
            if not self.fd:
                self._send(p.RPDO1_BASE + nid, p.pack_rpdo1(cws[k], u))
        if self.fd:
            self._send_setpoints_fd(cws, u_cmd)
        self.heartbeat()
        self.sdo.poll(self.now)

    def heartbeat(self) -> None:
        """The master's heartbeat (OPERATIONAL), every MASTER_HEARTBEAT_MS: the
        drives consume it (0x1016) and hold when it stops."""
        if self.now + 1e-9 >= self._next_master_heartbeat:
            self._send(p.HEARTBEAT_BASE + p.MASTER_NODE_ID, bytes([p.NMT_OPERATIONAL]))
            self._next_master_heartbeat = self.now + p.MASTER_HEARTBEAT_MS / 1000.0

    def send_control_word(self, cw: int) -> None:
        if self.fd:
            self._send_setpoints_fd([cw] * len(self.node_ids), [0.0] * len(self.node_ids))
            return
        for nid in self.node_ids:
            self._send(p.RPDO1_BASE + nid, p.pack_rpdo1(cw, 0.0))

    def _send_setpoints_fd(self, control_words: list[int], spools: Any) -> None:
        """The four setpoints in one FD frame with the E2E counter and CRC."""
        self._send(p.SETPOINTS_FD_ID, p.pack_setpoints_fd(control_words, spools,
                                                          self._setpoint_counter))  # fmt: skip
        self._setpoint_counter = (self._setpoint_counter + 1) & 0xFF

    # -- outcome -------------------------------------------------------------
    def unrecovered(self) -> list[int]:
        """Drives lost and not back at the end."""
        return [nid for k, nid in enumerate(self.node_ids) if self.health[k] <= 0]

    def summary(self) -> dict[str, Any]:
        st = self.stats
        return {
            "frames_by_class": dict(st.frames),
            "master_counters": dict(st.counters),
            "emcy": [{"t": t, "node": n, "code": f"0x{c:04X}"} for t, n, c in st.emcy],
            "lost_at_s": {str(k): v for k, v in st.lost_at.items()},
            "recovered_at_s": {str(k): v for k, v in st.recovered_at.items()},
            "events": [{"t": t, "node": n, "what": w} for t, n, w in st.events],
            "fault_resets": [dict(r) for r in st.fault_resets],
            "safe_hold_requested_at_s": st.safe_hold_at,
            "unrecovered_drives": self.unrecovered(),
            "sdo_timeouts": self.sdo.timeouts,
            "sdo_aborts": self.sdo.aborts,
        }
