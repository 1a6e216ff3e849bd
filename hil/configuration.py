"""The configuration service of the CANopen master (hil.link): the objects
it writes in each drive, reads back and audits (``configured_objects``, a
pure function), and the SDO exchanges that do it (``start_up``,
``configure_node``, ``write_config``, ``audit``; functions of the link)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hil import protocol as p
from hil import recovery
from hil.sdo import SdoJob

if TYPE_CHECKING:
    from hil.link import CanDriveLink

RESTORE_TRIES = 2
"""Restores of a running drive's configuration repeated before it is restarted."""


class StartupError(RuntimeError):
    """The drives did not come up (no boot-up, wrong device, SDO failure)."""


def configured_objects(
    node_id: int, heartbeat_ms: int, setpoint_timeout_ms: int, fd: bool = False
) -> dict[tuple[int, int], tuple[int, int]]:
    """(index, subindex) -> (value, size in bytes) of every object the master
    writes in a drive, reads back and audits: its PDO communication and
    mapping parameters, the heartbeat it produces, its setpoint watchdog and
    its watch of the master's heartbeat."""
    return {
        **p.pdo_configuration(node_id, fd),
        (0x1017, 0): (heartbeat_ms, 2),
        (0x2000, 0): (setpoint_timeout_ms, 2),
        (0x1016, 1): (
            p.consumer_heartbeat_entry(p.MASTER_NODE_ID, p.MASTER_HEARTBEAT_TIMEOUT_MS),
            4,
        ),
    }


def config_name(index: int, subindex: int) -> str:
    """The object's name as the master logs it: 0xIIII.s."""
    return f"0x{index:04X}.{subindex}"


# -- the SDO configuration and audit of hil.link.CanDriveLink ------------------


def configure_node(link: CanDriveLink, nid: int) -> None:
    """Check the device, write and read back the configuration, start it."""
    w = link.nodes[nid]
    w.phase = "configuring"
    w.config = {}
    # A stopped node serves no SDO: bring it to pre-operational first.
    link._send(p.NMT_ID, bytes([p.NMT_PRE_OPERATIONAL, nid]))

    def check(job: SdoJob) -> None:
        if job.error:
            config_failed(link, nid, job.error)
            return
        w.config[f"0x{job.index:04X}.{job.subindex}"] = job.result
        if job.index == p.FAULT_REACTION_INDEX:
            w.blocks_on_fault = job.value == p.FAULT_REACTION_BLOCK
        if job.index == 0x1000 and job.value != p.DEVICE_TYPE:
            config_failed(
                link, nid, f"device type 0x{job.value:08X}, expected 0x{p.DEVICE_TYPE:08X}"
            )

    link.sdo.upload(nid, 0x1000, 0, check)
    link.sdo.upload(nid, 0x1008, 0, check)
    link.sdo.upload(nid, p.FAULT_REACTION_INDEX, 0, check)
    write_config(link, nid, then_start=True)


def write_config(link: CanDriveLink, nid: int, then_start: bool) -> None:
    """Write every configured object, then read each back; the drive is
    started when the last read-back matches."""
    w = link.nodes[nid]
    wanted = link.config_objects[nid]
    objects = list(wanted.items())
    last = objects[-1][0]

    def verify(job: SdoJob) -> None:
        if job.error:
            config_failed(link, nid, job.error)
            return
        key = (job.index, job.subindex)
        want = wanted[key][0]
        w.config[config_name(*key)] = job.value
        if job.value != want:
            why = f"{config_name(*key)} reads {job.value}, wrote {want}"
            if not then_start and w.phase == "up" and w.restore_tries < RESTORE_TRIES:
                # A running drive is restored again before it is dropped:
                # the read-back may have been disturbed on the bus.
                w.restore_tries += 1
                link.sdo.cancel(nid)
                write_config(link, nid, then_start=False)
            else:
                config_failed(link, nid, why)
        elif key == last:
            w.restore_tries = 0
            if then_start and w.phase == "configuring":
                started(link, nid)

    def written(job: SdoJob) -> None:
        if job.error:
            config_failed(link, nid, job.error)

    for (index, sub), (value, size) in objects:
        link.sdo.download(nid, index, sub, value.to_bytes(size, "little"), written)
    for (index, sub), _ in objects:
        link.sdo.upload(nid, index, sub, verify)


def config_failed(link: CanDriveLink, nid: int, why: str) -> None:
    w = link.nodes[nid]
    if w.phase == "failed":
        return
    link.sdo.cancel(nid)
    w.phase = "failed"
    link.event(nid, f"configuration failed: {why}")
    if link.running:
        link._schedule_restart(nid)  # an aborted or disturbed transfer is tried again


def started(link: CanDriveLink, nid: int) -> None:
    w = link.nodes[nid]
    link._send(p.NMT_ID, bytes([p.NMT_START, nid]))
    # Its E2E counter goes on from wherever it is (a reset the master did
    # not see restarted it): the first frame after the start is the reference.
    link.e2e[nid].reset()
    w.phase = "up"
    w.started_at = link.now
    w.misses = 0
    w.recheck = w.fault == "confirmed"
    # A sensor fault is judged anew, as after a boot: readings that still
    # jump, repeat or disagree are found again within the same few cycles,
    # while forged frames that are gone no longer keep a healthy drive out
    # for good (the 2e5 fuzz lost drive 4 so). Its first reading is the new
    # reference for the step check: the piston may have moved while it was down.
    if w.sensor_fault:
        w.sensor_fault, w.x_accepted, w.step_rejects, w.frozen = False, None, 0, 0
        link.event(nid, "sensor fault re-checked after its restart")
    # So is a flow fault (hil.judge.ReadingJudge.flows): readings that still
    # contradict the valve's flow drop the leg again within a window and
    # FLOW_FAILS readings, while a healthy drive is followed again.
    if w.flow_fault:
        w.flow_fault, w.response_fault = False, "none"
        link.event(nid, "flow fault re-checked after its restart")
    w.audit_next = link.now + link.heartbeat_ms / 1000.0
    link.event(nid, "configured and started")


def audit(link: CanDriveLink) -> None:
    """One read of a watched object per node every AUDIT_HEARTBEATS heartbeat periods."""
    for nid, w in link.nodes.items():
        if w.phase != "up" or link.now < w.audit_next or link.sdo.busy(nid):
            continue
        w.audit_next = link.now + p.AUDIT_HEARTBEATS * link.heartbeat_ms / 1000.0
        keys = list(link.config_objects[nid])
        index, sub = keys[w.audit_k % len(keys)]
        w.audit_k += 1

        def audited(job: SdoJob, nid: int = nid, second: bool = False) -> None:
            key = (job.index, job.subindex)
            if job.error is not None or job.value == link.config_objects[nid][key][0]:
                return
            if not second:  # read again: one disturbed response is no tampering
                link.sdo.upload(nid, *key, lambda j: audited(j, nid, True))
                return
            link.stats.count("config_tampered")
            link.event(nid, f"{config_name(*key)} found at {job.value}: restoring")
            write_config(link, nid, then_start=False)

        link.sdo.upload(nid, index, sub, audited)
        return  # one audit per cycle: SDO bursts would crowd the cycle's frames


def start_up(
    link: CanDriveLink, poll: Callable[[], float], max_polls: int
) -> dict[int, dict[str, Any]]:
    """NMT reset of every node, boot-up, SDO check and configuration, NMT
    start. ``poll`` moves the bus on by one step and returns the time."""
    link._send(p.NMT_ID, bytes([p.NMT_RESET_COMMUNICATION, 0]))
    for w in link.nodes.values():
        w.phase, w.booted = "starting", False
    booted: set[int] = set()
    for _ in range(max_polls):
        link.now = poll()
        booted = {n for n, w in link.nodes.items() if w.booted}
        if len(booted) == len(link.node_ids):
            break
    missing = sorted(set(link.node_ids) - booted)
    if missing:
        raise StartupError(f"drive(s) {missing}: no boot-up message within {max_polls} polls")
    for nid in link.node_ids:
        configure_node(link, nid)
    for _ in range(max_polls):
        link.sdo.poll(link.now)
        link.now = poll()
        # A drive taken down meanwhile (a boot-up) is configured again after
        # its back-off, as in the run: before, it stayed down to the end of
        # the budget ("configuration did not finish").
        recovery.restart_due(link)
        if all(w.phase in ("up", "failed") for w in link.nodes.values()):
            break
    bad = {n: w for n, w in link.nodes.items() if w.phase != "up"}
    if bad:
        why = [e for _, n, e in link.stats.events if n in bad and "failed" in e]
        if not why:  # where each one stands, and the last thing the master did with it
            last = {n: e for _, n, e in link.stats.events if n in bad}
            where = "; ".join(f"{n}: {w.phase}" + (f", last '{last[n]}'" if n in last else "")
                              for n, w in sorted(bad.items()))  # fmt: skip
            why = [f"configuration did not finish within {max_polls} polls ({where})"]
        raise StartupError(f"drive(s) {sorted(bad)}: {why[-1]}")
    for w in link.nodes.values():
        w.recoveries = 0
    link.running = True
    return {
        n: {
            "device_type": int.from_bytes(w.config["0x1000.0"], "little"),
            "name": w.config["0x1008.0"].decode(errors="replace"),
            "heartbeat_ms": w.config[config_name(0x1017, 0)],
            "setpoint_timeout_ms": w.config[config_name(0x2000, 0)],
        }
        for n, w in link.nodes.items()
    }
