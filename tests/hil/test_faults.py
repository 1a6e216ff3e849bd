"""Injected bus faults: detection, the controller's reaction, recovery,
counts, and nothing crashes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from controller.base import (
    MODE_FOUR_LEGS,
    MODE_HOLD,
    MODE_LOCKED,
    REFERENCE,
    D,
)
from controller.structure import LOCKED_FADE_MAX_S
from engine.hil_params import BusFault, HilParams
from engine.scenario import FaultConfig
from hil import protocol as p
from hil.run import run_lockstep
from plant.model import S
from plant.sensors import MEASUREMENTS
from plant.state import STATE

from .checks import beyond_workspace_deg


def run(sc, *faults):
    r = run_lockstep(sc, HilParams(faults=faults), show_progress=False)
    rows = r.run.rows
    mode = rows.diag[:, D.mode]
    err = np.degrees(np.abs(rows.x[:, STATE.slice("q")] - rows.ref[:, REFERENCE.slice("q")]).max())
    return r, r.summary(), mode, err


def cycle(sc, t):
    return int(round(t / sc.period_s))


WATCHDOG_S = p.SETPOINT_TIMEOUT_MS / 1000


def chamber_min_mpa(r):  # type: ignore[no-untyped-def]
    return r.run.rows.x[:, STATE.slice("pa", "pb")].min() / 1e6


def test_silent_node_is_detected_locked_and_recovers(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="silent", node=2, start_s=0.5, end_s=1.0))
    lost = s["lost_at_s"]["2"]
    assert 0 < lost - 0.5 <= 3 * sc.period_s  # the miss limit: three cycles
    # Back with its next heartbeat (it proves the node OPERATIONAL again).
    back = s["recovered_at_s"]["2"]
    assert 1.0 <= back <= 1.0 + p.HEARTBEAT_MS / 1000 + 2 * sc.period_s
    # Quiet: a locked leg from the cycle it is dropped (it hears the
    # master's centred setpoints), so the other legs never push against it.
    assert np.all(mode[cycle(sc, lost) + 1 : cycle(sc, 0.99)] == MODE_LOCKED)
    assert np.all(mode[cycle(sc, back) + 1 :] == MODE_FOUR_LEGS)
    # Taken as passive throughout, the other legs drew a chamber to vapour
    # pressure. Then the lowest was one cycle at 0.28 MPa during the rejoin
    # at 1.08 s, blended from the three-leg solution; blended from the forces
    # the legs hold, 2.07 MPa (at 0.54 s, while it was taken as passive for
    # the watchdog time); locked at once, 2.60 MPa (0.53 s).
    assert chamber_min_mpa(r) > 0.5
    assert err < 1.5 and s["fault_counts"]["silent"] > 0


def test_bus_off_for_a_period(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="bus_off", node=3, start_s=0.5, end_s=0.8))
    lost = s["lost_at_s"]["3"]
    assert lost - 0.5 <= 3 * sc.period_s
    assert np.all(mode[cycle(sc, lost) + 1 : cycle(sc, 0.79)] == MODE_LOCKED)
    assert mode[-1] == MODE_FOUR_LEGS and err < 0.75 and chamber_min_mpa(r) > 0.5


def test_losing_leg_4_on_the_bus_locks_it_and_legs_1_to_3_go_on(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="silent", node=4, start_s=0.5))
    lost = s["lost_at_s"]["4"]
    # A locked leg from the cycle it is dropped (before: passive for the
    # watchdog time, legs 1-3 holding yaw by their common tension): roll
    # and pitch go on along its constraint.
    assert np.all(mode[cycle(sc, lost) + 1 :] == MODE_LOCKED)
    assert np.any(r.run.rows.u[cycle(sc, 0.6) :, :3] != 0.0)  # legs 1-3 still driven
    assert chamber_min_mpa(r) > 0.5
    # Yaw stays where the locked leg holds it (so err, against the scenario's
    # reference, is large); the platform stays in the workspace.
    q = np.degrees(np.abs(r.run.rows.x[:, STATE.slice("q")])).max(axis=0)
    assert np.all(q < [3.0, 3.0, 5.0]), q


def test_babbling_node_starves_the_bus_and_the_controller_holds_until_it_stops(hil_scenario):
    sc = hil_scenario
    r, s, mode, err = run(sc, BusFault(kind="babble", node=9, babble_id=0x001, start_s=0.5,
                                       end_s=0.7))  # fmt: skip
    assert set(s["lost_at_s"]) == {"1", "2", "3", "4"}
    assert all(v - 0.5 <= 3 * sc.period_s for v in s["lost_at_s"].values())
    # Held while the babble starves the bus; four legs again (not latched)
    # once every drive is back after it, without nearing vapour pressure.
    back = max(s["recovered_at_s"].values())
    assert sorted(s["recovered_at_s"]) == ["1", "2", "3", "4"] and 0.7 < back < 1.0
    assert np.all(mode[cycle(sc, 0.52) : cycle(sc, back) - 1] == MODE_HOLD)
    assert np.all(mode[cycle(sc, back) + 1 :] == MODE_FOUR_LEGS)
    assert r.run.rows.x[:, STATE.slice("pa", "pb")].min() > 0.5e6
    # The drives' watchdogs centred their spools when the setpoints stopped;
    # the master's queued setpoints then arrive in one SYNC period, which the
    # drives cannot tell from a second producer (they hold for that period).
    codes = {e["code"] for e in s["emcy"]}
    assert f"0x{p.EMCY_SETPOINT_TIMEOUT:04X}" in codes
    assert codes <= {f"0x{c:04X}" for c in (p.EMCY_SETPOINT_TIMEOUT, p.EMCY_SECOND_PRODUCER)}
    for d in r.segment.drives:
        assert d.fail_safe_at[0][1] == "setpoint timeout"
        assert (
            0.5 + WATCHDOG_S - sc.period_s <= d.fail_safe_at[0][0] <= 0.5 + WATCHDOG_S + sc.period_s
        )
        assert all(t >= 0.7 for t, why in d.fail_safe_at if why == "second setpoint producer")
    assert s["fault_counts"]["babble"] > 1000


def test_dropped_frames_are_survived(hil_scenario):
    r, s, mode, err = run(hil_scenario, BusFault(kind="drop", cob_id=0x181, probability=0.2,
                                                 burst=2))  # fmt: skip
    assert s["fault_counts"]["dropped"] > 100
    # Leg 1 drops in and out (78 cycles), a locked leg each time: 0.239 deg
    # (0.036 when the other legs pushed it for the first 20 ms of each,
    # peak 19.0 MPa against 16.9 now), the chambers >= 1.76 MPa.
    assert err < 0.3 and chamber_min_mpa(r) > 1.0


def test_corrupted_payloads_are_screened(hil_scenario):
    # Node 1's position frames only: with every frame of the node corrupted, a
    # garbled SDO response retries the re-configuration with back-off
    # (test_hostile_bus's corrupted-SDO case), so how long the drive stays out
    # would depend on which frames the seeded draws hit.
    r, s, mode, err = run(hil_scenario, BusFault(kind="corrupt", cob_id=0x181, probability=0.3))
    assert s["fault_counts"]["corrupted"] > 100
    assert s["implausible_at_controller"] > 10
    assert err < 1.0


@pytest.mark.parametrize("node", [0, 2])
def test_wrong_dlc_frames_are_counted_never_fatal(hil_scenario, node):
    r, s, mode, err = run(hil_scenario, BusFault(kind="wrong_dlc", node=node, probability=0.3))
    counted = s["malformed_at_drives"] if node == 0 else s["malformed_at_controller"]
    assert counted == s["fault_counts"]["wrong_dlc"] > 100
    # Two heartbeats of a drive lost in a row (9 % each) drop it for 75 ms as
    # a locked leg, as do three TPDOs lost in a row: 0.995 deg measured with
    # node 2 (0.709 when it was passive for its first 20 ms; peak pressure
    # 22.0 MPa then, 17.4 now, largest command step 1.13 then, 0.19 now).
    assert err < (0.75 if node == 0 else 1.1)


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
@example(
    fault=BusFault(kind="drop", node=2, start_s=0.3984375, end_s=1.0, probability=0.5625, burst=1),
    valve="float",
)
def test_the_master_says_locked_only_of_legs_the_drives_hold(hil_scenario, fault, valve):
    """Against what the emulated drives do (the plant's bypass and spool):
    a leg reported locked (-1) is held, never floating; a leg reported
    passive (0) has its bypass open; a floating leg is reported passive
    within a few cycles; a dropped leg whose bypass is shut is reported
    locked from the cycle it is dropped. The same drive then faults on a
    clean bus: a drive that faults while none of its frames get through
    cannot be told from one that is still centred (it is reported locked).

    Found by hypothesis (drop p 0.56 on node 2 from 0.40 to 1.0 s, float):
    the flickering leg, held centred while dropped but reported passive for
    its first 20 ms (the watchdog time), was compressed by the other three
    to its over-pressure trip (22.6 MPa at 0.944 s), whose float fail-safe
    opens the bypass the cycle the master still reports it locked; after
    the estimator left a locked leg's held position out of the rate, 21.6
    MPa (0.948 s) and a chamber at 0.01 MPa (0.506 s). Reported locked from
    the cycle it is dropped: test_a_flickering_leg_is_locked_not_compressed."""
    drive_fault = FaultConfig(leg=fault.node, time_s=1.2, valve=valve)
    sc = dataclasses.replace(hil_scenario, duration_s=1.35, fault=drive_fault)
    r = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    rows, leg = r.run.rows, fault.node - 1
    health, bypass, spool = rows.health, rows.bypass, rows.x[:, STATE.slice("y")]
    grace = 5  # EMCY, then the status word confirms it
    for k in range(4):
        # A drive's own trip (over-pressure) opens its bypass before the
        # master can hear of it: reported locked at most until then.
        opens = np.flatnonzero(np.diff(bypass[:, k] > 0.0, prepend=False))
        for b in np.flatnonzero((health[:, k] == -1.0) & (bypass[:, k] > 0.0)):
            assert b - opens[opens <= b].max() < grace
    opened = np.flatnonzero(bypass[cycle(sc, drive_fault.time_s) :, leg] > 0.0)
    assert (len(opened) > 0) == (valve == "float")
    if len(opened):
        assert np.all(health[cycle(sc, drive_fault.time_s) + opened[0] + grace :, leg] == 0.0)
    for k in range(4):
        assert np.all(bypass[health[:, k] == 0.0, k] > 0.0)  # passive: floating indeed
        dropped = (health[:, k] != 1.0) & (bypass[:, k] == 0.0)
        assert np.all(health[dropped, k] == -1.0)  # dropped and shut: locked at once
    settle = int(round((LOCKED_FADE_MAX_S + 0.02) / sc.period_s))  # the fade and the spool lag
    for k in range(4):
        held = np.convolve(health[:, k] == -1.0, np.ones(settle), "valid") == settle
        assert np.all(np.abs(spool[settle - 1 :, k][held]) < 0.05)
    if fault.kind in ("silent", "bus_off") and fault.end_s - fault.start_s > 0.1:
        lost = r.summary()["lost_at_s"][str(fault.node)]
        quiet = slice(cycle(sc, lost), cycle(sc, fault.end_s))
        assert np.all(health[quiet, leg] == -1.0)


FLICKER = BusFault(kind="drop", node=2, start_s=0.3984375, end_s=1.0, probability=0.5625, burst=1)


def over_pressure_trips(r):  # type: ignore[no-untyped-def]
    return [
        (d.leg, t) for d in r.segment.drives for t, c in d.emcy_sent if c == p.EMCY_OVER_PRESSURE
    ]


def test_a_flickering_leg_is_locked_not_compressed(hil_scenario):
    """The hypothesis example above, without the drive fault: node 2's frames
    dropped at p 0.56 from 0.40 to 1.0 s, so the leg flickers between lost
    and back (three cycles without its TPDOs drop it, one cycle with them
    takes it back). Dropped, it is commanded 0 and its spool is centred:
    reported locked from that cycle (before: passive for 20 ms, two thirds
    of its dropped cycles), the other legs no longer compress it. Measured
    (before -> after): leg 2's peak 21.61 -> 17.26 MPa (trip 22.5; 15.75
    on a clean bus), lowest chamber 0.01 -> 3.57 MPa, largest command step
    0.963 -> 0.198 (the rejoining leg's own)."""
    sc = dataclasses.replace(hil_scenario, duration_s=1.2)
    r = run_lockstep(sc, HilParams(faults=(FLICKER,)), show_progress=False)
    rows = r.run.rows
    health = rows.health[:, 1]
    assert np.sum(health == -1.0) > 100 and np.all(health != 0.0)  # it did flicker
    assert not over_pressure_trips(r) and not np.any(rows.bypass)
    assert rows.x[:, STATE.slice("pa", "pb")].max() < 20e6
    assert chamber_min_mpa(r) > 0.5
    assert np.abs(np.diff(rows.u, axis=0)).max() < 0.25


drops = st.builds(
    BusFault,
    kind=st.just("drop"),
    node=st.integers(1, 4),
    start_s=st.floats(0.2, 0.6),
    end_s=st.floats(0.7, 1.1),
    probability=st.floats(0.3, 0.9),
    burst=st.integers(1, 4),
)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fault=drops)
@example(fault=BusFault(kind="drop", node=2, start_s=0.28, end_s=1.0, probability=0.31))
def test_a_leg_dropped_for_lost_frames_is_reported_locked(hil_scenario, fault):
    """Any share of a drive's frames lost over any window: every cycle the
    master drops the leg it reports it locked (-1), as the plant has it (its
    bypass shut; its spool centred once the command's fade and the spool's
    lag are over), never passive; no drive trips on over-pressure, no leg
    floats, and no chamber of any leg falls below 0.5 MPa. Measured on 16
    seeded draws of these ranges (passive for 20 ms -> locked at once): 5 ->
    0 with a chamber of the other legs below 0.5 MPa (lowest 0.01 -> 3.14),
    2 -> 0 over-pressure trips, highest pressure 23.0 -> 19.4 MPa. The
    dropped leg's own piston chamber still reached vapour while its command
    stepped to 0 (the example: drop p 0.31 on node 2 from 0.28 to 1.0 s,
    0.01 MPa at 0.49 s, the leg centred while extending at 0.1 m/s); with
    the command faded over LOCKED_FADE_S (0.03 s) from its last good one,
    2.42 MPa; over 80 seeded draws, 1 -> 0 below 0.5 MPa (lowest 0.64).
    Not for every draw: the clean-clone CI's hypothesis run found leg 4's own
    chamber at 0.01 MPa (held readings froze its yaw estimate; fixed by
    predicting them, test_a_dropped_leg_4_keeps_its_own_chambers_above_vapour);
    the dropped leg's own chambers are held to a lower floor below, every
    other leg's here."""
    sc = dataclasses.replace(hil_scenario, duration_s=fault.end_s + 0.1)
    r = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    rows, leg = r.run.rows, fault.node - 1
    health, spool = rows.health, rows.x[:, STATE.slice("y")]
    assert not over_pressure_trips(r) and not np.any(rows.bypass)
    assert np.all(health != 0.0)  # dropped and shut: locked, never passive
    settle = int(round((LOCKED_FADE_MAX_S + 0.02) / sc.period_s))
    held = np.convolve(health[:, leg] == -1.0, np.ones(settle), "valid") == settle
    assert np.all(np.abs(spool[settle - 1 :, leg][held]) < 0.05)
    assert np.all(health[: cycle(sc, fault.start_s), :] == 1.0)
    assert others_chamber_min_mpa(r, leg) > 0.5


def others_chamber_min_mpa(r, leg: int) -> float:  # type: ignore[no-untyped-def]
    """The lowest chamber pressure of every leg but ``leg`` (index 0-3), MPa."""
    others = [i for i in range(4) if i != leg]
    return (
        float(r.run.rows.x[:, [S.pa + i for i in others] + [S.pb + i for i in others]].min()) / 1e6
    )


OWN_CHAMBER_FLOOR_MPA = 0.1
"""The dropped leg's own chambers stay above this (ten times the vapour
pressure, 0.01 MPa) for every node; measured over 320 seeded draws of drop
faults (node 1-4, p 0.2-0.9, bursts 1-5) with the held readings predicted,
lowest 0.133 MPa (node 3, as it rejoined after the window; 0.066 before)."""


def own_chamber_min_mpa(r, leg: int) -> float:  # type: ignore[no-untyped-def]
    """The lowest chamber pressure of leg ``leg`` (index 0-3), MPa."""
    return float(r.run.rows.x[:, [S.pa + leg, S.pb + leg]].min()) / 1e6


def test_a_dropped_leg_4_keeps_its_own_chambers_above_vapour(hil_scenario):
    """Found by hypothesis in the clean-clone CI (issue 22): node 4's frames
    dropped at p 0.375 in bursts of 3 from 0.5625 to 1.0 s. The master holds
    a drive's last readings for the two cycles it misses them before it drops
    it; the held position froze the yaw estimate (leg 4 is the only leg with
    a yaw lever), the yaw loop's torque swung leg 4's force target by +-20 kN
    within three cycles (command steps 0.52), and its piston chamber reached
    vapour (0.01 MPa at 0.654 s; legs 1-3 >= 5.09 MPa). With the held
    readings' lengths predicted from the estimate (HELD_PREDICT_CYCLES):
    2.86 MPa, largest command step 0.039, peak tracking error 0.289 -> 0.197
    deg."""
    fault = BusFault(kind="drop", node=4, start_s=0.5625, end_s=1.0, probability=0.375, burst=3)
    sc = dataclasses.replace(hil_scenario, duration_s=fault.end_s + 0.1)
    r = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    assert others_chamber_min_mpa(r, 3) > 0.5
    assert own_chamber_min_mpa(r, 3) > 2.0
    assert np.abs(np.diff(r.run.rows.u, axis=0)).max() < 0.1


def dropped_leg_figures(hil_scenario, fault):  # type: ignore[no-untyped-def]
    """A lockstep run with ``fault`` on one drive, to 0.1 s past its window:
    the dropped leg's own lowest chamber (MPa), the other legs' (MPa) and the
    peak tracking error (deg)."""
    sc = dataclasses.replace(hil_scenario, duration_s=fault.end_s + 0.1)
    r, _, _, err = run(sc, fault)
    leg = fault.node - 1
    return own_chamber_min_mpa(r, leg), others_chamber_min_mpa(r, leg), err


def test_a_leg_back_from_a_long_lock_keeps_its_own_chambers(hil_scenario):
    """Node 3's frames dropped at p 0.461 in bursts of 2 from 0.297 to 0.898
    s: at its last rejoin (0.900 s, after 22 locked cycles, the reference
    returning from 0.24 deg off) the force loops' gain came back over the
    0.2 s blend while the platform lagged the return; the sliding surface
    wound up, its release drove leg 3 to 108 mm/s and it decelerated on its
    own piston chamber: 0.133 MPa at 0.978 s. With the blend lasting by the
    lock's length (controller.structure.rejoin_s: 0.4 s here): 2.97 MPa,
    peak tracking error 0.369 -> 0.323 deg."""
    fault = BusFault(kind="drop", node=3, start_s=0.2974, end_s=0.8976, probability=0.4611, burst=2)
    own, others, err = dropped_leg_figures(hil_scenario, fault)
    assert own > 2.0
    assert others > 0.5
    assert err < 0.369


def test_a_fast_leg_4_locked_is_not_stopped_on_its_own_oil_column(hil_scenario):
    """Node 4's frames dropped at p 0.359 in bursts of 5 from 0.324 to 1.075
    s: locked at 0.510 s while extending at 52 mm/s (command 0.134), the
    30 ms fade stopped leg 4 (yaw's only lever, 4160 kg of reflected yaw
    inertia) on its own oil column, its piston chamber from 6.1 to 1.07 MPa.
    Faded over |u0| / LOCKED_FADE_RATE_PER_S (67 ms): 2.00 MPa, the other
    legs' 3.16 -> 3.05 MPa, peak tracking error 1.885 -> 1.088 deg."""
    fault = BusFault(kind="drop", node=4, start_s=0.3238, end_s=1.0748, probability=0.3589, burst=5)
    own, others, err = dropped_leg_figures(hil_scenario, fault)
    assert own > 1.5
    assert others > 0.5
    assert err < 1.885


@pytest.mark.parametrize("node", [1, 2, 3, 4])
@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fault=drops)
@example(
    fault=BusFault(kind="drop", node=3, start_s=0.2974, end_s=0.8976, probability=0.4611, burst=2)
)
def test_a_dropped_leg_keeps_its_own_chambers_above_a_floor(hil_scenario, node, fault):
    """Each node's frames dropped at any rate over any window: the dropped
    leg's own chambers stay above OWN_CHAMBER_FLOOR_MPA. The example is the
    lowest of the measured draws before the blend by the lock's length
    (node 3, 0.133 MPa at 0.978 s, as the leg rejoins after the window; 2.97
    MPa with it), here on every node."""
    fault = dataclasses.replace(fault, node=node)
    sc = dataclasses.replace(hil_scenario, duration_s=fault.end_s + 0.1)
    r = run_lockstep(sc, HilParams(faults=(fault,)), show_progress=False)
    assert own_chamber_min_mpa(r, fault.node - 1) > OWN_CHAMBER_FLOOR_MPA


def end_stop_margin_m(sc, rows):  # type: ignore[no-untyped-def]
    return sc.plant.cylinder.stroke_m / 2 - np.abs(rows.meas[:, MEASUREMENTS.slice("x")]).max()


@pytest.mark.parametrize(
    "fault",
    [
        BusFault(kind="silent", node=0, start_s=1.0),
        BusFault(kind="bus_off", node=0, start_s=1.0, end_s=1.5),
        BusFault(kind="babble", node=9, babble_id=0x001, start_s=1.0),
    ],
    ids=["silent-master", "master-bus-off-0.5s", "babble"],
)
def test_without_the_master_every_drive_holds_on_its_own_clock(hil_scenario, fault):
    """No SYNC comes either: the drives' setpoint watchdog runs on their
    clock, each centres its spool within its 0x2000 time, and the platform
    stays where it was (before: on its last setpoint into the end stop,
    11.3 deg with a silent master)."""
    sc = dataclasses.replace(hil_scenario, duration_s=2.5)
    r, s, mode, err = run(sc, fault)
    rows = r.run.rows
    for d in r.segment.drives:
        t_hold, why = d.fail_safe_at[0]
        assert why == "setpoint timeout"
        # The last setpoint came in the cycle before 1.0 s.
        assert 1.0 + WATCHDOG_S - sc.period_s <= t_hold <= 1.0 + WATCHDOG_S + sc.period_s
        # ... and the hold says so: its watchdog counted from that setpoint.
        since = d.fail_safe_since[0]
        assert 1.0 - sc.period_s <= since < 1.0
        assert WATCHDOG_S - 1e-9 <= t_hold - since <= WATCHDOG_S + sc.period_s + 1e-9
        k = cycle(sc, t_hold)
        quiet_end = cycle(sc, min(fault.end_s, sc.duration_s))
        assert np.all(rows.u[k:quiet_end, d.leg] == 0.0)  # spool centred, from that cycle
    assert beyond_workspace_deg(sc, rows) <= 0.5
    assert end_stop_margin_m(sc, rows) > 0.0
    # Hydraulically locked from the hold on while the master is away: the
    # platform barely moves (after a bus-off it tracks again, test_hostile_bus).
    k = cycle(sc, 1.0 + WATCHDOG_S + sc.period_s)
    quiet_end = cycle(sc, min(fault.end_s, sc.duration_s))
    q = STATE.slice("q")
    assert np.degrees(np.abs(rows.x[k:quiet_end, q] - rows.x[k, q])).max() < 0.5
    assert chamber_min_mpa(r) > 0.5
    if fault.end_s < sc.duration_s:
        assert mode[-1] == MODE_FOUR_LEGS and s["unrecovered_drives"] == []


def test_the_drives_hold_when_the_masters_heartbeat_stops_and_resume_with_it(hil_scenario):
    """Setpoints and SYNC keep coming, only the master's heartbeat is lost:
    each drive holds once its consumer time (0x1016.1, which the master
    configured) has passed without one, and takes setpoints again once the
    heartbeat is back."""
    sc = hil_scenario
    hb_id = p.HEARTBEAT_BASE + p.MASTER_NODE_ID
    r, s, mode, err = run(sc, BusFault(kind="silent", node=0, cob_id=hb_id, start_s=0.5,
                                       end_s=1.0))  # fmt: skip
    sent = [x.t_end for x in r.segment.arbiter.records if x.cob_id == hb_id and x.on_wire]
    last_before = max(t for t in sent if t < 0.5)
    first_after = min(t for t in sent if t >= 1.0)
    timeout_s = p.MASTER_HEARTBEAT_TIMEOUT_MS / 1000
    for d in r.segment.drives:
        assert d.node.sdo[0x1016][1].raw == p.consumer_heartbeat_entry(
            p.MASTER_NODE_ID, p.MASTER_HEARTBEAT_TIMEOUT_MS
        )
        (t_hold, why), *rest = d.fail_safe_at
        assert why == "master heartbeat lost" and not rest
        # Checked at every cycle of the drive's clock: within one cycle of the consumer time.
        assert last_before + timeout_s < t_hold <= last_before + timeout_s + 2 * sc.period_s
        assert (t_hold, p.EMCY_HEARTBEAT) in d.emcy_sent
        assert np.all(rows_u(r)[cycle(sc, t_hold) : cycle(sc, 1.0), d.leg] == 0.0)
        assert d.state == p.STATE_ACTIVE  # back with the heartbeat
    assert first_after < 1.0 + 2 * sc.period_s
    held = max(d.fail_safe_at[0][0] for d in r.segment.drives)
    assert np.all(mode[cycle(sc, held) + 2 : cycle(sc, 1.0)] == MODE_HOLD)
    assert chamber_min_mpa(r) > 0.5


def rows_u(r):  # type: ignore[no-untyped-def]
    return r.run.rows.u


def test_the_over_pressure_trip_follows_the_cylinders_pressures():
    from hil.drive import over_pressure_limit_pa
    from plant.hydraulics import CylinderParams

    assert over_pressure_limit_pa(CylinderParams()) == pytest.approx(22.5e6)
    high = CylinderParams(supply_pressure_pa=30e6, relief_pressure_pa=33e6)
    assert 30e6 < over_pressure_limit_pa(high) < 33e6


def test_a_30_mpa_machine_runs_over_can_as_it_runs_direct(hil_scenario, tmp_path):
    """Supply 30 MPa, relief 33 MPa (inside the documented ranges): the
    drives' over-pressure trip comes from the cylinder, so no drive faults
    (before: two drives faulted at 0.29 s on 22.5 MPa), and the error is the
    direct link's within the CAN link's quantisation."""
    from engine.closed_loop import run_closed_loop
    from engine.scenario import load_scenario

    toml = tmp_path / "p30.toml"
    toml.write_text(
        "duration_s = 1.0\n[disturbance]\ntorque_step_nm = [0.0, 0.0, 0.0]\n"
        "[plant.cylinder]\nsupply_pressure_pa = 30e6\nrelief_pressure_pa = 33e6\n"
        "[nominal.cylinder]\nsupply_pressure_pa = 30e6\nrelief_pressure_pa = 33e6\n"
    )
    sc = dataclasses.replace(load_scenario(toml)[0], period_s=0.002)
    r, s, mode, err = run(sc)
    assert not s["emcy"] and s["unrecovered_drives"] == []
    assert np.all(mode == MODE_FOUR_LEGS)
    chambers = r.run.rows.x[:, STATE.slice("pa", "pb")]
    assert chambers.max() > 22.5e6  # the old fixed trip would have faulted
    # RPDOs act at the next SYNC: the direct link with its computation delay.
    direct = run_closed_loop(dataclasses.replace(sc, computation_delay=True),
                             show_progress=False)  # fmt: skip
    q, q_d = direct.rows.x[:, STATE.slice("q")], direct.rows.ref[:, REFERENCE.slice("q")]
    e_direct = np.degrees(np.abs(q - q_d).max())
    assert err == pytest.approx(e_direct, rel=0.1)


def test_a_library_caller_runs_at_the_hil_rate(hil_scenario):
    """[hil] rate_hz is the cycle, whatever the scenario's period_s."""
    sc = dataclasses.replace(hil_scenario, period_s=0.001, duration_s=0.2)
    r = run_lockstep(sc, HilParams(rate_hz=250.0), show_progress=False)
    recs = r.segment.arbiter.records
    syncs = [x.t_start for x in recs if x.cob_id == p.SYNC_ID and x.t_start >= 0]
    assert np.allclose(np.diff(syncs), 1 / 250.0)
    assert len(r.run.rows.x) == pytest.approx(0.2 * 250, abs=1)
