"""A drive's health as the CANopen master judges it (hil.link), as pure
functions of what it knows of the drive (hil.node_watch.NodeWatch)."""

from __future__ import annotations

from hil import protocol as p
from hil.node_watch import NodeWatch


def dropped_drive_is_locked(w: NodeWatch) -> bool:
    """Whether a drive the master has dropped holds its cylinder (health -1)
    rather than letting it float (0).

    Every state of a drive but FAULT centres its spool. A drive in FAULT
    (suspected or confirmed) floats unless its fault reaction (0x2002, read
    at configuration) is to block; one dropped for its response floats when
    its chambers were near tank. Any other dropped drive is locked from the
    cycle it is dropped, whatever the reason (HOLD or DISABLED, a boot, its
    sensor, or merely quiet): the controller fades a locked leg's command to
    0 (centred) within 100 ms (controller.structure.locked_fade_s) and a
    drive that no longer hears its setpoints centres its spool within its
    watchdog time (0x2000). A drive that faults to float while none of
    its frames reach the master cannot be told from a centred one.

    Before (issue 22), a quiet drive was reported passive for its watchdog
    time: with frames of node 2 dropped at p 0.56 it flickered between lost
    and back for 0.6 s, passive two thirds of the time, and the other three
    legs compressed the centred leg to 21.6 MPa (22.5 MPa trip) and drew a
    chamber to 0.01 MPa; locked at once, 17.3 MPa, chambers >= 3.6 MPa.
    """
    if w.response_fault != "none":
        return w.response_fault == "blocked"
    if w.fault != "none":
        return w.blocks_on_fault
    return True


def drive_alive(w: NodeWatch, now: float, heartbeat_limit_s: float) -> bool:
    """Started, its heartbeat fresh (within ``heartbeat_limit_s``), no
    confirmed fault and ACTIVE (as its status word says)."""
    hb_old = w.last_heartbeat >= 0 and now - w.last_heartbeat > heartbeat_limit_s
    state = w.status & p.SW_STATE_MASK
    return w.phase == "up" and not hb_old and w.fault != "confirmed" and state == p.STATE_ACTIVE


def drive_healthy(w: NodeWatch, now: float, heartbeat_limit_s: float, miss_limit: int) -> bool:
    """Alive, its readings trusted (fewer than ``miss_limit`` misses in a
    row), and no sensor or response fault found by the master."""
    healthy = drive_alive(w, now, heartbeat_limit_s) and w.misses < miss_limit
    return healthy and not w.sensor_fault and w.response_fault == "none"
