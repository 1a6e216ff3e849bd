"""Injected bus faults: detection, the controller's reaction, recovery,
counts, and nothing crashes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.base import D_MODE, MODE_FOUR_LEGS, MODE_HOLD, MODE_LOCKED, MODE_THREE_LEGS
from engine.hil_params import BusFault, HilParams
from engine.scenario import FaultConfig
from hil import protocol as p
from hil.run import run_lockstep


def run(sc, *faults):
    r = run_lockstep(sc, HilParams(faults=faults), show_progress=False)
    rows = r.run.rows
    mode = rows.diag[:, D_MODE]
    err = np.degrees(np.abs(rows.x[:, :3] - rows.ref[:, :3]).max())
    return r, r.summary(), mode, err


def cycle(sc, t):
    return int(round(t / sc.period_s))


WATCHDOG_S = p.SETPOINT_TIMEOUT_MS / 1000


def chamber_min_mpa(r):  # type: ignore[no-untyped-def]
    return r.run.rows.x[:, 14:22].min() / 1e6


def test_silent_node_is_detected_locked_and_recovers(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="silent", node=2, start_s=0.5, end_s=1.0))
    lost = s["lost_at_s"]["2"]
    assert 0 < lost - 0.5 <= 3 * sc.period_s  # the miss limit: three cycles
    # Back with its next heartbeat (it proves the node OPERATIONAL again).
    back = s["recovered_at_s"]["2"]
    assert 1.0 <= back <= 1.0 + p.HEARTBEAT_MS / 1000 + 2 * sc.period_s
    # Quiet: passive for the drive's watchdog time, then a locked leg (it is
    # centred either way), so the other legs stop pushing against it.
    assert np.all(mode[cycle(sc, lost) : cycle(sc, lost + WATCHDOG_S) - 1] == MODE_THREE_LEGS)
    assert np.all(mode[cycle(sc, lost + WATCHDOG_S) + 1 : cycle(sc, 0.99)] == MODE_LOCKED)
    assert np.all(mode[cycle(sc, back) + 1 :] == MODE_FOUR_LEGS)
    # Taken as passive throughout, the other legs drew a chamber to vapour pressure.
    assert chamber_min_mpa(r) > 0.5
    assert err < 1.5 and s["fault_counts"]["silent"] > 0


def test_bus_off_for_a_period(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="bus_off", node=3, start_s=0.5, end_s=0.8))
    lost = s["lost_at_s"]["3"]
    assert lost - 0.5 <= 3 * sc.period_s
    assert np.all(mode[cycle(sc, lost + WATCHDOG_S) + 1 : cycle(sc, 0.79)] == MODE_LOCKED)
    assert mode[-1] == MODE_FOUR_LEGS and err < 0.75 and chamber_min_mpa(r) > 0.5


def test_losing_leg_4_on_the_bus_holds_safely(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="silent", node=4, start_s=0.5))
    assert np.all(mode[cycle(sc, 0.52) :] == MODE_HOLD)
    assert np.all(r.run.rows.u[cycle(sc, 0.52) :, :3] == 0.0)  # commands of legs 1-3: centred
    v = r.run.rows.x[-50:, 3:6]
    assert np.abs(v).max() < 0.02  # the platform came to rest


def test_babbling_node_starves_the_bus_and_the_controller_holds(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="babble", node=9, babble_id=0x001, start_s=0.5,
                                       end_s=0.7))  # fmt: skip
    assert set(s["lost_at_s"]) == {"1", "2", "3", "4"}
    assert all(v - 0.5 <= 3 * sc.period_s for v in s["lost_at_s"].values())
    assert np.all(mode[cycle(sc, 0.52) :] == MODE_HOLD)  # latched: an operator re-enables
    # The drives' watchdogs centred their spools when the setpoints stopped.
    assert {e["code"] for e in s["emcy"]} == {f"0x{p.EMCY_SETPOINT_TIMEOUT:04X}"}
    assert s["fault_counts"]["babble"] > 1000


def test_dropped_frames_are_survived(hil_scenario):
    r, s, mode, err = run(hil_scenario, BusFault(kind="drop", cob_id=0x181, probability=0.2,
                                                 burst=2))  # fmt: skip
    assert s["fault_counts"]["dropped"] > 100
    assert err < 0.1  # leg 1 drops in and out; tracking holds


def test_corrupted_payloads_are_screened(hil_scenario):
    # Node 1's position frames: a corrupted SDO response during a re-configuration
    # still ends it for good (issue 20, item 3), so which frames the seeded draws
    # hit would decide the outcome with every frame of the node corrupted.
    r, s, mode, err = run(hil_scenario, BusFault(kind="corrupt", cob_id=0x181, probability=0.3))
    assert s["fault_counts"]["corrupted"] > 100
    assert s["implausible_at_controller"] > 10
    assert err < 1.0


@pytest.mark.parametrize("node", [0, 2])
def test_wrong_dlc_frames_are_counted_never_fatal(hil_scenario, node):
    r, s, mode, err = run(hil_scenario, BusFault(kind="wrong_dlc", node=node, probability=0.3))
    counted = s["malformed_at_drives"] if node == 0 else s["malformed_at_controller"]
    assert counted == s["fault_counts"]["wrong_dlc"] > 100
    assert err < 0.5


def test_delay_and_jitter_raise_latency(hil_scenario):
    base = run(hil_scenario)[1]
    # Delays shorter than the other drives' TPDOs hide in the bus queue; 1 ms shows.
    r, s, mode, err = run(hil_scenario, BusFault(kind="delay", node=4, delay_s=1e-3,
                                                 jitter_s=2e-4))  # fmt: skip
    assert s["sync_to_tpdo_median_us"] > base["sync_to_tpdo_median_us"] + 250
    assert err < 0.1 and np.all(mode == MODE_FOUR_LEGS)


def test_lost_setpoints_trip_the_drive_watchdog(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="silent", node=0, cob_id=p.RPDO1_BASE + 2,
                                       start_s=0.5, end_s=0.8))  # fmt: skip
    emcy = [e for e in s["emcy"] if e["node"] == 2]
    assert emcy and emcy[0]["code"] == f"0x{p.EMCY_SETPOINT_TIMEOUT:04X}"
    assert 0.5 < emcy[0]["t"] <= 0.5 + 0.02 + 2 * sc.period_s  # 0x2000 = 20 ms
    # The drive reports HOLD: its spool is centred, a locked leg at once.
    assert np.all(mode[cycle(sc, emcy[0]["t"]) + 2 : cycle(sc, 0.79)] == MODE_LOCKED)
    assert mode[-1] == MODE_FOUR_LEGS  # setpoints back: ACTIVE again
    assert chamber_min_mpa(r) > 0.5


quiet_faults = st.builds(
    BusFault,
    kind=st.sampled_from(["silent", "bus_off", "drop", "wrong_dlc"]),
    node=st.integers(1, 3),
    start_s=st.floats(0.2, 0.6),
    end_s=st.floats(0.65, 1.1),
    probability=st.floats(0.2, 0.6),
    burst=st.integers(1, 20),
)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fault=quiet_faults, valve=st.sampled_from(["float", "block"]))
def test_the_master_says_locked_only_of_legs_the_drives_hold(hil_scenario, fault, valve):
    """Against what the emulated drives do (the plant's bypass and spool):
    a leg reported locked (-1) is held, never floating; a floating leg is
    reported passive within a few cycles; a leg quiet for longer than the
    watchdog time is reported locked. The same drive then faults on a clean
    bus: a drive that faults while none of its frames get through cannot be
    told from one that is still centred (it is reported locked)."""
    drive_fault = FaultConfig(leg=fault.node, time_s=1.2, valve=valve)
    sc = dataclasses.replace(hil_scenario, duration_s=1.35, fault=drive_fault)
    r = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    rows, leg = r.run.rows, fault.node - 1
    health, bypass, spool = rows.health, rows.bypass, rows.x[:, 6:10]
    assert not np.any((health == -1.0) & (bypass > 0.0))
    opened = np.flatnonzero(bypass[:, leg] > 0.0)
    assert (len(opened) > 0) == (valve == "float")
    if len(opened):
        grace = 5  # EMCY, then the status word confirms it
        assert np.all(health[opened[0] + grace :, leg] == 0.0)
    settle = int(round(0.02 / sc.period_s))  # the spool's own lag after the last command
    for k in range(4):
        held = np.convolve(health[:, k] == -1.0, np.ones(settle), "valid") == settle
        assert np.all(np.abs(spool[settle - 1 :, k][held]) < 0.05)
    if fault.kind in ("silent", "bus_off") and fault.end_s - fault.start_s > 0.1:
        lost = r.summary()["lost_at_s"][str(fault.node)]
        quiet = slice(cycle(sc, lost + WATCHDOG_S) + 1, cycle(sc, fault.end_s))
        assert np.all(health[quiet, leg] == -1.0)
