"""The sliding-mode law on its own nominal model, with ideal force tracking."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from controller.base import N_DIAG, D
from controller.nominal import NominalModel
from controller.vsc import VariableStructureController, VscGains
from plant.kinematics import leg_lengths, rate_map, rotation_matrix
from plant.params import PlantConfig
from plant.rigid_body import gravity_torque
from plant.sensors import MEASUREMENTS


def rigid_body_rates(cfg: PlantConfig, q, omega, torque):
    r = rotation_matrix(q)
    ib = r @ cfg.payload.inertia_matrix @ r.T
    total = torque + gravity_torque(cfg.payload, r)
    wdot = np.linalg.solve(ib, total - np.cross(omega, ib @ omega))
    return np.linalg.solve(rate_map(q), omega), wdot


def test_sliding_variable_decays_on_the_nominal_model():
    # Plant = the controller's own rigid-body model, and the legs deliver the
    # allocated forces exactly (pressures reported consistent with f_d): the
    # law then gives M sdot = -K sat(s/Phi) - K_d s, so s must decay at about
    # (K/Phi + K_d)/M, here tens per second, from a large initial error.
    cfg = PlantConfig()
    model = NominalModel.from_config(cfg)
    ctl = VariableStructureController(model, VscGains(), 1e-3)
    cyl = cfg.cylinder
    home = leg_lengths(cfg.geometry, np.zeros(3))
    state = ctl.initial_state(np.zeros(3))
    q = np.radians([1.0, -0.8, 1.5])  # 1-1.5 deg off a reference at home
    omega = np.zeros(3)
    ref = np.zeros(9)
    health = np.ones(4)
    u, diag = np.zeros(4), np.zeros(N_DIAG)
    f_prev = np.zeros(4)
    s_hist = []
    for _ in range(400):
        meas = np.zeros(12)
        meas[MEASUREMENTS.slice("x")] = leg_lengths(cfg.geometry, q) - home
        # chamber pressures that make the measured force equal the last demand
        meas[MEASUREMENTS.slice("pb")] = 8e6
        meas[MEASUREMENTS.slice("pa")] = (f_prev + 8e6 * cyl.area_b_m2) / cyl.area_a_m2
        ctl.step(state, meas, ref, health, u, diag)
        f_prev = diag[D.fd : D.fd + 4].copy()
        tau_gen = diag[D.tau : D.tau + 3]
        torque = np.linalg.solve(rate_map(q).T, tau_gen)  # E^T torque = tau*
        s_hist.append(diag[D.s : D.s + 3].copy())

        def rhs(_t, y, torque=torque):
            qd, wd = rigid_body_rates(cfg, y[:3], y[3:], torque)
            return np.concatenate([qd, wd])

        sol = solve_ivp(rhs, (0, 1e-3), np.concatenate([q, omega]), rtol=1e-9, atol=1e-12)
        q, omega = sol.y[:3, -1], sol.y[3:, -1]
    s = np.abs(np.array(s_hist))
    peak = s[:50].max(axis=0)
    assert np.all(peak > 1e-2)  # the initial error really excites s
    assert np.all(s[-50:].max(axis=0) < 0.02 * peak)
    assert np.abs(q).max() < np.radians(0.01)  # and e -> 0 along s = 0


def test_vsc_describe_lists_gains():
    ctl = VariableStructureController(NominalModel.from_config(PlantConfig()))
    d = ctl.describe()
    assert d["name"] == "vsc" and d["period_s"] == 1e-3
    assert "lambda_per_s" in d["gains"]  # type: ignore[operator]
