"""The master's TPDO intake on its own (hil.intake): frames packed by
hil.protocol come out as the readings they carry (to the TPDO quantum), a
reading is taken only when it came once on each identifier and within the
limits, and a TPDO after the readings were taken spoils the next cycle."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil import protocol as p
from hil.intake import SPOOL_LIMIT, TpdoIntake
from hil.node_watch import LinkStats
from hil.plausibility import PlausibilityLimits
from plant.params import PlantConfig

CFG = PlantConfig()
LIMITS = PlausibilityLimits.for_cylinder(CFG.cylinder, CFG.sensors)
NODES = (1, 2, 3, 4)
X_MAX = LIMITS.half_stroke_m + LIMITS.position_margin_m

positions = st.floats(-LIMITS.half_stroke_m, LIMITS.half_stroke_m)
spools = st.floats(-1.0, 1.0)
pressures = st.floats(0.0, CFG.cylinder.relief_pressure_pa)
statuses = st.integers(0, 0xFFFF)
nodes = st.sampled_from(NODES)


def intake(e2e_ok: bool = True) -> tuple[TpdoIntake, list[tuple[int, str]]]:
    events: list[tuple[int, str]] = []
    it = TpdoIntake(
        NODES, LIMITS, LinkStats(), lambda n, what: events.append((n, what)), lambda n, fd: e2e_ok
    )
    it.begin_cycle()
    return it, events


def send(it: TpdoIntake, cob_id: int, data: bytes, fd: bool = False) -> str:
    """Through the handler table, as hil.frames calls it."""
    return it.handlers(fd)[cob_id](cob_id, data)


@given(nodes, statuses, positions, spools, pressures, pressures)
def test_a_classic_pair_round_trips_to_the_tpdo_quantum(nid, sw, x, u, pa, pb):
    it, _ = intake()
    assert send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(sw, x, u)) == "valid"
    assert send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(pa, pb)) == "valid"
    got = it.take(nid, it.readings[nid])
    assert got is not None
    t1, t2 = got
    assert t1.status_word == sw
    assert abs(t1.position_m - x) <= p.POSITION_UNIT_M / 2 + 1e-15
    assert abs(t1.spool - u) <= 0.5 / p.SPOOL_FULL_SCALE + 1e-15
    assert (
        abs(t2.p_a_pa - pa) <= p.PRESSURE_UNIT_PA / 2
        and abs(t2.p_b_pa - pb) <= p.PRESSURE_UNIT_PA / 2
    )
    # The other drives sent nothing: none of theirs is taken.
    assert all(it.take(n, it.readings[n]) is None for n in NODES if n != nid)


@given(nodes, statuses, positions, spools, pressures, pressures, st.integers(0, 255))
def test_an_fd_frame_round_trips_as_the_classic_pair(nid, sw, x, u, pa, pb, counter):
    it, _ = intake()
    cob = p.TPDO_FD_BASE + nid
    assert send(it, cob, p.pack_tpdo_fd(cob, sw, x, u, pa, pb, counter), fd=True) == "valid"
    got = it.take(nid, it.readings[nid])
    classic = (p.unpack_tpdo1(p.pack_tpdo1(sw, x, u)), p.unpack_tpdo2(p.pack_tpdo2(pa, pb)))
    assert got == classic


@given(nodes, statuses, positions, spools, pressures, pressures)
def test_an_fd_frame_that_fails_its_e2e_check_is_not_taken(nid, sw, x, u, pa, pb):
    it, _ = intake(e2e_ok=False)
    cob = p.TPDO_FD_BASE + nid
    assert send(it, cob, p.pack_tpdo_fd(cob, sw, x, u, pa, pb, 0), fd=True) == "implausible"
    assert it.take(nid, it.readings[nid]) is None


@given(nodes, st.floats(1e-6, 0.5), st.booleans(), spools)
def test_a_position_beyond_the_stroke_and_its_margin_is_not_taken(nid, excess, up, u):
    it, _ = intake()
    x = X_MAX + excess if up else -X_MAX - excess
    assert send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, x, u)) == "implausible"
    assert send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6)) == "valid"
    assert it.take(nid, it.readings[nid]) is None


@given(nodes, st.floats(1e-3, 0.9), st.booleans())
def test_a_spool_beyond_its_full_opening_and_margin_is_not_taken(nid, excess, up):
    it, _ = intake()
    u = SPOOL_LIMIT + excess if up else -SPOOL_LIMIT - excess
    assert send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, u)) == "implausible"
    send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6))
    assert it.take(nid, it.readings[nid]) is None


@given(nodes, st.floats(1e4, 1e8), st.booleans(), st.booleans())
def test_a_pressure_outside_its_limits_is_not_taken(nid, excess, high, chamber_a):
    it, _ = intake()
    bad = LIMITS.pressure_max_pa + excess if high else LIMITS.pressure_min_pa - excess
    pa, pb = (bad, 8e6) if chamber_a else (8e6, bad)
    send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, 0.0))
    assert send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(pa, pb)) == "implausible"
    assert it.take(nid, it.readings[nid]) is None


@given(nodes, st.lists(st.sampled_from([1, 2]), max_size=6))
def test_readings_are_taken_only_when_each_identifier_came_exactly_once(nid, arrivals):
    """Any order and number of TPDO1s and TPDO2s in one cycle: the first of
    each is valid, every further one implausible; the cycle's readings are
    taken iff there was one of each, and two on one identifier are counted
    once per cycle."""
    it, events = intake()
    classes = []
    for which in arrivals:
        if which == 1:
            classes.append(send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, 0.0)))
        else:
            classes.append(send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6)))
    n1, n2 = arrivals.count(1), arrivals.count(2)
    assert classes.count("valid") == min(n1, 1) + min(n2, 1)
    assert classes.count("implausible") == len(arrivals) - classes.count("valid")
    got = it.take(nid, it.readings[nid])
    assert (got is not None) == (n1 == 1 and n2 == 1)
    doubled = n1 > 1 or n2 > 1
    assert it.stats.counters.get("second_tpdo_in_cycle", 0) == int(doubled)
    assert len(events) == int(doubled)


@pytest.mark.parametrize("fd", [False, True])
def test_a_tpdo_after_the_readings_were_taken_spoils_the_next_cycle_only(fd):
    it, events = intake()
    nid = 3

    def one_cycle() -> list[str]:
        if fd:
            cob = p.TPDO_FD_BASE + nid
            frame = p.pack_tpdo_fd(cob, p.STATE_ACTIVE, 0.0, 0.0, 8e6, 9e6, 0)
            return [send(it, cob, frame, fd=True)]
        return [
            send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, 0.0)),
            send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6)),
        ]

    r = it.readings[nid]
    assert set(one_cycle()) == {"valid"}
    assert it.take(nid, r) is not None
    it.close(r)
    late = one_cycle() + one_cycle()
    assert set(late) == {"implausible"}  # after the readings: the cycle counted once
    assert it.stats.counters["second_tpdo_in_cycle"] == 1 == len(events)
    assert {n for n, _ in events} == {nid}
    it.begin_cycle()
    assert set(one_cycle()) == {"valid"}  # unique and in limits...
    assert it.take(nid, r) is None  # ...but not trusted after a late one
    it.close(r)
    it.begin_cycle()
    assert set(one_cycle()) == {"valid"}
    assert it.take(nid, r) is not None  # the cycle after: trusted again


def test_late_and_doubled_tpdos_are_noted_ten_times_and_counted_always():
    it, events = intake()
    r = it.readings[1]
    for _ in range(15):
        it.begin_cycle()
        it.close(r)
        send(it, p.TPDO1_BASE + 1, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, 0.0))
    assert it.stats.counters["second_tpdo_in_cycle"] == 15 and len(events) == 10


def send_readings(it: TpdoIntake, nid: int, fd: bool) -> None:
    """One set of a drive's readings: its TPDO1 and TPDO2, or its FD TPDO."""
    if fd:
        cob = p.TPDO_FD_BASE + nid
        send(it, cob, p.pack_tpdo_fd(cob, p.STATE_ACTIVE, 0.0, 0.0, 8e6, 9e6, 0), fd=True)
    else:
        send(it, p.TPDO1_BASE + nid, p.pack_tpdo1(p.STATE_ACTIVE, 0.0, 0.0))
        send(it, p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6))


# A drive's cycles: how many sets of readings come before the master takes
# them, and how many after (late).
cycle_plans = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=1, max_size=8)


@given(nodes, cycle_plans)
def test_classic_and_fd_count_the_same_spoiled_cycles(nid, plan):
    """The same schedule of a drive's readings, once as classic TPDO pairs
    and once as FD TPDOs (one frame carrying both), gives the same count,
    events and trusted cycles; the count is the cycles with a doubled set of
    readings plus those with a late one, counted by hand from the plan."""
    outcomes = []
    for fd in (False, True):
        it, events = intake()
        r, trusted = it.readings[nid], []
        for before, after in plan:
            it.begin_cycle()
            for _ in range(before):
                send_readings(it, nid, fd)
            trusted.append(it.take(nid, r) is not None)
            it.close(r)
            for _ in range(after):
                send_readings(it, nid, fd)
        outcomes.append((it.stats.counters.get("second_tpdo_in_cycle", 0), len(events), trusted))
    assert outcomes[0] == outcomes[1]
    expected = sum(before > 1 for before, _ in plan) + sum(after > 0 for _, after in plan)
    assert outcomes[0][0] == expected


def test_limits_from_the_plant_are_the_ones_applied():
    """The intake reads the limits it is given (a narrower stroke rejects
    what the default takes)."""
    narrow = dataclasses.replace(LIMITS, half_stroke_m=0.01, position_margin_m=0.0)
    it = TpdoIntake(NODES, narrow, LinkStats(), lambda n, w: None, lambda n, fd: True)
    it.begin_cycle()
    assert send(it, p.TPDO1_BASE + 1, p.pack_tpdo1(p.STATE_ACTIVE, 0.02, 0.0)) == "implausible"
    assert send(it, p.TPDO1_BASE + 2, p.pack_tpdo1(p.STATE_ACTIVE, 0.005, 0.0)) == "valid"
