"""Cylinder and valve kernels against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.hydraulics import (
    CylinderParams,
    effective_bulk_modulus,
    end_stop_force,
    friction_force,
    hydraulic_frequency_hz,
    signed_sqrt,
    valve_flows,
)

CYL = CylinderParams()


def test_areas_and_volumes():
    assert CYL.area_a_m2 == pytest.approx(math.pi * 0.063**2 / 4)
    assert CYL.area_b_m2 == pytest.approx(math.pi * (0.063**2 - 0.036**2) / 4)
    assert CYL.volume_a0_m3 == pytest.approx(0.25e-3 + CYL.area_a_m2 * 0.05)


def test_rated_flow_at_rated_drop():
    # Fully open, no load, 7 MPa total drop split evenly: rated 40 L/min.
    ps, pt = 7.5e6, 0.5e6
    pa = pb = 4.0e6
    qa, qb = valve_flows(1.0, pa, pb, ps, pt, CYL.valve_coefficient, 1.0)
    assert qa == pytest.approx(40e-3 / 60, rel=1e-6)
    assert qb == pytest.approx(40e-3 / 60, rel=1e-6)


def test_signed_sqrt_laminar_and_turbulent_limits():
    p_cr = 2e5
    assert signed_sqrt(1e8, p_cr) == pytest.approx(1e4, rel=1e-5)
    assert signed_sqrt(-1e8, p_cr) == pytest.approx(-1e4, rel=1e-5)
    # Linear (laminar) near zero with slope 1/sqrt(p_cr); continuous through 0.
    assert signed_sqrt(1.0, p_cr) == pytest.approx(1.0 / math.sqrt(p_cr), rel=1e-9)
    assert signed_sqrt(0.0, p_cr) == 0.0


def test_valve_is_continuous_through_centre():
    kv, ps, pt = CYL.valve_coefficient, 21e6, 0.3e6
    lo = valve_flows(-1e-9, 9e6, 12e6, ps, pt, kv, 2e5)
    hi = valve_flows(1e-9, 9e6, 12e6, ps, pt, kv, 2e5)
    assert abs(lo[0] - hi[0]) < 1e-11 and abs(lo[1] - hi[1]) < 1e-11
    assert valve_flows(0.0, 9e6, 12e6, ps, pt, kv, 2e5) == (0.0, 0.0)


def test_friction_shape():
    args = (3000.0, 300.0, 500.0, 5e-3, 1e-4)
    # Odd in velocity, breakaway Coulomb + Stribeck near zero, Coulomb + viscous far out.
    assert friction_force(-0.01, *args) == pytest.approx(-friction_force(0.01, *args))
    assert friction_force(1e-3, *args) == pytest.approx(300 + 500 * math.exp(-0.04) + 3, rel=1e-3)
    assert friction_force(0.1, *args) == pytest.approx(300 + 300, rel=1e-6)
    v = np.linspace(-0.2, 0.2, 1001)
    assert np.all(np.array([friction_force(x, *args) for x in v]) * v >= 0)  # dissipative


def test_end_stop_only_pushes_back():
    assert end_stop_force(0.049, 1.0, 0.05, 1e9, 1e6) == 0.0
    assert end_stop_force(0.051, 0.0, 0.05, 1e9, 1e6) == pytest.approx(-1e6)
    assert end_stop_force(-0.051, 0.0, 0.05, 1e9, 1e6) == pytest.approx(1e6)
    # Leaving the stop fast: the damper must not pull the piston into the stop.
    assert end_stop_force(0.0501, -10.0, 0.05, 1e9, 1e6) == 0.0


def test_bulk_modulus_with_air():
    assert effective_bulk_modulus(10e6, 1.2e9, 0.0) == 1.2e9
    low = effective_bulk_modulus(0.5e6, 1.2e9, 0.01)
    high = effective_bulk_modulus(20e6, 1.2e9, 0.01)
    assert low < 0.5 * 1.2e9 < high < 1.2e9
    # Pure air limit: beta -> n p for a large fraction at low pressure.
    assert effective_bulk_modulus(1e5, 1.2e9, 0.4) == pytest.approx(
        1.2e9 * 1.4 * 1e5 * (1 + 0.4 * 1.01325**0.714) / (1.4e5 + 0.4 * 1.01325**0.714 * 1.2e9),
        rel=1e-3,
    )


def test_holding_pressures_give_force_and_balance_lands():
    for f in (-20e3, 0.0, 15e3):
        pa, pb = CYL.holding_pressures_pa(f)
        assert pa * CYL.area_a_m2 - pb * CYL.area_b_m2 == pytest.approx(f, abs=1e-6)
        assert pa + pb == pytest.approx(CYL.supply_pressure_pa + CYL.tank_pressure_pa)


def test_holding_spool_replaces_leak():
    pa, pb = CYL.holding_pressures_pa(0.0)
    y = CYL.holding_spool(pa, pb)
    qa, qb = valve_flows(y, pa, pb, 21e6, 0.3e6, CYL.valve_coefficient, CYL.laminar_drop_pa)
    leak = CYL.leakage_m3_per_s_pa * (pa - pb)
    assert qa == pytest.approx(leak, rel=1e-9) and qb == pytest.approx(leak, rel=1e-9)


def test_force_limits():
    fmin, fmax = CYL.force_limits_n()
    assert fmax == pytest.approx(21e6 * CYL.area_a_m2 - 0.3e6 * CYL.area_b_m2)
    assert fmin == pytest.approx(0.3e6 * CYL.area_a_m2 - 21e6 * CYL.area_b_m2)


def test_hydraulic_frequency_closed_form():
    k = 1.2e9 * (CYL.area_a_m2**2 / CYL.volume_a0_m3 + CYL.area_b_m2**2 / CYL.volume_b0_m3)
    assert hydraulic_frequency_hz(CYL, 1000.0) == pytest.approx(math.sqrt(k / 1000) / 2 / math.pi)
