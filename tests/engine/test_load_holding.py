"""A blocked drive with load-holding valves: no oil leaves its chambers
towards the (leaking, centred) valve, which feeds them only through the
check valves, so each chamber's oil balance holds with the cross-piston leak
and the check valves' inflow alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.closed_loop import run_closed_loop
from engine.scenario import FaultConfig, load_scenario
from plant.hydraulics import valve_flows
from plant.state import LEGS, S

FAULT_AT_S = 0.5
SETTLE = 20
"""Cycles after the fault before the balance starts: the centred spool's
transient (120 Hz) is over, so a trapezoid over a cycle integrates the flows."""


def _blocked_leg_1(load_holding):
    sc, _ = load_scenario(None)
    cyl = dataclasses.replace(sc.plant.cylinder, null_leakage_l_per_min=0.3)
    sc = dataclasses.replace(
        sc, duration_s=3.0, plant=dataclasses.replace(sc.plant, cylinder=cyl),
        fault=FaultConfig(1, FAULT_AT_S, "block", load_holding=load_holding),
    )  # fmt: skip
    return sc, run_closed_loop(sc, show_progress=False).rows


def _balance_m3(sc, rows):
    """Leg 1's chambers after the block, summed over the cycles: what the valve
    must have put into A and B (A_A dx + (V_A / beta) dp_A + Q_leak dt, and
    -A_B dx + (V_B / beta) dp_B - Q_leak dt), the check valves' inflow by the
    orifice law at the line pressure p + p_crack (0 when it would flow out),
    and A_A |dx|."""
    cyl = sc.plant.cylinder
    k = int(np.searchsorted(rows.t, FAULT_AT_S)) + SETTLE
    x, y = rows.legs[k:, LEGS.at.position], rows.x[k:, S.y]
    pa, pb = rows.x[k:, S.pa], rows.x[k:, S.pb]
    dt = np.diff(rows.t[k:])
    aa, ab, beta = cyl.area_a_m2, cyl.area_b_m2, cyl.bulk_modulus_pa
    va, vb = cyl.volume_a0_m3 + aa * x, cyl.volume_b0_m3 - ab * x
    mid = lambda a: (a[1:] + a[:-1]) / 2  # noqa: E731 (trapezoid over each cycle)
    leak = cyl.leakage_m3_per_s_pa * mid(pa - pb) * dt
    into_a = aa * np.diff(x) + mid(va) / beta * np.diff(pa) + leak
    into_b = -ab * np.diff(x) + mid(vb) / beta * np.diff(pb) - leak
    pc = cyl.check_cracking_pa
    law = np.array([
        valve_flows(yi, pai + pc, pbi + pc, cyl.supply_pressure_pa, cyl.tank_pressure_pa,
                    cyl.valve_coefficient, cyl.laminar_drop_pa, cyl.null_leak_opening)
        for yi, pai, pbi in zip(y, pa, pb, strict=True)
    ])  # fmt: skip
    check_a, check_b = np.maximum(law[:, 0], 0.0), np.maximum(-law[:, 1], 0.0)
    return (
        (float(into_a.sum()), float(into_b.sum())),
        (float((mid(check_a) * dt).sum()), float((mid(check_b) * dt).sum())),
        float(aa * abs(x[-1] - x[0])),
    )


@pytest.fixture(scope="module")
def runs():
    return {hold: _blocked_leg_1(hold) for hold in (False, True)}


def _assert_balance(sc, rows):
    (into_a, into_b), (check_a, check_b), moved = _balance_m3(sc, rows)
    assert moved > 0.0
    # Nothing but the check valves' inflow reached either chamber.
    assert abs(into_a - check_a) < 1e-3 * moved
    assert abs(into_b - check_b) < 1e-3 * moved
    return check_a, check_b, moved


def test_closed_load_holding_valves_let_the_leaking_valve_only_fill_the_chambers(runs):
    check_a, check_b, moved = _assert_balance(*runs[True])
    # The centred leaking valve's lines dead-head at (p_S + p_T) / 2: it fills
    # the chamber below that less the cracking pressure, and nothing leaves.
    assert check_a + check_b > 1e-3 * moved


def test_without_them_the_leaking_valve_moves_oil_both_ways(runs):
    sc, rows = runs[False]
    (into_a, into_b), (check_a, check_b), moved = _balance_m3(sc, rows)
    # The open lines' null leakage: far from what the check valves would pass.
    assert abs(into_a - check_a) + abs(into_b - check_b) > 0.1 * moved


def test_a_can_drive_built_with_them_closes_them_on_its_block(runs):
    # Over the lockstep CAN bus the drive's own fault reaction (hil.drive)
    # closes its load-holding valves: the same balance holds.
    from engine.hil_params import HilParams
    from hil.run import run_lockstep

    sc, _ = runs[True]
    short = dataclasses.replace(sc, duration_s=1.5)
    rows = run_lockstep(short, HilParams(), show_progress=False).run.rows
    _assert_balance(short, rows)
