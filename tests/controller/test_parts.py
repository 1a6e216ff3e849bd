"""The controller's parts on their own, each against evidence that does not
come from its own code: the estimator's derivative filter against its
frequency response, the force loop's feed-forward against the plant's valve
flows, the saturated allocation against a brute-force minimax."""

from __future__ import annotations

import numpy as np
import pytest

from controller.allocation import ALLOC_SATURATED, allocate
from controller.estimator import E_SIZE, E, derivative_filter_coefficient, estimate_into
from controller.force_loop import force_command
from controller.nominal import NominalModel
from plant.hydraulics import valve_flows
from plant.kinematics import jacobian_rates, leg_lengths, make_scratch
from plant.params import PlantConfig
from plant.sensors import MEASUREMENTS

CFG = PlantConfig()


def estimated_rate_amplitude(f_hz: float, cutoff_hz: float, period_s: float) -> float:
    """Steady-state amplitude of the estimated roll rate for a 1 mrad roll sine."""
    g = CFG.geometry
    home = leg_lengths(g, np.zeros(3))
    a = derivative_filter_coefficient(cutoff_hz, period_s)
    est, ln, qn, scratch = np.zeros(E_SIZE), np.zeros(4), np.zeros(3), make_scratch()
    n = int(round(20 / (f_hz * period_s)))  # 20 periods, the last 10 measured
    rates = np.empty(n)
    for k in range(n):
        q = np.array([1e-3 * np.sin(2 * np.pi * f_hz * k * period_s), 0.0, 0.0])
        x = leg_lengths(g, q) - home
        estimate_into(g.base_points, g.platform_points, home, x, np.ones(4), np.zeros(4),
                      period_s, a, est, ln, qn, scratch)  # fmt: skip
        rates[k] = est[E.qdot]
    return float(np.abs(rates[n // 2 :]).max())


@pytest.mark.parametrize("cutoff_hz", [20.0, 60.0])
def test_derivative_filter_has_its_cut_off_where_it_says(cutoff_hz):
    """A first-order low-pass: -3 dB (1/sqrt 2) at the cut-off, flat well below it."""
    period = 2e-4  # fine sampling: the discrete filter is close to the continuous one
    true = 2 * np.pi * 1e-3
    at_cutoff = estimated_rate_amplitude(cutoff_hz, cutoff_hz, period) / (true * cutoff_hz)
    below = estimated_rate_amplitude(cutoff_hz / 20, cutoff_hz, period) / (true * cutoff_hz / 20)
    assert at_cutoff == pytest.approx(1 / np.sqrt(2), abs=0.02)
    assert below == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("velocity", [0.05, -0.05])
def test_feed_forward_meters_the_flow_the_moving_piston_needs(velocity):
    """With no force error the command's valve flow (the plant's orifice law)
    equals A v of the chamber the motion fills: A_A extending, A_B retracting."""
    model = NominalModel.from_config(CFG).constants
    c = CFG.cylinder
    pa, pb = 8e6, 12e6
    f = pa * c.area_a_m2 - pb * c.area_b_m2
    u = force_command(f, pa, pb, velocity, 0.0, 1.0, model)
    q_a, q_b = valve_flows(u, pa, pb, c.supply_pressure_pa, c.tank_pressure_pa,
                           c.valve_coefficient, c.laminar_drop_pa, 0.0)  # fmt: skip
    if velocity > 0:
        assert q_a == pytest.approx(c.area_a_m2 * velocity, rel=0.01)
    else:
        assert -q_b == pytest.approx(c.area_b_m2 * -velocity, rel=0.01)


def test_saturated_allocation_takes_the_minimax_preload():
    """When no preload keeps every leg in range, lambda minimises the largest
    bound violation: checked against a brute-force search over lambda."""
    je = jacobian_rates(CFG.geometry, np.array([0.01, -0.02, 0.03]))
    fmin, fmax = np.full(4, -20e3), np.full(4, 20e3)
    tau = np.array([9e3, -4e3, 6e3])  # too much for these narrow limits
    f, n, status, lam = allocate(je, tau, fmin, fmax, preload_n=5e3)
    assert status == ALLOC_SATURATED
    f0 = np.linalg.pinv(je.T) @ tau

    def worst(lmb: float) -> float:
        g = f0 + lmb * n
        return float(np.max(np.maximum(g - fmax, fmin - g)))

    grid = np.linspace(-2e5, 2e5, 400_001)
    best = grid[np.argmin([worst(x) for x in grid[::100]]) * 100]
    fine = grid[max(0, np.searchsorted(grid, best) - 200) : np.searchsorted(grid, best) + 200]
    best = fine[np.argmin([worst(x) for x in fine])]
    assert worst(lam) <= worst(best) + 1e-6  # as good as the finest grid point, or better
    assert worst(lam) <= min(worst(lam - 1.0), worst(lam + 1.0))  # and a minimum
    assert np.all((fmin - 1e-9 <= f) & (f <= fmax + 1e-9))  # then clipped into range


@pytest.mark.parametrize("leg", [0, 1, 2, 3])
def test_a_locked_leg_constrains_the_reference_it_leaves(leg):
    """The projected reference keeps the locked leg at its measured length (a
    finite-difference check of the tangent: grad l_j . qdot_p = 0) and changes
    nothing while no leg is locked."""
    from controller.base import MODE_FOUR_LEGS, MODE_LOCKED
    from controller.nominal import M
    from controller.structure import constrained_reference

    model = NominalModel.from_config(PlantConfig())
    rng = np.random.default_rng(leg)
    ref = np.concatenate([np.radians(rng.uniform(-2, 2, 3)), rng.normal(0, 0.1, 6)])
    health = np.ones(4)
    health[leg] = -1.0
    locked_at = np.radians([0.5, -0.3, 1.0])
    x = leg_lengths(PlantConfig().geometry, locked_at) - model.constants[M.lhome : M.lhome + 4]
    meas = np.concatenate([x, np.zeros(8)])
    out = constrained_reference(ref, health, meas, model.constants, model.base, model.plat,
                                MODE_LOCKED)  # fmt: skip
    length = leg_lengths(PlantConfig().geometry, out[:3])[leg]
    assert length == pytest.approx(leg_lengths(PlantConfig().geometry, locked_at)[leg], abs=1e-10)
    h = 1e-7
    rate = (leg_lengths(PlantConfig().geometry, out[:3] + h * out[3:6])[leg] - length) / h
    assert abs(rate) < 1e-6 * np.linalg.norm(out[3:6]) + 1e-9
    same = constrained_reference(ref, np.ones(4), meas, model.constants, model.base, model.plat,
                                 MODE_FOUR_LEGS)  # fmt: skip
    np.testing.assert_array_equal(same, ref)


@pytest.mark.parametrize("leg", [0, 3])
def test_reference_returns_from_the_constraint_smoothly_once_the_leg_is_back(leg):
    """After a locked phase the reference starts where the constrained one
    ended, reaches the scenario's after the return time, and its rate and
    acceleration are the central differences of its pose and rate."""
    from controller.base import MODE_FOUR_LEGS, MODE_LOCKED
    from controller.nominal import M
    from controller.structure import (
        RETURN_MAX_S,
        RETURN_MIN_S,
        RETURN_RATE_RAD_S,
        constrained_reference,
        structure_reference,
    )

    model = NominalModel.from_config(PlantConfig())
    dt = 1e-3

    def scenario_ref(t):  # a moving reference: pose, rate, acceleration
        w = np.array([2.0, 3.0, 1.5])
        a = np.radians([1.5, -1.0, 2.0])
        return np.concatenate([a * np.sin(w * t), a * w * np.cos(w * t), -a * w**2 * np.sin(w * t)])

    health = np.ones(4)
    health[leg] = -1.0
    x = leg_lengths(PlantConfig().geometry, np.radians([0.5, -0.3, 1.0]))
    meas = np.concatenate([x - model.constants[M.lhome : M.lhome + 4], np.zeros(8)])
    state = np.zeros(5)
    args = (meas, model.constants, model.base, model.plat)
    locked = structure_reference(scenario_ref(0.0), health, *args, MODE_LOCKED, state, 0, dt)
    expected = constrained_reference(scenario_ref(0.0), health, *args, MODE_LOCKED)
    np.testing.assert_array_equal(locked, expected)
    offset = np.max(np.abs(locked[:3] - scenario_ref(0.0)[:3]))
    n = int(np.ceil(min(RETURN_MAX_S, max(RETURN_MIN_S, offset / RETURN_RATE_RAD_S)) / dt))
    t_return = n * dt
    out = np.array([structure_reference(scenario_ref(k * dt), np.ones(4), *args, MODE_FOUR_LEGS,
                                        state, 0, dt) for k in range(1, n + 3)])  # fmt: skip
    np.testing.assert_allclose(out[0, :3], locked[:3], atol=5 * offset * dt / t_return + 1e-4)
    np.testing.assert_allclose(out[n - 1 :], [scenario_ref(k * dt) for k in range(n, n + 3)],
                               atol=1e-12)  # fmt: skip
    pose_rate = (out[2:, :3] - out[:-2, :3]) / (2 * dt)
    np.testing.assert_allclose(pose_rate, out[1:-1, 3:6], atol=1e-3 * offset / t_return + 1e-6)
    # (within the return: its end is a jump of the jerk, where a difference quotient errs by O(dt))
    accel = (out[2:n, 3:6] - out[: n - 2, 3:6]) / (2 * dt)
    np.testing.assert_allclose(accel, out[1 : n - 1, 6:9], atol=2e-2 * offset / t_return**2 + 1e-4)


@pytest.mark.parametrize("controller", ["vsc", "pd"])
@pytest.mark.parametrize("share", [0.0, 0.4, 1.0])
def test_feed_forward_velocity_blends_reference_and_estimate(controller, share):
    """At rest at home (estimated qdot = 0) with a moving reference, each
    leg's command is the force loop's for v = share * (J E qdot_d)_i: J E
    from the kinematics, f_d from the controller's own diagnostics."""
    import dataclasses

    from controller.base import N_DIAG, D
    from controller.baselines import PdGains, TaskPdController
    from controller.vsc import ForceLoopGains, VariableStructureController, VscGains

    model = NominalModel.from_config(CFG)
    loop = ForceLoopGains(feedforward_reference=share)
    if controller == "vsc":
        ctl = VariableStructureController(model, VscGains(force_loop=loop), 1e-3)
    else:
        ctl = TaskPdController(model, dataclasses.replace(PdGains(), force_loop=loop), 1e-3)
    state = ctl.initial_state(np.zeros(3))
    meas = np.zeros(12)
    meas[MEASUREMENTS.slice("pa")], meas[MEASUREMENTS.slice("pb")] = 9e6, 11e6
    qdot_d = np.array([0.05, -0.03, 0.08])
    ref = np.concatenate([np.zeros(3), qdot_d, np.zeros(3)])
    u, diag = np.zeros(4), np.zeros(N_DIAG)
    ctl.step(state, meas, ref, np.ones(4), u, diag)
    v = jacobian_rates(CFG.geometry, np.zeros(3)) @ qdot_d
    g = loop.gain_per_kn / 1000.0
    for i in range(4):
        want = force_command(diag[D.fd + i], 9e6, 11e6, share * v[i], g, loop.feedforward,
                             model.constants)  # fmt: skip
        assert diag[D.u + i] == pytest.approx(want, abs=1e-12)
    assert np.abs(v).min() > 1e-3  # every leg moves: the feed-forward is seen on each
