"""A blocked drive with load-holding valves: its cylinder is cut off from the
valve, so its chambers' oil balance holds with the cross-piston leak alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.closed_loop import run_closed_loop
from engine.scenario import FaultConfig, load_scenario
from plant.state import LEGS, S

FAULT_AT_S = 0.5


def _blocked_leg_1(load_holding):
    sc, _ = load_scenario(None)
    cyl = dataclasses.replace(sc.plant.cylinder, null_leakage_l_per_min=0.3)
    sc = dataclasses.replace(
        sc, duration_s=3.0, plant=dataclasses.replace(sc.plant, cylinder=cyl),
        fault=FaultConfig(1, FAULT_AT_S, "block", load_holding=load_holding),
    )  # fmt: skip
    return sc, run_closed_loop(sc, show_progress=False).rows


def _unexplained_m3(sc, rows):
    """Leg 1's chamber A after the block: A_A dx + (V_A / beta) dp_A + Q_leak dt
    summed over the cycles (what the valve must have put in), and A_A |dx|."""
    cyl = sc.plant.cylinder
    k = int(np.searchsorted(rows.t, FAULT_AT_S)) + 1
    x, pa, pb = rows.legs[k:, LEGS.at.position], rows.x[k:, S.pa], rows.x[k:, S.pb]
    dt = np.diff(rows.t[k:])
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * x
    mid = lambda a: (a[1:] + a[:-1]) / 2  # noqa: E731 (trapezoid over each cycle)
    leak = cyl.leakage_m3_per_s_pa * mid(pa - pb) * dt
    balance = cyl.area_a_m2 * np.diff(x) + mid(va) / cyl.bulk_modulus_pa * np.diff(pa) + leak
    return float(balance.sum()), float(cyl.area_a_m2 * abs(x[-1] - x[0])), (pa, pb, va, x)


@pytest.fixture(scope="module")
def runs():
    return {hold: _blocked_leg_1(hold) for hold in (False, True)}


def test_closed_load_holding_valves_leave_the_leak_alone_to_creep_the_cylinder(runs):
    sc, rows = runs[True]
    unexplained, moved, (pa, pb, va, x) = _unexplained_m3(sc, rows)
    assert moved > 0.0
    assert abs(unexplained) < 1e-3 * moved  # nothing else reached chamber A
    # The creep rate of an isolated cylinder at a steady force, from its two
    # chambers' balances: v = -Q_leak (A_A/V_A + A_B/V_B) / (A_A^2/V_A + A_B^2/V_B).
    cyl = sc.plant.cylinder
    aa, ab = cyl.area_a_m2, cyl.area_b_m2
    vb = cyl.volume_b0_m3 - ab * x
    v = -cyl.leakage_m3_per_s_pa * (pa - pb) * (aa / va + ab / vb) / (aa**2 / va + ab**2 / vb)
    duration = rows.t[-1] - rows.t[int(np.searchsorted(rows.t, FAULT_AT_S)) + 1]
    assert x[-1] - x[0] == pytest.approx(v.mean() * duration, rel=0.25)


def test_without_them_the_leaking_valve_moves_the_blocked_cylinder(runs):
    sc, rows = runs[False]
    unexplained, moved, _ = _unexplained_m3(sc, rows)
    assert abs(unexplained) > 0.1 * moved  # the centred valve's null leakage
    assert moved > _unexplained_m3(*runs[True])[1]


def test_a_can_drive_built_with_them_closes_them_on_its_block(runs):
    # Over the lockstep CAN bus the drive's own fault reaction (hil.drive)
    # closes its load-holding valves: the same balance holds.
    from engine.hil_params import HilParams
    from hil.run import run_lockstep

    sc, _ = runs[True]
    short = dataclasses.replace(sc, duration_s=1.5)
    rows = run_lockstep(short, HilParams(), show_progress=False).run.rows
    unexplained, moved, _ = _unexplained_m3(short, rows)
    assert moved > 0.0 and abs(unexplained) < 1e-3 * moved
