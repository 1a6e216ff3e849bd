"""TPDO intake of the CANopen master (hil.link): decode each drive's TPDOs
and keep the cycle's readings, one ``CycleReadings`` per drive.

A reading is taken only when it is the drive's only one on its identifier
in the cycle and it lies within what the machine can show (position in the
stroke, spool within +-1.05, pressures within limits; hil.plausibility).
What the master then makes of the cycle's readings (the step, spool and
frozen checks, the legs' response, the sensors' parity) is hil.judge's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from hil import protocol as p
from hil.node_watch import LinkStats
from hil.plausibility import PlausibilityLimits

SPOOL_LIMIT = 1.05
"""The largest spool opening a drive can report (1 is full opening; the
spool's overshoot and noise go a little beyond)."""


@dataclass
class CycleReadings:
    """One drive's TPDOs of the current cycle, as the master received them."""

    tpdo1: p.Tpdo1 | None = None
    tpdo2: p.Tpdo2 | None = None
    got1: int = 0
    """TPDO1s (or FD TPDOs) received in the cycle."""
    got2: int = 0
    rejected: bool = False
    """One of them was out of its limits (or failed its E2E check): the
    cycle's readings are not trusted."""
    collected: bool = False
    """The master has taken this cycle's readings (a TPDO after that is late or forged)."""
    late_tpdo: bool = False
    """A TPDO came after the readings were taken: next cycle's are not trusted."""


class TpdoIntake:
    """Every drive's TPDOs of the cycle (``readings``), from their frames.

    Its ``on_*`` methods are frame handlers (hil.frames): they return the
    frame's class. ``event(node, what)`` notes what the master saw (with
    the time); ``e2e_ok(node, frame)`` judges an FD TPDO's counter and CRC
    (hil.judge.ReadingJudge.e2e_ok)."""

    def __init__(
        self,
        node_ids: tuple[int, ...],
        limits: PlausibilityLimits,
        stats: LinkStats,
        event: Callable[[int, str], None],
        e2e_ok: Callable[[int, p.TpdoFd], bool],
    ) -> None:
        self.readings = {n: CycleReadings() for n in node_ids}
        self.limits = limits
        self.stats = stats
        self.event = event
        self.e2e_ok = e2e_ok

    def handlers(self, fd: bool) -> dict[int, Callable[[int, bytes], str]]:
        """Identifier -> handler of every drive's TPDOs (FD: one per drive)."""
        if fd:
            return {p.TPDO_FD_BASE + n: self.on_tpdo_fd for n in self.readings}
        out: dict[int, Callable[[int, bytes], str]] = {}
        for n in self.readings:
            out[p.TPDO1_BASE + n] = self.on_tpdo1
            out[p.TPDO2_BASE + n] = self.on_tpdo2
        return out

    def begin_cycle(self) -> None:
        """A new SYNC: no readings yet; a TPDO late after the last cycle's
        readings were taken makes this cycle's untrusted."""
        for r in self.readings.values():
            r.got1 = r.got2 = 0
            r.rejected, r.late_tpdo, r.collected = r.late_tpdo, False, False

    def on_tpdo1(self, cob_id: int, data: bytes) -> str:
        return self.take_tpdo1(cob_id - p.TPDO1_BASE, p.unpack_tpdo1(data))

    def take_tpdo1(self, nid: int, t1: p.Tpdo1) -> str:
        r = self.readings[nid]
        if r.collected:
            return self.late(nid, r)
        r.got1 += 1
        if r.got1 > 1:
            # A second producer, or the last cycle's frame late on a full bus:
            # the master cannot tell which, so it trusts neither this cycle.
            return "implausible"
        if not self.limits.position_ok(t1.position_m) or abs(t1.spool) > SPOOL_LIMIT:
            r.rejected = True
            return "implausible"
        r.tpdo1 = t1
        return "valid"

    def on_tpdo2(self, cob_id: int, data: bytes) -> str:
        return self.take_tpdo2(cob_id - p.TPDO2_BASE, p.unpack_tpdo2(data))

    def take_tpdo2(self, nid: int, t2: p.Tpdo2) -> str:
        r = self.readings[nid]
        if r.collected:
            return self.late(nid, r)
        r.got2 += 1
        if r.got2 > 1:
            return "implausible"
        if not self.limits.pressures_ok(t2.p_a_pa, t2.p_b_pa):
            r.rejected = True
            return "implausible"
        r.tpdo2 = t2
        return "valid"

    def on_tpdo_fd(self, cob_id: int, data: bytes) -> str:
        """A drive's FD TPDO: E2E check (hil.e2e), then as TPDO1 and TPDO2."""
        nid = cob_id - p.TPDO_FD_BASE
        r = self.readings[nid]
        if r.collected:
            return self.late(nid, r)
        fd = p.unpack_tpdo_fd(cob_id, data)
        if not self.e2e_ok(nid, fd):
            r.got1, r.got2, r.rejected = r.got1 + 1, r.got2 + 1, True
            return "implausible"
        cls1, cls2 = self.take_tpdo1(nid, fd.tpdo1), self.take_tpdo2(nid, fd.tpdo2)
        return "valid" if cls1 == cls2 == "valid" else "implausible"

    def late(self, nid: int, r: CycleReadings) -> str:
        """A TPDO after the master took the cycle's readings (and sent its
        setpoints): a drive sends one per SYNC, so this is a second producer
        timed after the master, or a frame late on a full bus. Either way,
        as with two in one cycle, the next cycle's readings are not trusted
        (before, begin_cycle forgot it and a producer timed so went unseen)."""
        if r.late_tpdo:
            # One late cycle of readings is one event: a classic drive's
            # TPDO1 and TPDO2 count once, as its one FD TPDO does.
            return "implausible"
        r.late_tpdo = True
        self.stats.count("second_tpdo_in_cycle")
        if self.stats.counters["second_tpdo_in_cycle"] <= 10:
            self.event(nid, "a TPDO after the cycle's readings (second producer or late)")
        return "implausible"

    def take(self, nid: int, r: CycleReadings) -> tuple[p.Tpdo1, p.Tpdo2] | None:
        """The cycle's (TPDO1, TPDO2) of a drive when each came once and
        within its limits, else None (two on one identifier are counted).
        The readings stay until :meth:`close`."""
        if r.got1 > 1 or r.got2 > 1:
            self.stats.count("second_tpdo_in_cycle")
            if self.stats.counters["second_tpdo_in_cycle"] <= 10:
                self.event(nid, "two TPDOs on one identifier in a cycle (second producer or late)")
            return None
        if r.got1 == 1 and r.got2 == 1 and not r.rejected:
            t1, t2 = r.tpdo1, r.tpdo2
            if t1 is not None and t2 is not None:
                return t1, t2
        return None

    @staticmethod
    def close(r: CycleReadings) -> None:
        """The cycle's readings are taken: a TPDO from now on is late."""
        r.tpdo1 = r.tpdo2 = None
        r.collected = True
