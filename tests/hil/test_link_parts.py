"""The master's judgement on its own, frame by frame, without a bus: the
stale-heartbeat limit, the pressure and position bounds, the fault-report
confirmation."""

from __future__ import annotations

import dataclasses

import can
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hil import protocol as p
from hil.link import CanDriveLink
from hil.plausibility import ParityCheck, PlausibilityLimits
from plant.params import PlantConfig

CFG = PlantConfig()
LIMITS = PlausibilityLimits.for_cylinder(CFG.cylinder, CFG.sensors)


def master(limits: PlausibilityLimits | None = None) -> CanDriveLink:
    # These frames repeat bit for bit: the frozen-readings check is off but
    # where it is the subject (test_readings_that_repeat_bit_for_bit_...).
    limits = limits or dataclasses.replace(LIMITS, frozen_cycles=0, response=None)
    link = CanDriveLink(lambda cob, data: None, limits, ParityCheck(CFG.geometry, 5e-4))
    for w in link.nodes.values():
        w.phase = "up"
    return link


def frame(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def cycle(link: CanDriveLink, t: float, status=p.STATE_ACTIVE, pa=8e6, pb=9e6, hb: bool = False):
    link.begin_cycle(t)
    for nid in (1, 2, 3, 4):
        link.receive(frame(p.TPDO1_BASE + nid, p.pack_tpdo1(status, 0.0, 0.0)))
        link.receive(frame(p.TPDO2_BASE + nid, p.pack_tpdo2(pa, pb)))
        if hb:
            link.receive(frame(p.HEARTBEAT_BASE + nid, bytes([p.NMT_OPERATIONAL])))
    meas, health = np.zeros(16), np.zeros(4)
    link.collect(meas, health)
    return meas, health


def test_a_heartbeat_older_than_one_and_a_half_periods_loses_the_drive():
    link = master()
    cycle(link, 0.0, hb=True)
    limit = 1.5 * p.HEARTBEAT_MS / 1000
    _, h = cycle(link, limit - 1e-4)
    assert np.all(h == 1.0)  # TPDOs fine, heartbeat just in time
    _, h = cycle(link, limit + 1e-4)
    # Lost, and locked at once: centred by the master's setpoints to a
    # dropped leg, or in HOLD by its watchdog if it no longer hears them.
    assert np.all(h == -1.0)
    _, h = cycle(link, limit + 1e-4 + p.SETPOINT_TIMEOUT_MS / 1000)
    assert np.all(h == -1.0)


@pytest.mark.parametrize(
    ("pa", "ok"),
    [(0.0, True), (LIMITS.pressure_min_pa + 1e3, True), (LIMITS.pressure_min_pa - 1e3, False),
     (CFG.cylinder.relief_pressure_pa + 0.5e6, True), (LIMITS.pressure_max_pa + 1e3, False)],
)  # fmt: skip
def test_absolute_pressures_must_lie_in_zero_to_relief_plus_margin(pa, ok):
    link = master()
    cycle(link, 0.0, hb=True)
    meas, _ = cycle(link, 0.002, pa=pa)
    got = link.stats.frames
    assert (got["implausible"] == 0) == ok
    assert (meas[4] == pytest.approx(round(pa / 1e3) * 1e3)) == ok


def test_a_fault_needs_two_indications_and_then_latches():
    link = master()
    cycle(link, 0.0, hb=True)
    _, h = cycle(link, 0.002, status=p.STATE_FAULT)  # one FAULT status: held over
    assert np.all(h == 1.0)
    _, h = cycle(link, 0.004)  # contradicted next cycle... and once more
    _, h = cycle(link, 0.006)
    assert link.stats.counters["fault_report_contradicted"] == 4 and np.all(h == 1.0)
    # EMCY plus FAULT status: confirmed at once, and ACTIVE frames do not undo it.
    link.receive(frame(p.EMCY_BASE + 2, (0xFF00).to_bytes(2, "little") + bytes(6)))
    link.begin_cycle(0.008)
    for nid in (1, 2, 3, 4):
        s = p.STATE_FAULT if nid == 2 else p.STATE_ACTIVE
        link.receive(frame(p.TPDO1_BASE + nid, p.pack_tpdo1(s, 0.0, 0.0)))
        link.receive(frame(p.TPDO2_BASE + nid, p.pack_tpdo2(8e6, 9e6)))
    h = np.zeros(4)
    link.collect(np.zeros(16), h)
    assert h[1] == 0.0
    _, h = cycle(link, 0.010)
    assert h[1] == 0.0 and link.nodes[2].fault == "confirmed"
    # ...but a confirmed fault the status keeps contradicting (two forged
    # indications) gets the drive restarted: a real fault stays FAULT.
    from hil.fault_report import CONTRADICTED_FAULT_CYCLES

    for k in range(1, CONTRADICTED_FAULT_CYCLES - 1):  # 0.010 s was the first
        _, h = cycle(link, 0.010 + 0.002 * k)
        assert h[1] == 0.0 and link.nodes[2].phase == "up"
    _, h = cycle(link, 0.010 + 0.002 * (CONTRADICTED_FAULT_CYCLES - 1))
    assert h[1] == 0.0 and link.nodes[2].phase == "configuring"
    assert any(
        "contradicted by its status: restart" in e for _, n, e in link.stats.events if n == 2
    )


def test_readings_that_repeat_bit_for_bit_drop_the_drive_as_locked():
    """Noisy sensors (10 kPa, ten TPDO counts) never repeat exactly: three
    identical cycles are a stuck drive or a replay; varying readings are kept."""
    assert LIMITS.frozen_cycles == 3
    link = master(LIMITS)
    cycle(link, 0.0, hb=True)
    for k in range(1, 6):  # varying pressures: kept
        _, h = cycle(link, 0.002 * k, pa=8e6 + 1e3 * k)
    assert np.all(h == 1.0) and "readings_frozen" not in link.stats.counters
    health = [cycle(link, 0.002 * k)[1] for k in range(6, 10)]  # the same frames from now
    assert np.all(health[1] == 1.0) and np.all(health[2] == 1.0)  # repeated once, twice
    assert np.all(health[3] == -1.0)  # three times: dropped, a locked leg
    assert link.stats.counters["readings_frozen"] == 4
    noiseless = dataclasses.replace(CFG.sensors, pressure_noise_pa=1e3)
    assert PlausibilityLimits.for_cylinder(CFG.cylinder, noiseless).frozen_cycles == 0


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 3.0), st.booleans())
@example(1.0, False)
@example(1.0 + 1e-9, False)
def test_a_pre_operational_heartbeat_after_the_start_is_stale_within_the_sdo_patience(
    late, took_it
):
    """After the NMT start (hil.configuration.started) a heartbeat that says
    PRE-OPERATIONAL may have been sent before the drive took the start: it
    is counted and passed over for as long as an SDO answer may come late
    (SdoClient.patience_s), then it takes the drive down; once a heartbeat
    said OPERATIONAL (``took_it``), the next one that does not is a fall at
    once. ``late``: its time after the start, in patiences."""
    from hil.configuration import started

    link = master()
    link.now = 0.0
    started(link, 2)
    patience = link.sdo.patience_s()
    assert patience == pytest.approx(3 * link.sdo.timeout_s)  # three tries (hil.sdo)
    if took_it:
        link.receive(frame(p.HEARTBEAT_BASE + 2, bytes([p.NMT_OPERATIONAL])))
    link.now = late * patience
    link.receive(frame(p.HEARTBEAT_BASE + 2, bytes([p.NMT_PREOP_STATE])))
    stale = not took_it and late <= 1.0
    downs = [(n, e) for _, n, e in link.stats.events if e.startswith("down")]
    # (taken down, it is configured again at once: its first restart)
    assert downs == ([] if stale else [(2, "down: heartbeat reports PRE-OPERATIONAL")])
    assert link.nodes[2].phase == ("up" if stale else "configuring")
    assert link.stats.counters.get("heartbeat_before_start", 0) == int(stale)
