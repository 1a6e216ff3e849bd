"""The assembled plant against conservation laws, closed forms and bounds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant.kinematics import jacobian, jacobian_rates, leg_lengths, rotation_matrix
from plant.model import (
    N_INPUTS,
    Plant,
    S,
    SimulationError,
    chamber_pressures,
)
from plant.numpy_reference import derivatives as numpy_derivatives
from plant.numpy_reference import reference_params
from plant.params import PlantConfig, SimulationParams
from plant.rigid_body import GRAVITY_M_PER_S2, gravity_torque
from plant.state import STATE, U


def plant_with(sim: SimulationParams | None = None, **cylinder) -> Plant:
    cfg = PlantConfig()
    cfg = dataclasses.replace(cfg, cylinder=dataclasses.replace(cfg.cylinder, **cylinder))
    if sim is not None:
        cfg = dataclasses.replace(cfg, simulation=sim)
    return Plant(cfg)


def held(u_valves, tau=(0.0, 0.0, 0.0), n=1, bypass=(0.0, 0.0, 0.0, 0.0), hold=(0, 0, 0, 0)):
    u = np.zeros((n, N_INPUTS))
    u[:, U.valve : U.valve + 4] = u_valves
    u[:, U.tau : U.tau + 3] = tau
    u[:, U.bypass : U.bypass + 4] = bypass
    u[:, U.hold : U.hold + 4] = hold
    return u


def random_input(rng):
    """Valve commands, torque, bypasses and load-holding valves (half of them closed)."""
    return np.concatenate(
        [rng.uniform(-1, 1, 4), rng.normal(0, 500, 3), rng.uniform(0, 1, 4), rng.integers(0, 2, 4)]
    )


def test_compiled_derivative_equals_numpy_reference(rng):
    plant = Plant()
    params = reference_params(plant.config)
    for _ in range(20):
        x = plant.equilibrium(np.radians(rng.uniform(-5, 5, 3)))
        x[S.w : S.w + 3] = rng.normal(0, 0.05, 3)
        x[STATE.slice("y", "yd")] = rng.normal(0, 0.3, 8)
        x[STATE.slice("pa", "pb")] += rng.normal(0, 1e6, 8)
        u = random_input(rng)
        np.testing.assert_allclose(
            plant.derivatives(0, x, u), numpy_derivatives(0, x, u, params), rtol=1e-10, atol=1e-9
        )


def test_compiled_derivative_equals_numpy_reference_with_vapour_voids(rng):
    # Chambers below the vapour pressure (voids of up to ~1 % of the chamber):
    # the twin's mass balance is written in terms of the oil volume.
    plant = plant_with(air_fraction=0.0)
    params = reference_params(plant.config)
    for _ in range(20):
        x = plant.equilibrium(np.radians(rng.uniform(-3, 3, 3)))
        x[S.w : S.w + 3] = rng.normal(0, 0.05, 3)
        x[STATE.slice("y", "yd")] = rng.normal(0, 0.3, 8)
        voids = rng.random(8) < 0.5
        x[STATE.slice("pa", "pb")][voids] = rng.uniform(-12e6, 0.0, voids.sum())
        u = random_input(rng)
        np.testing.assert_allclose(
            plant.derivatives(0, x, u), numpy_derivatives(0, x, u, params), rtol=1e-9, atol=1e-6
        )


def test_compiled_derivative_equals_numpy_reference_with_null_leakage(rng):
    # The twin writes the leaking valve as four land orifices of its own.
    plant = plant_with(null_leakage_l_per_min=0.5)
    params = reference_params(plant.config)
    for _ in range(20):
        x = plant.equilibrium(np.radians(rng.uniform(-5, 5, 3)))
        x[S.w : S.w + 3] = rng.normal(0, 0.05, 3)
        spools = STATE.slice("y", "yd")
        x[spools] = rng.normal(0, 0.3, 8) * rng.choice([1.0, 0.01], 8)  # near null and open
        x[STATE.slice("pa", "pb")] += rng.normal(0, 1e6, 8)
        u = random_input(rng)
        np.testing.assert_allclose(
            plant.derivatives(0, x, u), numpy_derivatives(0, x, u, params), rtol=1e-10, atol=1e-9
        )


def test_closed_load_holding_valves_and_a_centred_tight_valve_leave_only_the_cross_piston_leak():
    # At rest, a cylinder whose check valves are closed and whose (tight) valve
    # is centred bleeds only through the piston: dp_A/dt = -Q_leak beta / V_A,
    # dp_B/dt = +Q_leak beta / V_B, Q_leak = C_in (p_A - p_B).
    plant = Plant()
    cyl = plant.config.cylinder
    x = plant.equilibrium(np.radians([1.0, -2.0, 3.0]))
    x[S.y : S.y + 4] = 0.0
    xp = plant.outputs(x).piston_position
    dx = plant.derivatives(0, x, held(np.zeros(4), hold=(1, 1, 1, 1))[0])
    pa, pb = x[S.pa : S.pa + 4], x[S.pb : S.pb + 4]
    q_leak = cyl.leakage_m3_per_s_pa * (pa - pb)
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * xp
    vb = cyl.volume_b0_m3 - cyl.area_b_m2 * xp
    beta = cyl.bulk_modulus_pa
    np.testing.assert_allclose(dx[S.pa : S.pa + 4], -q_leak * beta / va, rtol=1e-9)
    np.testing.assert_allclose(dx[S.pb : S.pb + 4], q_leak * beta / vb, rtol=1e-9)


def _held_at_rest(pose_deg, spool, pa, pb, hold=1, **cylinder):
    """(dp_A/dt, dp_B/dt, V_A, V_B, cylinder) of the four legs at rest at
    ``pose_deg`` with spools ``spool``, chamber pressures ``pa``, ``pb`` and
    no cross-piston leak."""
    plant = plant_with(leakage_m3_per_s_pa=0.0, **cylinder)
    x = plant.equilibrium(np.radians(pose_deg))
    x[S.y : S.y + 4], x[S.pa : S.pa + 4], x[S.pb : S.pb + 4] = spool, pa, pb
    dx = plant.derivatives(0, x, held(spool, hold=(hold,) * 4)[0])
    cyl = plant.config.cylinder
    xp = plant.outputs(x).piston_position
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * xp
    vb = cyl.volume_b0_m3 - cyl.area_b_m2 * xp
    return dx[S.pa : S.pa + 4], dx[S.pb : S.pb + 4], va, vb, cyl


def test_a_held_chamber_below_the_line_fills_at_the_orifice_law_rate(rng):
    # Spool open towards A by y: the line from P sits at p_A + p_crack while
    # the check passes oil, so (turbulent, the catalogue's law) Q_A = Q_N y
    # sqrt((p_S - p_crack - p_A) / (dp_N / 2)) and dp_A/dt = beta Q_A / V_A;
    # its slope in p_A by central differences is -beta Q_N y / (2 V_A
    # sqrt(dp_N / 2) sqrt(p_S - p_crack - p_A)). Chamber B, towards tank, is
    # sealed: dp_B/dt = 0. The spool mirrored fills B the same way.
    cyl = plant_with().config.cylinder
    ps, pc, beta = cyl.supply_pressure_pa, cyl.check_cracking_pa, cyl.bulk_modulus_pa
    qn = cyl.rated_flow_l_per_min / 60e3
    half_n = cyl.rated_drop_pa / 2
    for _ in range(10):
        pose = rng.uniform(-3, 3, 3)
        y = rng.uniform(0.05, 1.0, 4)
        low = rng.uniform(0.5e6, ps - pc - 5e6, 4)
        other = rng.uniform(0.5e6, 20e6, 4)
        for side in ("A", "B"):
            sp, pa, pb = (y, low, other) if side == "A" else (-y, other, low)
            d_fill, d_sealed, va, vb, _ = _held_at_rest(pose, sp, pa, pb)
            if side == "B":
                d_fill, d_sealed, va = d_sealed, d_fill, vb
            drop = ps - pc - low
            fill = beta * qn * y * np.sqrt(drop / half_n) / va
            np.testing.assert_allclose(d_fill, fill, rtol=1e-3)
            np.testing.assert_array_equal(d_sealed, 0.0)
            h = 1e3
            up = _held_at_rest(pose, sp, pa + h * (side == "A"), pb + h * (side == "B"))
            dn = _held_at_rest(pose, sp, pa - h * (side == "A"), pb - h * (side == "B"))
            k = 0 if side == "A" else 1
            slope = (up[k] - dn[k]) / (2 * h)
            closed = -beta * qn * y / (2 * va * np.sqrt(half_n) * np.sqrt(drop))
            np.testing.assert_allclose(slope, closed, rtol=3e-3)


def test_a_held_chamber_within_the_cracking_pressure_of_the_line_gets_no_oil(rng):
    # p_S - p_crack < p_A < p_S: an open valve would still fill chamber A, but
    # the closed check valve needs the line p_crack above the chamber.
    cyl = plant_with().config.cylinder
    ps, pc = cyl.supply_pressure_pa, cyl.check_cracking_pa
    for _ in range(10):
        y = rng.uniform(0.05, 1.0, 4)
        pa = ps - pc * rng.uniform(0.02, 0.98, 4)
        pb = rng.uniform(0.5e6, 20e6, 4)
        pose = rng.uniform(-3, 3, 3)
        d_held = _held_at_rest(pose, y, pa, pb)[0]
        d_free = _held_at_rest(pose, y, pa, pb, hold=0)[0]
        np.testing.assert_array_equal(d_held, 0.0)
        assert np.all(d_free > 0.0)


def test_no_oil_leaves_a_held_chamber_whatever_the_spool_does(rng):
    # Any spool, any chamber pressures, leaking valve or not: the closed check
    # valves pass oil only into the chambers (the same states unheld lose oil).
    lost = 0
    for _ in range(20):
        leak = float(rng.choice([0.0, rng.uniform(0.0, 4.0)]))
        y = rng.uniform(-1, 1, 4) * rng.choice([1.0, 1e-3], 4)
        pa, pb = rng.uniform(1e4, 23e6, 4), rng.uniform(1e4, 23e6, 4)
        pose = rng.uniform(-3, 3, 3)
        d_a, d_b, *_ = _held_at_rest(pose, y, pa, pb, null_leakage_l_per_min=leak)
        assert np.all(d_a >= 0.0) and np.all(d_b >= 0.0)
        f_a, f_b, *_ = _held_at_rest(pose, y, pa, pb, hold=0, null_leakage_l_per_min=leak)
        lost += int(np.sum(f_a < 0) + np.sum(f_b < 0))
    assert lost > 0


def test_vented_lines_keep_every_held_chamber_shut_and_unheld_ones_as_they_were(rng):
    # [cylinder] check_lines_vented: the block puts the valve's lines at tank,
    # so a closed check (line at p_T, below any chamber) never opens: at rest
    # with no cross-piston leak every held chamber's pressure is constant,
    # whatever the spool and the valve's leak; the same states unheld, vented
    # or not, have the same derivative (venting acts only with the hold).
    filled = 0
    for _ in range(20):
        leak = float(rng.choice([0.0, rng.uniform(0.0, 4.0)]))
        y = rng.uniform(-1, 1, 4) * rng.choice([1.0, 1e-3, 0.0], 4)
        pa, pb = rng.uniform(1e4, 23e6, 4), rng.uniform(1e4, 23e6, 4)
        pose = rng.uniform(-3, 3, 3)
        kw = {"null_leakage_l_per_min": leak}
        d_a, d_b, *_ = _held_at_rest(pose, y, pa, pb, check_lines_vented=True, **kw)
        np.testing.assert_array_equal(d_a, 0.0)
        np.testing.assert_array_equal(d_b, 0.0)
        h_a, h_b, *_ = _held_at_rest(pose, y, pa, pb, **kw)  # not vented: the checks may open
        filled += int(np.sum(h_a > 0) + np.sum(h_b > 0))
        free = _held_at_rest(pose, y, pa, pb, hold=0, **kw)[:2]
        free_vented = _held_at_rest(pose, y, pa, pb, hold=0, check_lines_vented=True, **kw)[:2]
        np.testing.assert_array_equal(free, free_vented)
    assert filled > 0


def test_compiled_derivative_equals_numpy_reference_with_load_holding_valves(rng):
    # All check valves closed, chambers on both sides of the line's dead-head
    # pressure less the cracking pressure, leaking valves and cracking drawn,
    # the lines vented or not.
    params = None
    for _ in range(20):
        plant = plant_with(
            null_leakage_l_per_min=float(rng.choice([0.0, rng.uniform(0, 2)])),
            check_cracking_pa=rng.uniform(0.05e6, 1e6),
            check_lines_vented=bool(rng.integers(2)),
        )
        params = reference_params(plant.config)
        x = plant.equilibrium(np.radians(rng.uniform(-5, 5, 3)))
        x[S.w : S.w + 3] = rng.normal(0, 0.05, 3)
        x[STATE.slice("y", "yd")] = rng.normal(0, 0.3, 8) * rng.choice([1.0, 0.01, 0.0], 8)
        x[STATE.slice("pa", "pb")] = rng.uniform(1e5, 22e6, 8)
        u = random_input(rng)
        u[U.hold : U.hold + 4] = 1.0
        np.testing.assert_allclose(
            plant.derivatives(0, x, u), numpy_derivatives(0, x, u, params), rtol=1e-10, atol=1e-9
        )
    assert params is not None


def test_centred_leaking_valve_pulls_a_blocked_chamber_to_mid_pressure():
    # A centred leaking valve with the piston at rest and C_in = 0: chamber A's
    # only flow is the two leaking lands, so it relaxes towards (p_S + p_T) / 2
    # at the rate of the closed form Kc = Q_null / dp_N (turbulent leak):
    # dp_A/dt = -beta Kc (p_A - p_mid) / V_A for a small offset.
    plant = plant_with(null_leakage_l_per_min=0.3, leakage_m3_per_s_pa=0.0)
    cyl = plant.config.cylinder
    x = plant.equilibrium(np.zeros(3))
    x[S.y : S.y + 4] = 0.0
    mid = (cyl.supply_pressure_pa + cyl.tank_pressure_pa) / 2
    x[S.pa : S.pa + 4] = mid + 1e5
    dx = plant.derivatives(0, x, held(np.zeros(4))[0])
    xp = plant.outputs(x).piston_position
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * xp
    dp_n = cyl.supply_pressure_pa - cyl.tank_pressure_pa  # the leak's drop at this supply
    kc = 0.3e-3 / 60 / cyl.rated_drop_pa * np.sqrt(cyl.rated_drop_pa / dp_n)  # k / sqrt(dp/2)
    np.testing.assert_allclose(dx[S.pa : S.pa + 4], -cyl.bulk_modulus_pa * kc * 1e5 / va, rtol=0.02)


def test_oil_mass_conserved_through_a_vapour_event():
    # Valves closed, no leakage, low chamber pressures (2 MPa): a torque swing
    # opens vapour voids in the expanding chambers (pressure states down to
    # about -7 MPa, voids of ~0.6 % of a chamber) and then stops. The oil
    # mass rho V = V exp(s / beta) of every chamber stays what it was, the
    # pressures never leave [p_vap, relief), and with the torque gone the
    # platform settles back home at the starting pressures (with p clipped
    # at p_vap the lost oil came back as lower pressures).
    plant = plant_with(leakage_m3_per_s_pa=0.0)
    cyl = plant.config.cylinder
    x0 = plant.equilibrium()
    x0[S.pa : S.pa + 4] = 2e6
    x0[S.pb : S.pb + 4] = 2e6 * cyl.area_a_m2 / cyl.area_b_m2  # no net force
    t = np.arange(1000) * 1e-3
    u = held(0.0, n=1000)
    u[:, 4] = 1e4 * np.sin(2 * np.pi * 2 * t) * (t < 0.5)
    _, xs = plant.simulate(x0, u, 1e-3)
    home = leg_lengths(plant.config.geometry, np.zeros(3))
    pistons = leg_lengths(plant.config.geometry, xs[:, S.q : S.q + 3]) - home
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * pistons
    vb = cyl.volume_b0_m3 - cyl.area_b_m2 * pistons
    beta, pvap = cyl.bulk_modulus_pa, cyl.vapour_pressure_pa
    assert xs[:, S.pa :].min() < pvap - 5e6  # a real vapour event
    p = chamber_pressures(xs, pvap)
    assert p.min() == pvap and p.max() < cyl.relief_pressure_pa
    mass_a = va * np.exp(xs[:, S.pa : S.pa + 4] / beta)
    mass_b = vb * np.exp(xs[:, S.pb : S.pb + 4] / beta)
    np.testing.assert_allclose(mass_a / mass_a[0], 1.0, atol=1e-12)
    np.testing.assert_allclose(mass_b / mass_b[0], 1.0, atol=1e-12)
    np.testing.assert_allclose(p[-1], x0[S.pa :], rtol=1e-6)


def test_equilibrium_is_at_rest(rng):
    plant = Plant()
    for _ in range(5):
        x = plant.equilibrium(np.radians(rng.uniform(-3, 3, 3)))
        dx = plant.derivatives(0, x, plant.holding_command(x))
        assert np.abs(dx[:6]).max() < 1e-9
        assert np.abs(dx[S.pa :]).max() < 1e-3  # Pa/s


def test_fluid_mass_conserved_with_closed_valves():
    # Valves closed, no leakage: rho V = const with rho ~ exp(p / beta), while
    # an external torque swings the platform on its oil columns.
    plant = plant_with(leakage_m3_per_s_pa=0.0)
    cyl = plant.config.cylinder
    x0 = plant.equilibrium()
    t = np.arange(500) * 1e-3
    u = held(0.0, n=500)
    u[:, 4] = 8000 * np.sin(2 * np.pi * 3 * t)
    u[:, 5] = 6000 * np.sin(2 * np.pi * 2 * t)
    u[:, 6] = 5000 * np.sin(2 * np.pi * 5 * t)
    _, xs = plant.simulate(x0, u, 1e-3)
    pistons = leg_lengths(plant.config.geometry, xs[:, S.q : S.q + 3]) - leg_lengths(
        plant.config.geometry, np.zeros(3)
    )
    assert np.abs(pistons).max() > 1e-5  # the pistons really moved
    va = cyl.volume_a0_m3 + cyl.area_a_m2 * pistons
    vb = cyl.volume_b0_m3 - cyl.area_b_m2 * pistons
    beta = cyl.bulk_modulus_pa
    mass_a = va * np.exp(xs[:, S.pa : S.pa + 4] / beta)
    mass_b = vb * np.exp(xs[:, S.pb : S.pb + 4] / beta)
    np.testing.assert_allclose(mass_a / mass_a[0], 1.0, atol=1e-10)
    np.testing.assert_allclose(mass_b / mass_b[0], 1.0, atol=1e-10)
    assert np.ptp(xs[:, S.pa : S.pa + 4], axis=0).min() > 1e5  # pressures followed volumes


def test_spool_step_matches_second_order_closed_form():
    plant = plant_with(sim=SimulationParams(step_s=1e-5))
    cyl = plant.config.cylinder
    x0 = plant.equilibrium()
    x0[S.y : S.y + 4] = 0.0
    _, xs = plant.simulate(x0, held(0.5, n=3000), 1e-5)
    y = xs[:, S.y]
    zeta, wn = cyl.spool_damping, 2 * np.pi * cyl.spool_frequency_hz
    overshoot = np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))
    peak_time = np.pi / (wn * np.sqrt(1 - zeta**2))
    k = int(np.argmax(y))
    assert (y[k] - 0.5) / 0.5 == pytest.approx(overshoot, rel=1e-3)
    assert k * 1e-5 == pytest.approx(peak_time, abs=1e-5)


def hydraulic_energy(plant: Plant, xs: np.ndarray) -> np.ndarray:
    """Elastic energy of the oil, V (beta (exp(p/beta) - 1) - p) per chamber
    (exact for a constant bulk modulus, zero at p = 0)."""
    cyl = plant.config.cylinder
    x = leg_lengths(plant.config.geometry, xs[:, STATE.slice("q")]) - leg_lengths(
        plant.config.geometry, np.zeros(3)
    )
    beta = cyl.bulk_modulus_pa
    total = np.zeros(len(xs))
    for v, p in (
        (cyl.volume_a0_m3 + cyl.area_a_m2 * x, xs[:, S.pa : S.pa + 4]),
        (cyl.volume_b0_m3 - cyl.area_b_m2 * x, xs[:, S.pb : S.pb + 4]),
    ):
        total += np.sum(v * (beta * np.expm1(p / beta) - p), axis=1)
    return total


def mechanical_energy(plant: Plant, xs: np.ndarray) -> np.ndarray:
    pay = plant.config.payload
    r = rotation_matrix(xs[:, STATE.slice("q")])
    ib = r @ pay.inertia_matrix @ np.swapaxes(r, 1, 2)
    w = xs[:, S.w : S.w + 3]
    kinetic = 0.5 * np.einsum("ni,nij,nj->n", w, ib, w)
    height = np.einsum("nij,j->ni", r, np.asarray(pay.com_m))[:, 2]
    return kinetic + pay.mass_kg * GRAVITY_M_PER_S2 * height


def test_free_response_with_closed_valves_loses_energy_monotonically():
    plant = Plant()
    x0 = plant.equilibrium(np.radians([1.0, -0.5, 0.5]))
    x0[S.y : S.y + 4] = 0.0  # closed, not the leak-compensating opening
    x0[S.w : S.w + 3] = [0.05, -0.03, 0.04]  # a kick
    _, xs = plant.simulate(x0, held(0.0, n=2000), 1e-3)
    energy = mechanical_energy(plant, xs) + hydraulic_energy(plant, xs)
    steps = np.diff(energy)
    assert energy[0] - energy[-1] > 1.0  # J: it really dissipates
    assert steps.max() <= 1e-9 * np.abs(energy).max()


def test_free_response_without_dissipation_conserves_energy():
    # Integrator check: no friction, no leakage -> RK4 must neither add nor
    # (at this step) visibly remove energy.
    plant = plant_with(
        leakage_m3_per_s_pa=0.0, viscous_n_s_per_m=0.0, coulomb_n=0.0, stribeck_peak_n=0.0
    )
    x0 = plant.equilibrium()
    x0[S.y : S.y + 4] = 0.0
    x0[S.w : S.w + 3] = [0.05, -0.03, 0.04]
    _, xs = plant.simulate(x0, held(0.0, n=1000), 1e-3)
    energy = mechanical_energy(plant, xs) + hydraulic_energy(plant, xs)
    swing = 0.5 * 435.0 * 0.05**2  # order of the kinetic energy exchanged
    assert np.abs(energy - energy[0]).max() < 1e-6 * swing + 1e-9 * np.abs(energy[0])
    assert energy[-1] <= energy[0] + 1e-9 * np.abs(energy[0])


def test_static_sag_matches_hydraulic_compliance():
    # Start tilted with no leg force, valves blocked: the platform sags until
    # the compressed oil columns carry gravity. Linear statics:
    # (J^T K J E - dtau_g/dq) dq = tau_g(q0).
    plant = plant_with(
        leakage_m3_per_s_pa=0.0, coulomb_n=0.0, stribeck_peak_n=0.0, viscous_n_s_per_m=2e5
    )
    geom, pay, cyl = plant.config.geometry, plant.config.payload, plant.config.cylinder
    q0 = np.radians([2.0, 1.5, 0.0])
    x0 = plant.equilibrium(q0, leg_forces_n=np.zeros(4))
    x0[S.y : S.y + 4] = 0.0
    _, xs = plant.simulate(x0, held(0.0, n=1500), 1e-3)
    dq_sim = xs[-1, STATE.slice("q")] - q0
    assert np.abs(xs[-1, S.w : S.w + 3]).max() < 1e-6  # settled

    x_leg = leg_lengths(geom, q0) - leg_lengths(geom, np.zeros(3))
    k = np.diag([cyl.stiffness_n_per_m(float(v)) for v in x_leg])
    stiffness = jacobian(geom, q0).T @ k @ jacobian_rates(geom, q0)
    h = 1e-6
    dtau = np.column_stack(
        [
            (gravity_torque(pay, rotation_matrix(q0 + h * e))
             - gravity_torque(pay, rotation_matrix(q0 - h * e))) / (2 * h)
            for e in np.eye(3)
        ]
    )  # fmt: skip
    dq_closed = np.linalg.solve(stiffness - dtau, gravity_torque(pay, rotation_matrix(q0)))
    assert np.linalg.norm(dq_closed) > 1e-5  # a real, measurable sag
    np.testing.assert_allclose(dq_sim, dq_closed, rtol=0.02, atol=0.02 * np.abs(dq_closed).max())


def test_bang_bang_keeps_pressures_and_pistons_in_bounds(rng):
    plant = Plant()
    cyl = plant.config.cylinder
    n = 5000  # 5 s at 1 ms
    switch = np.repeat(rng.choice([-1.0, 1.0], size=(n // 50, 4)), 50, axis=0)
    _, xs = plant.simulate(plant.equilibrium(), held(switch, n=n), 1e-3)
    p = chamber_pressures(xs, cyl.vapour_pressure_pa)
    assert p.min() >= cyl.vapour_pressure_pa and p.max() <= cyl.relief_pressure_pa
    assert p.max() > 0.9 * cyl.supply_pressure_pa  # the test was violent
    pistons = leg_lengths(plant.config.geometry, xs[:, STATE.slice("q")]) - leg_lengths(
        plant.config.geometry, np.zeros(3)
    )
    assert np.abs(pistons).max() > 0.049  # reached the stops
    assert np.abs(pistons).max() < cyl.stroke_m / 2 + 1e-3  # and stayed at them
    assert np.abs(xs[:, S.y : S.y + 4]).max() <= 1.0


def test_same_inputs_and_seed_reproduce_bit_for_bit(rng):
    u = held(rng.uniform(-0.05, 0.05, size=(300, 4)), n=300)
    runs = []
    for _ in range(2):
        plant = Plant()
        _, xs = plant.simulate(plant.equilibrium(), u, 1e-3)
        sensor = plant.sensor_rng(7)
        readings = [plant.measure(x, sensor) for x in xs[::30]]
        runs.append((xs, np.array([r.p_a for r in readings])))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(runs[0][1], runs[1][1])
    other = Plant().sensor_rng(8)
    assert not np.array_equal(Plant().measure(runs[0][0][0], other).p_a, runs[0][1][0])


def test_sensors_quantise_offset_and_noise():
    cfg = PlantConfig()
    sens = dataclasses.replace(cfg.sensors, pressure_a_offset_pa=(1e5, 0.0, 0.0, -2e5))
    plant = Plant(dataclasses.replace(cfg, sensors=sens))
    x = plant.equilibrium(np.radians([0.7, 0.3, -0.2]))
    rng = plant.sensor_rng()
    reads = [plant.measure(x, rng) for _ in range(4000)]
    pos = np.array([r.piston_position for r in reads])
    true_pos = plant.outputs(x).piston_position
    assert np.allclose(pos / 1e-6, np.round(pos / 1e-6), atol=1e-6)
    assert np.abs(pos[0] - true_pos).max() <= 0.5e-6 + 1e-12
    pa = np.array([r.p_a for r in reads])
    np.testing.assert_allclose(pa.mean(0) - x[S.pa : S.pa + 4], [1e5, 0, 0, -2e5], atol=1e3)
    np.testing.assert_allclose(pa.std(0), 1e4, rtol=0.06)


def test_too_large_step_stops_with_a_named_state():
    plant = plant_with(sim=SimulationParams(step_s=1e-3), spool_frequency_hz=1000.0)
    with pytest.raises(SimulationError, match=r"t = [\d.]+ s: state spool(_rate)?_\d = ") as info:
        plant.simulate(plant.equilibrium(), held(0.5, n=200), 1e-3)
    assert "reduce [simulation] step_s" in str(info.value)


def test_nan_input_is_reported():
    plant = Plant()
    u1 = np.zeros(N_INPUTS)
    u1[0] = np.nan
    with pytest.raises(SimulationError, match="input valve_command_1 is not finite"):
        plant.advance(plant.equilibrium(), u1, 1e-3)
    u = np.zeros((5, N_INPUTS))
    u[3, 5] = np.inf
    with pytest.raises(SimulationError, match="input tau_ext_y is not finite at t = 0.003"):
        plant.simulate(plant.equilibrium(), u, 1e-3)


def test_linearised_modes_match_closed_form():
    from plant.linearize import closed_form_modes, linearize, platform_modes, without_dry_friction

    plant = without_dry_friction(Plant())
    x0 = plant.equilibrium()
    f_lin, _ = platform_modes(linearize(plant, x0, plant.holding_command(x0)))
    f_cf = closed_form_modes(plant).platform_frequency_hz
    assert len(f_lin) == 3
    np.testing.assert_allclose(np.sort(f_lin), f_cf, rtol=0.05)


def test_bypass_floats_the_cylinder():
    # With its bypass open a cylinder's chambers drain to tank: its force
    # falls to about p_T (A_A - A_B) and the leg no longer holds the platform.
    plant = Plant()
    cyl = plant.config.cylinder
    x0 = plant.equilibrium()
    _, xs = plant.simulate(x0, held(0.0, n=200, bypass=(1.0, 0.0, 0.0, 0.0)), 1e-3)
    f1 = xs[-1, S.pa] * cyl.area_a_m2 - xs[-1, S.pb] * cyl.area_b_m2
    assert abs(xs[-1, S.pa] - cyl.tank_pressure_pa) < 0.2e6
    assert abs(xs[-1, S.pb] - cyl.tank_pressure_pa) < 0.2e6
    assert abs(f1) < 1000.0
