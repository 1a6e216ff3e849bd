"""Friction feed-forward and the disturbance observer, against independent evidence."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.integrate import solve_ivp

from controller.base import N_DIAG, REFERENCE, D
from controller.nominal import NominalModel
from controller.vsc import CS, VariableStructureController, VscGains
from engine.closed_loop import run_closed_loop
from engine.scenario import DisturbanceConfig, load_scenario
from plant.kinematics import leg_lengths, rate_map
from plant.sensors import MEASUREMENTS
from plant.state import STATE

from .test_vsc import rigid_body_rates


def _worst_rms(sc):
    r = run_closed_loop(sc, show_progress=False)
    e = r.rows.x[1000:, STATE.slice("q")] - r.rows.ref[1000:, REFERENCE.slice("q")]
    return float(np.sqrt(np.mean(e**2, axis=0)).max())


def test_friction_feedforward_cancels_the_nominal_friction():
    # With the true friction equal to the nominal, feeding the nominal law
    # forward on the reference velocity must leave about the error of a
    # frictionless machine, and much less than friction left uncompensated.
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(sc, duration_s=5.0, disturbance=DisturbanceConfig())
    fl = sc.vsc.force_loop
    off = dataclasses.replace(sc, vsc=dataclasses.replace(
        sc.vsc, force_loop=dataclasses.replace(fl, friction_feedforward=0.0)))  # fmt: skip
    cyl = dataclasses.replace(sc.plant.cylinder, viscous_n_s_per_m=0.0, coulomb_n=0.0,
                              stribeck_peak_n=0.0)  # fmt: skip
    frictionless = dataclasses.replace(off, plant=dataclasses.replace(sc.plant, cylinder=cyl))
    with_ff, without, none = _worst_rms(sc), _worst_rms(off), _worst_rms(frictionless)
    assert with_ff < 0.75 * without
    assert abs(with_ff - none) < 0.25 * none


def test_observer_estimates_an_external_torque():
    # The nominal rigid body (test_vsc's harness: the legs deliver what the
    # controller asks), an unknown 800 N m about X and 300 N m about Z: the
    # observer's estimate must converge to the generalised torque E^T tau_ext.
    from plant.params import PlantConfig

    cfg = PlantConfig()
    model = NominalModel.from_config(cfg)
    gains = VscGains(observer_cutoff_hz=10.0, integral_per_s2=(0.0, 0.0, 0.0))
    ctl = VariableStructureController(model, gains, 1e-3)
    cyl = cfg.cylinder
    home = leg_lengths(cfg.geometry, np.zeros(3))
    state = ctl.initial_state(np.zeros(3))
    q, omega = np.zeros(3), np.zeros(3)
    tau_ext = np.array([800.0, 0.0, 300.0])
    u, diag = np.zeros(4), np.zeros(N_DIAG)
    f_prev = np.zeros(4)
    for _ in range(600):
        meas = np.zeros(12)
        meas[MEASUREMENTS.slice("x")] = leg_lengths(cfg.geometry, q) - home
        meas[MEASUREMENTS.slice("pb")] = 8e6
        meas[MEASUREMENTS.slice("pa")] = (f_prev + 8e6 * cyl.area_b_m2) / cyl.area_a_m2
        ctl.step(state, meas, np.zeros(9), np.ones(4), u, diag)
        f_prev = diag[D.fd : D.fd + 4].copy()
        torque = np.linalg.solve(rate_map(q).T, diag[D.tau : D.tau + 3]) + tau_ext

        def rhs(_t, y, torque=torque):
            qd, wd = rigid_body_rates(cfg, y[:3], y[3:], torque)
            return np.concatenate([qd, wd])

        sol = solve_ivp(rhs, (0, 1e-3), np.concatenate([q, omega]), rtol=1e-9, atol=1e-12)
        q, omega = sol.y[:3, -1], sol.y[3:, -1]
    expected = rate_map(q).T @ tau_ext
    np.testing.assert_allclose(state[CS.dob : CS.dob + 3], expected, atol=0.05 * 800)
    # compensated: the torque is rejected without an integral term
    assert np.degrees(np.abs(q)).max() < 0.01
