"""Lockstep HIL over the virtual bus: equal to the direct link, deterministic,
drive state machine and start-up."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.closed_loop import run_closed_loop
from engine.hil_params import HilParams
from hil import protocol as p
from hil.run import run_lockstep


def errors(rows):
    return rows.x[:, :3] - rows.ref[:, :3]


def test_lockstep_tracking_equals_direct_link_up_to_can_quantisation(hil_scenario):
    can_run = run_lockstep(hil_scenario, HilParams(), show_progress=False)
    # RPDOs are synchronous: a setpoint acts from the next SYNC, i.e. one cycle
    # late, which the direct link reproduces with its computation delay.
    direct = run_closed_loop(dataclasses.replace(hil_scenario, computation_delay=True),
                             show_progress=False)  # fmt: skip
    e_can, e_dir = errors(can_run.run.rows), errors(direct.rows)
    rms_can = np.sqrt(np.mean(e_can**2, axis=0))
    rms_dir = np.sqrt(np.mean(e_dir**2, axis=0))
    np.testing.assert_allclose(rms_can, rms_dir, rtol=0.02)
    # Pointwise the two differ only by what 1 kPa pressure and 1/16384 spool
    # counts change: measured 1.8e-5 rad (0.001 deg) with and without the
    # friction feed-forward; relative to the peak error it is 11 % without
    # and 27 % with it, because the feed-forward removes the error's spikes
    # at the velocity reversals (peak 1.7e-4 -> 6.6e-5 rad), not because the
    # two links part. Bound it in absolute terms.
    assert np.abs(e_can - e_dir).max() < 2.5e-5
    # The positions the controller saw over CAN are the true ones to within
    # the sensor's 1 um quantisation: the TPDO's 1 um unit adds nothing.
    rows = can_run.run.rows
    assert np.abs(rows.meas[5:, 0:4] - rows.legs[5:, 0:4]).max() <= 0.5e-6 + 1e-12


def test_lockstep_is_deterministic(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=0.5)
    a = run_lockstep(sc, HilParams(), show_progress=False)
    b = run_lockstep(sc, HilParams(), show_progress=False)
    assert np.array_equal(a.run.rows.x, b.run.rows.x)
    assert [r.cob_id for r in a.segment.arbiter.records] == [
        r.cob_id for r in b.segment.arbiter.records
    ]


def test_startup_brings_every_drive_to_active(hil_scenario):
    sc = dataclasses.replace(hil_scenario, duration_s=0.05)
    r = run_lockstep(sc, HilParams(), show_progress=False)
    assert set(r.info) == {1, 2, 3, 4}
    assert all(v["device_type"] == p.DEVICE_TYPE for v in r.info.values())
    assert all(d.state == p.STATE_ACTIVE for d in r.segment.drives)
    assert all(v["heartbeat_ms"] == 50 for v in r.info.values())
    assert np.all(r.run.rows.health == 1.0)
    s = r.summary()
    assert 50 < s["bus_load_measured_pct"] < 80
    assert 0 < s["sync_to_tpdo_median_us"] < 2000


def test_drive_fault_emcy_drops_the_leg(hil_scenario):
    from controller.base import D_MODE, MODE_THREE_LEGS
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(hil_scenario, fault=FaultConfig(leg=2, time_s=0.5))
    r = run_lockstep(sc, HilParams(), show_progress=False)
    st = r.segment.link.stats
    assert (0.5, 2, 0xFF00) in [(round(t, 3), n, c) for t, n, c in st.emcy]
    assert st.lost_at[2] - 0.5 <= 2 * sc.period_s  # detected within a cycle or two
    assert np.all(r.run.rows.diag[260:, D_MODE] == MODE_THREE_LEGS)
    assert r.segment.drives[1].state == p.STATE_FAULT


@pytest.mark.parametrize(("leg", "valve"), [(1, "block"), (2, "float"), (4, "default")])
def test_a_faulted_drive_is_reported_by_its_fault_reaction_as_the_direct_link_does(
    hil_scenario, leg, valve
):
    """The master reads each drive's fault reaction (0x2002) at configuration:
    a drive in FAULT that centres its spool is a locked leg (health -1), one
    that opens its bypass a passive one (0). Over CAN the controller then
    takes the structure the direct link gives it for the same fault."""
    from controller.base import D_MODE
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(hil_scenario, fault=FaultConfig(leg=leg, time_s=0.5, valve=valve))
    can_rows = run_lockstep(sc, HilParams(), show_progress=False).run.rows
    direct = run_closed_loop(dataclasses.replace(sc, computation_delay=True),
                             show_progress=False).rows  # fmt: skip
    late = slice(int(0.6 / sc.period_s), None)  # after the fault is confirmed
    want = -1.0 if sc.fault.fail_safe(leg) == "block" else 0.0
    assert np.all(can_rows.health[late, leg - 1] == want)
    assert np.all(direct.health[late, leg - 1] == want)
    assert np.array_equal(can_rows.diag[late, D_MODE], direct.diag[late, D_MODE])
