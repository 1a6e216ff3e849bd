"""The master's fault-report confirmation (hil.fault_report) against the
rules the README states for it, over generated status-word sequences:
a fault is confirmed by two FAULT status words in a row, a lone one that
the next status word contradicts is counted and dropped, a confirmed fault the status keeps
contradicting for CONTRADICTED_FAULT_CYCLES cycles gets a restart."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from hil import protocol as p
from hil.fault_report import CONTRADICTED_FAULT_CYCLES, NOTHING, judge_status
from hil.node_watch import NodeWatch

STATES = st.sampled_from(sorted(p.STATE_NAMES))
NOT_FAULT = st.sampled_from(sorted(set(p.STATE_NAMES) - {p.STATE_FAULT}))
# Bits above the state field (e.g. a toggle or warning bit) must not change the verdict.
HIGH_BITS = st.integers(0, 0xFFFF >> 3).map(lambda v: v << 3)


def up() -> NodeWatch:
    return NodeWatch(phase="up")


@given(st.lists(STATES, max_size=40), HIGH_BITS)
def test_a_fault_is_confirmed_exactly_at_its_second_consecutive_fault_status(states, high):
    w = up()
    verdicts = [judge_status(w, s | high) for s in [*states, p.STATE_FAULT, p.STATE_FAULT]]
    seq = [*states, p.STATE_FAULT, p.STATE_FAULT]
    pairs = [k for k in range(1, len(seq)) if seq[k - 1] == seq[k] == p.STATE_FAULT]
    confirmed = [k for k, v in enumerate(verdicts) if v.event == "fault confirmed"]
    assert confirmed == pairs[:1]
    assert w.fault == "confirmed"


@given(NOT_FAULT, HIGH_BITS)
def test_a_lone_fault_status_that_the_next_contradicts_is_counted_and_dropped(a, high):
    w = up()
    first = judge_status(w, p.STATE_FAULT | high)
    # A lone FAULT is not followed this cycle, like a miss, and not yet a verdict.
    assert first is NOTHING and w.fault == "suspect" and w.misses == 1
    assert w.status == p.STATE_ACTIVE
    second = judge_status(w, a | high)
    assert second.contradicted and not second.restart and w.fault == "none"


@given(st.lists(st.booleans(), min_size=1, max_size=3 * CONTRADICTED_FAULT_CYCLES), NOT_FAULT)
def test_a_confirmed_fault_is_restarted_after_its_status_contradicts_it_long_enough(faults, other):
    w = up()
    w.fault = "confirmed"
    run = 0
    for is_fault in faults:
        v = judge_status(w, p.STATE_FAULT if is_fault else other)
        run = 0 if is_fault else run + 1
        assert v.restart == (run == CONTRADICTED_FAULT_CYCLES)
        if v.restart:
            run = 0
        assert v.event is None and w.fault == "confirmed"


@given(st.lists(st.booleans(), max_size=6), NOT_FAULT)
def test_after_the_restart_two_cycles_without_fault_clear_it(faults, other):
    w = up()
    w.fault, w.recheck = "confirmed", True
    run = 0
    for is_fault in [*faults, False, False]:
        v = judge_status(w, p.STATE_FAULT if is_fault else other)
        run = 0 if is_fault else run + 1
        if run == 2:
            assert v.event == f"fault cleared: {p.STATE_NAMES[other]} after its restart"
            assert w.fault == "none" and not w.recheck
            return
        assert v is NOTHING
    raise AssertionError("two non-FAULT status words after the restart must clear the fault")
