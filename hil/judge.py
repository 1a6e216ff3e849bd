"""The CANopen master's (hil.link) judgement of each cycle's readings: which
drives' readings it takes, and which legs it drops for their sensors or
their response.

Against the limits of hil.plausibility, per drive: the FD TPDO's E2E
check, the position step since the last accepted reading, the spool
against its recent setpoints and its following them, readings repeated
bit for bit, the chambers' response to the valve command, position and
pressures against the valve's flow under the reported spool; and the four
positions together (parity).
What the master knows of each drive is its ``NodeWatch`` (hil.node_watch),
which the judge reads and updates; the judge keeps only the parity's run.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from hil import protocol as p
from hil.e2e import E2E_BACK, E2E_OK, StreamGuard
from hil.node_watch import LinkStats, NodeWatch
from hil.plausibility import RESPONSE_COMMAND_LAG, ParityCheck, PlausibilityLimits
from plant.types import F64

UNKNOWN_LEG = -1
"""``ReadingJudge.parity``: the positions disagree and no leg is suspect."""
PARITY_CYCLES = 2
"""Cycles in a row the positions must disagree before the master acts."""
STEP_RECENT_S = 0.2
"""A leg whose position step was rejected this recently is the suspect
of a parity failure."""


class ReadingJudge:
    """Judges the drives' readings cycle by cycle (see the module)."""

    def __init__(
        self,
        limits: PlausibilityLimits,
        parity_check: ParityCheck,
        miss_limit: int,
        nodes: Mapping[int, NodeWatch],
        e2e: Mapping[int, StreamGuard],
        stats: LinkStats,
        event: Callable[[int, str], None],
    ) -> None:
        self.limits = limits
        self.parity_check = parity_check
        self.miss_limit = miss_limit
        self.nodes = nodes
        self.e2e = e2e
        self.stats = stats
        self.event = event
        self.parity_bad = 0
        """Cycles in a row the four positions disagreed."""
        self.residual_m = 0.0
        """The parity residual of the last cycle it was computed."""

    def e2e_ok(self, nid: int, fd: p.TpdoFd) -> bool:
        """Whether an FD TPDO passes its E2E check. A counter that steps back
        (a replay of recorded frames), or ``miss_limit`` failed frames in a
        row (a frozen or forged stream), drop the drive as a sensor fault
        until it boots again: the master no longer knows what it does."""
        guard = self.e2e[nid]
        verdict = guard.judge(fd.crc_ok, fd.counter)
        if verdict == E2E_OK:
            return True
        self.stats.count(f"e2e_{verdict}")
        w = self.nodes[nid]
        if (verdict == E2E_BACK or guard.bad_in_row >= self.miss_limit) and not w.sensor_fault:
            w.sensor_fault = True
            self.stats.count("e2e_dropped")
            self.event(nid, f"E2E check failed ({verdict}, {guard.bad_in_row} in a row): "
                            "replayed or forged TPDOs, dropped")  # fmt: skip
        return False

    def plausible(
        self,
        nid: int,
        w: NodeWatch,
        readings: tuple[p.Tpdo1, p.Tpdo2],
        now: float,
        period_s: float,
    ) -> bool:
        """Whether a drive's unique, in-limit readings of the cycle are taken:
        the position moved no more than the valve can move it, the spool is
        where its setpoints put it (``miss_limit`` misses in a row allowed),
        the readings are not frozen. A position that keeps jumping is a
        sensor fault (the drive dropped)."""
        t1 = readings[0]
        lim = self.limits
        # Checked against one cycle of full-flow motion whatever the gap
        # since the last accepted reading (short, or the reference is reset):
        # a reading that stays off for miss_limit cycles is a sensor fault.
        if w.x_accepted is not None and not lim.step_ok(t1.position_m, w.x_accepted, period_s):
            stats = self.stats
            stats.count("position_step")
            stats.frames["valid"] -= 1
            stats.frames["implausible"] += 1
            w.step_bad_at = now
            w.step_rejects += 1
            if w.step_rejects >= self.miss_limit and not w.sensor_fault:
                w.sensor_fault = True
                self.event(
                    nid, "position jumped beyond what the valve can move: sensor fault, dropped"
                )
            return False
        if not lim.spool_ok(t1.spool, w.setpoints):
            w.spool_bad += 1
            if w.spool_bad >= self.miss_limit:
                self.stats.count("spool_inconsistent")
                return False
        else:
            w.spool_bad = 0
        return not self.frozen(nid, w, readings)

    def frozen(self, nid: int, w: NodeWatch, readings: tuple[p.Tpdo1, p.Tpdo2]) -> bool:
        """Readings bit-identical for ``limits.frozen_cycles`` cycles: a
        stuck drive, or another node replaying its frames (a drive's noisy
        sensors never repeat so). The leg is dropped as a sensor fault: the
        master no longer knows what it does, and a dropped live drive gets
        centred setpoints (locked)."""
        limit = self.limits.frozen_cycles
        w.frozen = w.frozen + 1 if readings == w.last_readings else 0
        w.last_readings = readings
        if not limit or w.frozen < limit:
            return False
        if not w.sensor_fault:
            w.sensor_fault = True
            self.stats.count("readings_frozen")
            self.event(nid, f"readings identical for {limit} cycles (stuck or replayed): dropped")
        return True

    @staticmethod
    def accepted(w: NodeWatch, position_m: float, now: float) -> None:
        """The cycle's readings were taken: the drive is no longer missing,
        and its position is the reference of the next step check."""
        w.misses = w.step_rejects = 0
        w.x_accepted, w.t_accepted = position_m, now

    def missed(self, w: NodeWatch) -> None:
        """No readings taken this cycle: the response windows start again."""
        w.response.restart()
        w.spool_follow.restart()
        w.flow.restart()
        w.misses += 1
        if w.misses > self.miss_limit and w.step_rejects == 0:
            w.x_accepted = None  # silent for long: the next reading is the new reference

    @staticmethod
    def _followed_and_active(w: NodeWatch) -> bool:
        """Whether the master follows an ACTIVE, started drive: the response
        checks judge only such a drive (any other has its valve centred)."""
        active = (w.status & p.SW_STATE_MASK) == p.STATE_ACTIVE
        return w.following and active and w.phase == "up"

    def _drop_unresponsive(
        self, nid: int, w: NodeWatch, t2: p.Tpdo2, supply_pa: float, counter: str, why: str
    ) -> None:
        """A leg that failed a response check is a failed leg, whatever its
        status word says: floating when its chambers are near tank (bypass
        open), else blocked."""
        near_tank = max(t2.p_a_pa, t2.p_b_pa) < 0.1 * supply_pa
        w.response_fault = "floating" if near_tank else "blocked"
        self.stats.count(counter)
        self.event(nid, f"{why} ({w.response_fault}): dropped")

    def response(self, nid: int, w: NodeWatch, t1: p.Tpdo1, t2: p.Tpdo2, period_s: float) -> None:
        """A followed, ACTIVE drive's chambers must answer its setpoints
        (plausibility.ResponseCheck; the setpoint of RESPONSE_COMMAND_LAG
        cycles ago)."""
        check = self.limits.response
        if check is None or not self._followed_and_active(w):
            w.response.restart()
            return
        if w.response_fault != "none":
            return
        u = w.setpoints[-RESPONSE_COMMAND_LAG]
        if w.response.step(check, u, t1.position_m, t2.p_a_pa, t2.p_b_pa, period_s):
            self._drop_unresponsive(nid, w, t2, check.leg.supply_pa, "response_inconsistent",
                                    "chambers do not follow the valve command")  # fmt: skip

    def spool_follows(
        self, nid: int, w: NodeWatch, t1: p.Tpdo1, t2: p.Tpdo2, period_s: float
    ) -> None:
        """A followed, ACTIVE drive's spool must follow its setpoints
        (plausibility.SpoolFollowCheck), however quiet its sensors (a stuck
        spool, or another node replaying the drive's frames)."""
        check = self.limits.spool_follow
        if check is None or not self._followed_and_active(w):
            w.spool_follow.restart()
            return
        if w.response_fault != "none":
            return
        if w.spool_follow.step(check, t1.spool, period_s):
            self._drop_unresponsive(nid, w, t2, check.supply_pa, "spool_not_following",
                                    "spool does not follow its setpoints")  # fmt: skip

    def flows(self, nid: int, w: NodeWatch, t1: p.Tpdo1, t2: p.Tpdo2, period_s: float) -> bool:
        """A followed, ACTIVE drive's position and pressures must obey its
        valve's flow under its spool (plausibility.FlowCheck): a replay whose
        spool copies the setpoints while its position and pressures stay
        put. True when the leg is dropped now: the caller restarts the
        drive, and its readings are judged anew once it is up again (the
        verdict does not latch: forged readings that pass every other check
        drop a healthy drive only while they come)."""
        check = self.limits.flow
        if check is None or not self._followed_and_active(w):
            w.flow.restart()
            return False
        if w.response_fault != "none":
            return False
        if not w.flow.step(check, t1.position_m, t2.p_a_pa, t2.p_b_pa, t1.spool, period_s):
            return False
        w.flow_fault = True
        w.flow.restart()
        self._drop_unresponsive(nid, w, t2, check.leg.supply_pa, "flow_inconsistent",
                                "position and pressures do not obey the valve's flow")  # fmt: skip
        return True

    def parity(
        self,
        all_fresh: bool,
        health: F64,
        positions_m: F64,
        node_ids: tuple[int, ...],
        now: float,
    ) -> int | None:
        """The four positions, all fresh and trusted, must agree with one
        pose (plausibility.ParityCheck). After PARITY_CYCLES cycles in a row
        they do not: the index of the leg whose step check failed in the
        last STEP_RECENT_S, when it alone did (dropped here as a sensor
        fault; the caller takes its health), else UNKNOWN_LEG (a safe hold
        is the caller's). None otherwise."""
        # (Python's comparisons, not numpy's on four numbers: 1 us, not 5)
        if not all_fresh or not all(map((0.0).__lt__, health.tolist())):
            self.parity_bad = 0
            return None
        self.residual_m = self.parity_check.residual(positions_m)
        if self.residual_m <= self.parity_check.threshold_m:
            self.parity_bad = 0
            return None
        self.parity_bad += 1
        if self.parity_bad < PARITY_CYCLES:
            return None
        nodes = self.nodes
        recent = [
            (k, nid)
            for k, nid in enumerate(node_ids)
            if now - nodes[nid].step_bad_at < STEP_RECENT_S and nodes[nid].step_bad_at >= 0
        ]
        self.stats.count("sensors_inconsistent")
        if len(recent) != 1:
            return UNKNOWN_LEG
        k, nid = recent[0]
        nodes[nid].sensor_fault = True
        self.event(
            nid, f"position sensor disagrees (residual {self.residual_m * 1e3:.2f} mm): dropped"
        )
        return k
