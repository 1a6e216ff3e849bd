"""How the CANopen master (hil.link) brings a drive back: restarts after a
drive went down (boot-up, NMT command, failed configuration) and fault
resets of a drive in FAULT, both with back-off instead of a fixed number of
tries, so that no sequence of frames from another node exhausts them.

The back-off and the fault-reset schedule are pure functions of what the
master knows of a drive (hil.node_watch.NodeWatch) and the time. The
master's NMT/heartbeat watch and restarts (``on_nmt``, ``on_heartbeat``,
``node_down``, ``schedule_restart``, ``restart_due``, ``fault_reset``) are
functions of the link (hil.link.CanDriveLink calls them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil import protocol as p
from hil.node_watch import NodeWatch

if TYPE_CHECKING:
    from hil.link import CanDriveLink

EPS_S = 1e-9
RESTART_BACKOFF_MIN_S = 0.02
RESTART_BACKOFF_MAX_S = 1.0
"""Restarts of a drive follow each other at growing intervals (doubling from
the minimum up to the maximum), never a fixed number of them: a node that
forges boot-ups or NMT commands can keep a drive down while it keeps
sending, but not for longer."""
RESTART_CALM_S = 1.0
"""A restart this long after the previous one is immediate again."""
FAULT_RESET_FIRST_S = 0.05
"""A confirmed fault is first reset this long after it was confirmed (the
fail-safe has vented or locked the cylinder by then); a reset the drive
refuses (its fault's cause is still there) is repeated after doubling
intervals up to RESTART_BACKOFF_MAX_S."""
FAULT_RESET_CALM_S = 2.0
"""A fault this long after the previous reset starts the back-off afresh."""

NO_ACTION, RESET_PLANNED, SEND_RESET, LEFT_FAULT = "", "planned", "send", "left_fault"


def restart_backoff_s(previous_s: float, since_last_s: float) -> float:
    """Delay before a drive's next restart (s): none when its last restart
    was more than RESTART_CALM_S ago, else twice the previous delay, within
    [RESTART_BACKOFF_MIN_S, RESTART_BACKOFF_MAX_S]."""
    if since_last_s > RESTART_CALM_S:
        return 0.0
    return min(RESTART_BACKOFF_MAX_S, max(RESTART_BACKOFF_MIN_S, 2 * previous_s))


def fault_reset_backoff_s(previous_s: float, since_last_s: float) -> float:
    """Delay before the next fault reset (s): FAULT_RESET_FIRST_S after a
    calm spell (FAULT_RESET_CALM_S since the last reset), else twice the
    previous delay, up to RESTART_BACKOFF_MAX_S."""
    if since_last_s > FAULT_RESET_CALM_S:
        return FAULT_RESET_FIRST_S
    return min(RESTART_BACKOFF_MAX_S, max(FAULT_RESET_FIRST_S, 2 * previous_s))


def fault_reset_step(w: NodeWatch, now: float) -> str:
    """This cycle's step of a drive's fault reset (CiA 402 style: a rising
    edge of the control word's fault-reset bit). Updates ``w``'s schedule
    and returns what the master does:

    * RESET_PLANNED: the drive is in FAULT (confirmed, as its status says);
      a reset is due after the back-off;
    * SEND_RESET: put the reset bit in this cycle's control word
      (``w.reset_edge``);
    * LEFT_FAULT: after a reset the drive reports another state: its cause
      is gone, re-configure it and take it back;
    * NO_ACTION.

    A drive still in FAULT after a reset refused it (its cause is still
    there): the next one is planned with a longer back-off.
    """
    in_fault = (w.status & p.SW_STATE_MASK) == p.STATE_FAULT
    if w.phase != "up" or w.fault != "confirmed":
        w.reset_at, w.reset_sent = -1.0, False
        return NO_ACTION
    if not in_fault:
        if w.reset_sent:
            w.reset_sent = False
            return LEFT_FAULT
        return NO_ACTION
    if w.reset_at < 0.0:
        w.reset_sent = False
        w.reset_backoff_s = fault_reset_backoff_s(w.reset_backoff_s, now - w.last_reset_t)
        w.reset_at = now + w.reset_backoff_s
        return RESET_PLANNED
    if now + EPS_S >= w.reset_at:
        w.reset_at, w.reset_sent, w.reset_edge = -1.0, True, True
        w.last_reset_t = now
        w.fault_resets += 1
        return SEND_RESET
    return NO_ACTION


# -- the NMT/heartbeat watch and restarts of hil.link.CanDriveLink ------------


def on_nmt(link: CanDriveLink, cob_id: int, data: bytes) -> str:
    """An NMT command the master did not send: every drive it stops or
    puts into pre-operational goes down (and is restarted)."""
    cmd, target = data[0], data[1]
    link.stats.count("foreign_nmt")
    for nid in link.node_ids if target == 0 else [target] if target in link.nodes else []:
        link.event(nid, f"NMT 0x{cmd:02X} from another node")
        if cmd != p.NMT_START:
            node_down(link, nid, f"NMT 0x{cmd:02X} from another node")
    return "intruding"


def on_heartbeat(link: CanDriveLink, cob_id: int, data: bytes) -> str:
    """A drive's heartbeat: a boot-up, or a running drive in another state
    than OPERATIONAL, takes it down (and it is restarted)."""
    nid = cob_id - p.HEARTBEAT_BASE
    state = data[0] & 0x7F
    if state not in p.NMT_STATE_NAMES:
        return "implausible"
    w = link.nodes[nid]
    w.last_heartbeat = link.now
    w.nmt_state = state
    if state == p.NMT_BOOTUP:
        w.booted = True
        if w.phase not in ("starting",):
            link.event(nid, "boot-up")
            node_down(link, nid, "boot-up", booted=True)
    elif state == p.NMT_OPERATIONAL:
        w.started_at = None  # it took the start: what it reports from now on is current
    elif w.phase == "up":
        if w.started_at is not None and link.now - w.started_at <= link.sdo.patience_s():
            # Sent before the drive took the NMT start (a heartbeat on its
            # way, or a drive reading the bus behind it), as late as an SDO
            # answer may come: not a fall from OPERATIONAL. Before, the drive
            # was taken down and configured again, and again (the VM: one
            # start-up of 19 s configured a drive five times; one ended with
            # it down on its back-off, "configuration did not finish").
            link.stats.count("heartbeat_before_start")
            return "valid"
        name = p.NMT_STATE_NAMES[state]
        node_down(link, nid, f"heartbeat reports {name}")
    return "valid"


def node_down(link: CanDriveLink, nid: int, why: str, booted: bool = False) -> None:
    """The drive is down (``booted``: it booted, which clears its faults):
    schedule its restart, unless a configuration is under way."""
    w = link.nodes[nid]
    if booted:
        w.fault, w.recheck = "none", False  # a boot clears the fault; checked anew
        w.sensor_fault = False
        link.e2e[nid].reset()  # its E2E counter starts again
        w.response_fault, w.flow_fault = "none", False
        w.reset_at, w.reset_sent, w.reset_edge = -1.0, False, False
        link.sdo.cancel(nid)
    if w.phase in ("configuring",) and not booted:
        return
    if w.phase == "up":
        link.stats.lost_at.setdefault(nid, link.now)
    w.phase = "down"
    link.event(nid, f"down: {why}")
    schedule_restart(link, nid)


def schedule_restart(link: CanDriveLink, nid: int) -> None:
    """Re-configure the drive now, or after a back-off when it was
    restarted shortly before (RESTART_BACKOFF_MIN_S..MAX_S)."""
    w = link.nodes[nid]
    w.recoveries += 1
    w.backoff_s = restart_backoff_s(w.backoff_s, link.now - w.last_restart_t)
    w.restart_at = link.now + w.backoff_s
    if w.backoff_s > 0:
        link.event(nid, f"restart in {w.backoff_s * 1e3:.0f} ms (back-off)")
    else:
        restart_due(link)


def restart_due(link: CanDriveLink) -> None:
    """Restarts and fault resets due this cycle (hil.recovery)."""
    for nid, w in link.nodes.items():
        if w.restart_at >= 0 and link.now + 1e-9 >= w.restart_at:
            w.restart_at = -1.0
            w.last_restart_t = link.now
            link.configure_node(nid)
        if w.fault != "confirmed" and w.reset_at == -1.0 and not w.reset_sent:
            continue  # fault_reset would do nothing, and leave w as it is (every cycle)
        fault_reset(link, nid, w)


def fault_reset(link: CanDriveLink, nid: int, w: NodeWatch) -> None:
    """A drive in FAULT gets a fault-reset edge after a back-off; one that
    takes it (its cause gone) is re-configured, audited and taken back
    (the restart path, which clears the fault once its status stays
    clear); one that refuses it is tried again later, never given up."""
    step = fault_reset_step(w, link.now)
    if step == RESET_PLANNED and w.fault_resets > 0:
        _answer(link, nid, "refused")
        link.event(nid, f"still in FAULT: fault reset in {w.reset_backoff_s * 1e3:.0f} ms")
    elif step == SEND_RESET:
        link.stats.fault_resets.append(
            {"node": nid, "t_s": link.now, "cause": fault_cause(link, nid), "result": "pending"}
        )
        link.event(nid, "fault reset")
    elif step == LEFT_FAULT:
        _answer(link, nid, "taken")
        node_down(link, nid, "fault reset taken: re-configuring")


def fault_cause(link: CanDriveLink, nid: int) -> str:
    """What the drive said its fault was: its last EMCY (not a warning or
    a reset) the master received, e.g. "0xFF01 over-pressure"; without one
    (dropped, or never sent), what the master saw: its status word."""
    for _, node, code in reversed(link.stats.emcy):
        if node == nid and code not in (p.EMCY_RESET, *p.EMCY_WARNINGS):
            return f"0x{code:04X} {p.EMCY_NAMES.get(code, 'drive fault')}"
    return "status FAULT, no EMCY"


def _answer(link: CanDriveLink, nid: int, result: str) -> None:
    """The drive's answer to its last fault reset (see LinkStats.fault_resets)."""
    for r in reversed(link.stats.fault_resets):
        if r["node"] == nid:
            if r["result"] == "pending":
                r["result"] = result
            return
