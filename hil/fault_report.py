"""How the master confirms a drive's fault report (hil.link), as a function
of what it knows of the drive (hil.node_watch.NodeWatch) and the status word
of the drive's accepted TPDO1.

A fault report is confirmed by a second, independent indication (EMCY and
a FAULT status word, or FAULT in two cycles); one that the drive's next
status words contradict is counted and the drive kept. A confirmed fault
the drive's status keeps contradicting gets the drive restarted, since a
real fault keeps it in FAULT (and from FAULT a drive cannot be started).
"""

from __future__ import annotations

from typing import NamedTuple

from hil import protocol as p
from hil.node_watch import NodeWatch

CONTRADICTED_FAULT_CYCLES = 10
"""Cycles a drive whose fault was confirmed may report another state before
the master restarts it to see (a real fault keeps it in FAULT)."""


class StatusVerdict(NamedTuple):
    """What the link does after a status word: log ``event`` (if any),
    restart the drive, count a contradicted report."""

    event: str | None = None
    restart: bool = False
    contradicted: bool = False


NOTHING = StatusVerdict()
"""The verdict of almost every cycle: nothing to log or do."""


def judge_status(w: NodeWatch, status_word: int) -> StatusVerdict:
    """Fold one accepted status word into the drive's fault report (``w``
    is updated in place) and say what the link must do about it."""
    state = status_word & p.SW_STATE_MASK
    w.status = status_word
    if w.fault == "confirmed":
        return _recheck_confirmed(w, state)
    if state == p.STATE_FAULT:
        w.fault_cycles += 1
        if w.fault == "suspect" or w.fault_cycles >= 2:
            w.fault, w.fault_cycles = "confirmed", 0
            return StatusVerdict(event="fault confirmed")
        w.fault = "suspect"
        # One FAULT status alone: not followed this cycle, like a miss.
        w.status = p.STATE_ACTIVE
        w.misses += 1
    elif w.fault == "suspect":
        w.fault_cycles += 1
        if w.fault_cycles >= 2:
            w.fault, w.fault_cycles = "none", 0
            return StatusVerdict(
                event="fault report contradicted by the drive's status", contradicted=True
            )
    else:
        w.fault_cycles = 0
    return NOTHING


def _recheck_confirmed(w: NodeWatch, state: int) -> StatusVerdict:
    # A latched fault stays FAULT through an NMT restart; a fault the drive
    # does not report after one was forged (two forged indications; before,
    # only a boot cleared it: fuzz lost drives).
    w.fault_cycles = w.fault_cycles + 1 if state != p.STATE_FAULT else 0
    if w.recheck and w.fault_cycles >= 2:
        w.fault, w.fault_cycles, w.recheck = "none", 0, False
        return StatusVerdict(event=f"fault cleared: {p.STATE_NAMES[state]} after its restart")
    if not w.recheck and w.fault_cycles >= CONTRADICTED_FAULT_CYCLES and w.phase == "up":
        w.fault_cycles = 0
        return StatusVerdict(restart=True)
    return NOTHING
