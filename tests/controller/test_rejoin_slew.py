"""A locked leg and its rejoin within the bumpless bound, over the direct
link: leg j is locked (spool centred, reported as a rigid link) from 0.5 s
and back at 0.8 s; while it is down the link holds its last position
reading and gives the fresh one a cycle before its health returns (as the
CAN master does: a restarted drive's TPDOs come before it is taken back)
or with it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.base import MEAS, MODE_FOUR_LEGS, MODE_LOCKED, D
from engine.closed_loop import DirectLink, run_closed_loop
from engine.scenario import DisturbanceConfig, load_scenario
from plant.model import Plant
from plant.state import S

T_LOCK, T_BACK = 0.5, 0.8
PERIOD = 0.002


class LockedThenBack(DirectLink):
    """Leg ``leg`` locked over [T_LOCK, T_BACK); with ``stale`` its position
    held from T_LOCK until ``lead`` cycles before T_BACK."""

    def __init__(self, plant, scenario, n, leg: int, stale: bool, lead: int = 1) -> None:  # type: ignore[no-untyped-def]
        super().__init__(plant, scenario, n)
        self.leg, self.stale, self.lead, self.held = leg, stale, lead, None

    def read(self, x, k, t, meas_out, health_out):  # type: ignore[no-untyped-def]
        super().read(x, k, t, meas_out, health_out)
        j = self.leg
        if T_LOCK <= t < T_BACK:
            health_out[j] = -1.0
            if self.held is None:
                self.held = meas_out[MEAS.x + j]
            if self.stale and t < T_BACK - self.lead * PERIOD - 1e-9:
                meas_out[MEAS.x + j] = self.held

    def write(self, u_cmd, t, valve_out, bypass_out, hold_out):  # type: ignore[no-untyped-def]
        super().write(u_cmd, t, valve_out, bypass_out, hold_out)
        if T_LOCK <= t < T_BACK:
            valve_out[self.leg] = 0.0  # the drive's fail-safe: spool centred


def bumpless_step_bound(sc) -> float:  # type: ignore[no-untyped-def]
    """The plant's per-cycle spool step that moves a blocked piston-side
    chamber at mid-stroke by 0.25 MPa: beta K_v sqrt(p_S/2) du T / V_A0
    (tests/hil/test_hostile_bus.py's bound for leaving the safe hold)."""
    cyl = sc.plant.cylinder
    per_unit = cyl.bulk_modulus_pa * cyl.valve_coefficient * np.sqrt(cyl.supply_pressure_pa / 2)
    return 0.25e6 * cyl.volume_a0_m3 / (per_unit * sc.period_s)


@pytest.fixture(scope="module")
def scenario():
    sc = load_scenario(None)[0]
    return dataclasses.replace(sc, period_s=PERIOD, duration_s=1.4, disturbance=DisturbanceConfig())


def run(sc, leg: int, stale: bool, lead: int = 1):  # type: ignore[no-untyped-def]
    link = LockedThenBack(Plant(sc.plant), sc, sc.n_cycles, leg, stale, lead)
    return run_closed_loop(sc, link=link, show_progress=False).rows


def steps(sc, leg: int, stale: bool, lead: int = 1):  # type: ignore[no-untyped-def]
    """The run and its controller commands' per-cycle changes (diag: what it
    sent; row k is u_{k+1} - u_k), the locked leg's left out while locked."""
    rows = run(sc, leg, stale, lead)
    u, mode = rows.diag[:, D.u : D.u + 4], rows.diag[:, D.mode]
    du = np.abs(np.diff(u, axis=0))
    du[:, leg] = np.where(mode[1:] == MODE_LOCKED, 0.0, du[:, leg])
    return rows, du


K_LOCK, K_BACK = int(round(T_LOCK / PERIOD)), int(round(T_BACK / PERIOD))


@pytest.mark.parametrize("leg", [0, 1, 2, 3])
def test_a_rejoin_from_fresh_readings_stays_within_the_bound(scenario, leg):
    """Readings fresh throughout: from two cycles before the leg is back to
    the end, no command changes by more than the bound a cycle (measured
    0.016 / 0.023 / 0.029 / 0.032 against 0.037), no chamber nears vapour
    pressure, and the platform tracks again."""
    rows, du = steps(scenario, leg, stale=False)
    mode = rows.diag[:, D.mode]
    assert np.all(mode[K_LOCK:K_BACK] == MODE_LOCKED) and np.all(mode[K_BACK:] == MODE_FOUR_LEGS)
    assert du[K_BACK - 3 :].max() <= bumpless_step_bound(scenario)
    assert rows.x[:, S.pa : S.pb + 4].min() > 0.5e6
    tail = int(0.2 / PERIOD)
    assert np.abs(np.degrees(rows.diag[-tail:, D.e : D.e + 3])).max() < 0.02


@pytest.mark.parametrize("lead", [1, 0])
@pytest.mark.parametrize("leg", [0, 1, 2, 3])
def test_a_rejoin_after_the_stale_reading_the_master_held_stays_within_the_bound(
    scenario, leg, lead
):
    """As over CAN: the position the master held while the drive was down
    is replaced by its fresh one a cycle before the rejoin (lead 1; 0.17 mm
    in examples/hil_hostile_bus.toml) or as it comes back (lead 0). The
    estimator leaves that step out of the rate (controller.estimator); the
    pose takes it. Measured, legs 1 / 2 / 3 / 4: lead 1 0.027 / 0.022 /
    0.029 / 0.025, lead 0 0.015 / 0.022 / 0.029 / 0.022 against 0.037;
    the step differenced into the rate gave lead 1 0.116 / 0.021 / 0.096 /
    0.065 (the rate spike lifted the free legs' force targets by 9 kN for
    a cycle), lead 0 0.041 / 0.020 / 0.047 / 0.118."""
    rows, du = steps(scenario, leg, stale=True, lead=lead)
    assert du[K_BACK - 3 :].max() <= bumpless_step_bound(scenario)


@pytest.mark.parametrize("leg", [0, 1, 2, 3])
def test_entering_the_locked_leg_structure_stays_within_the_bound(scenario, leg):
    """The force targets blend in from the held forces (LOCK_ENTRY_S):
    legs 1 / 2 / 3 / 4 locked, the free legs' largest command step in the
    first 0.1 s 0.013 / 0.030 / 0.009 / 0.008 against 0.037 (without the
    blend 0.104 / 0.268 / 0.025, force targets jumping to 15.9 / 20.5 /
    6.2 kN). Leg 4 locked gave 0.053 before the preload shift that loads a
    locked leg was slew-limited (controller.allocation.LOCKED_SHIFT_SLEW_N_PER_S):
    the null vector reaches leg 4 by 0.03 near zero yaw, and the shift jumped
    from 15 kN to none as the leg's share crossed 1 kN."""
    worst = steps(scenario, leg, stale=False)[1][K_LOCK - 1 : K_LOCK + 50].max()
    assert worst <= bumpless_step_bound(scenario)
