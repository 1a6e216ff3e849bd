"""Closed-loop behaviour on short runs of the default scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.base import (
    MODE_LOCKED,
    MODE_TENSION,
    MODE_THREE_LEGS,
    REFERENCE,
    D,
)
from engine.closed_loop import make_controller, run_closed_loop
from engine.scenario import DisturbanceConfig, FaultConfig
from plant.state import LEGS, STATE

from .conftest import shortened, with_fault


def errors(result):
    return result.rows.x[:, STATE.slice("q")] - result.rows.ref[:, REFERENCE.slice("q")]


def quiet(sc, duration):
    return shortened(sc, duration, disturbance=DisturbanceConfig())


def test_short_vsc_run_tracks_within_one_percent(default_scenario):
    r = run_closed_loop(quiet(default_scenario, 3.0), show_progress=False)
    rms = np.degrees(np.sqrt(np.mean(errors(r) ** 2, axis=0)))
    assert np.all(rms < 0.01 * np.array([2.5, 2.5, 4.0]))
    assert r.rows.x[:, STATE.slice("pa", "pb")].min() > 0.5e6


def test_vsc_beats_pid_by_two_on_every_axis(default_scenario):
    sc = quiet(default_scenario, 3.0)
    rms = {}
    for kind in ("vsc", "pid"):
        r = run_closed_loop(sc, make_controller(sc, kind), show_progress=False)
        rms[kind] = np.sqrt(np.mean(errors(r)[1000:] ** 2, axis=0))
    assert np.all(rms["vsc"] * 2 < rms["pid"])


def test_pd_baseline_runs_and_tracks(default_scenario):
    sc = quiet(default_scenario, 2.0)
    r = run_closed_loop(sc, make_controller(sc, "pd"), show_progress=False)
    assert np.degrees(np.abs(errors(r)).max()) < 0.5


def test_runs_are_reproducible(default_scenario):
    sc = shortened(default_scenario, 0.5)
    a = run_closed_loop(sc, show_progress=False)
    b = run_closed_loop(sc, show_progress=False)
    assert np.array_equal(a.rows.x, b.rows.x) and np.array_equal(a.rows.u, b.rows.u)


@pytest.mark.parametrize("leg", [1, 2, 3])
def test_losing_one_of_legs_1_to_3_keeps_tracking(default_scenario, leg):
    sc = with_fault(quiet(default_scenario, 3.0), leg, 1.5)
    r = run_closed_loop(sc, show_progress=False)
    mode = r.rows.diag[:, D.mode]
    # known one TPDO (2 ms, the default diagnosis delay) after the fault
    assert np.all(mode[:1502] == 0) and np.all(mode[1503:] == MODE_THREE_LEGS)
    after = errors(r)[2000:]
    rms = np.degrees(np.sqrt(np.mean(after**2, axis=0)))
    assert np.all(rms < 0.03 * np.array([2.5, 2.5, 4.0])), rms
    assert np.all(r.rows.u[1501:, leg - 1] == 0.0)  # the lost drive gets nothing
    healthy = [14 + i for i in range(4) if i != leg - 1] + [
        18 + i for i in range(4) if i != leg - 1
    ]
    assert r.rows.x[:, healthy].min() > 0.5e6  # the floating leg drains to tank, as it should


@pytest.mark.parametrize("compiled", [True, False])
def test_the_controller_learns_of_a_fault_after_the_diagnosis_delay(default_scenario, compiled):
    # The drive floats at 1.5 s (its bypass opens at once); the controller
    # hears of it 10 ms later and until then drives the leg as healthy.
    sc = dataclasses.replace(
        quiet(default_scenario, 1.6),
        fault=FaultConfig(leg=2, time_s=1.5, valve="float", diagnosis_delay_s=0.01),
    )
    r = run_closed_loop(sc, show_progress=False, compiled=compiled)
    assert np.all(r.rows.bypass[:1500, 1] == 0.0) and np.all(r.rows.bypass[1500:, 1] == 1.0)
    assert np.all(r.rows.health[:1510, 1] == 1.0) and np.all(r.rows.health[1510:, 1] == 0.0)
    mode = r.rows.diag[:, D.mode]
    assert np.all(mode[:1510] == 0) and np.all(mode[1510:] == MODE_THREE_LEGS)
    assert np.any(r.rows.diag[1500:1510, D.u + 1] != 0.0)  # commands the valve ignores


def test_a_floating_leg_4_is_warned_about_and_yaw_held_by_tension(default_scenario):
    sc = dataclasses.replace(
        quiet(default_scenario, 4.0), fault=FaultConfig(leg=4, time_s=1.5, valve="float")
    )
    assert any("phi uncontrollable" in w for w in sc.warnings())
    r = run_closed_loop(sc, show_progress=False)
    assert np.all(r.rows.diag[1503:, D.mode] == MODE_TENSION)
    # Legs 1-3 pull together (measured forces), roll and pitch are tracked,
    # yaw (which no leg in service can turn) stays in the workspace.
    f_meas = r.rows.diag[2000:, D.fmeas : D.fmeas + 3]
    assert f_meas.mean() < -5000.0
    e = np.degrees(errors(r)[2500:])
    rms = np.sqrt(np.mean(e**2, axis=0))
    assert rms[0] < 0.01 * 2.5 and rms[1] < 0.01 * 2.5, rms
    assert np.degrees(np.abs(r.rows.x[:, STATE.at.q + 2]).max()) < 5.0
    healthy = [14, 15, 16, 18, 19, 20]
    assert r.rows.x[:, healthy].min() > 0.5e6


def test_leg_4_blocks_by_default_and_the_others_go_on_tracking_roll_and_pitch(default_scenario):
    sc = with_fault(quiet(default_scenario, 4.0), 4, 1.5)
    assert sc.fault.fail_safe() == "block" and not sc.warnings()
    r = run_closed_loop(sc, show_progress=False)
    assert np.all(r.rows.diag[1503:, D.mode] == MODE_LOCKED)
    e = np.degrees(errors(r)[2500:])
    rms = np.sqrt(np.mean(e**2, axis=0))
    assert rms[0] < 0.05 * 2.5 and rms[1] < 0.05 * 2.5, rms  # roll and pitch still tracked
    # The locked leg only creeps (leakage of its centred valve, the oil column's
    # give under the changing load) and is not fought: its chambers stay in range.
    leg4 = r.rows.legs[:, LEGS.at.position + 3]
    creep = abs(leg4[-1] - leg4[2000]) / (r.rows.t[-1] - r.rows.t[2000])
    assert creep < 3e-3
    locked = r.rows.x[1500:, [17, 21]]
    assert locked.min() > 0.5e6 and locked.max() < sc.plant.cylinder.relief_pressure_pa


def test_computation_delay_still_tracks(default_scenario):
    sc = dataclasses.replace(quiet(default_scenario, 2.0), computation_delay=True)
    r = run_closed_loop(sc, show_progress=False)
    assert np.degrees(np.abs(errors(r)).max()) < 0.1


@pytest.mark.parametrize("integral", [0.0, 900.0])
def test_the_integral_sliding_surface_leaves_no_offset_after_a_torque_step(
    default_scenario, integral
):
    """A 500 N m step about X on a hold: without the integral term the error
    settles to an offset (the switching term's boundary layer and K_d give a
    finite stiffness); with it the offset goes (metrics' residual offset)."""
    from controller.reference import ReferenceConfig
    from engine.batch import run_metrics

    hold = ReferenceConfig(kind="sine", amplitude_deg=(0.0, 0.0, 0.0))
    sc = dataclasses.replace(
        default_scenario, duration_s=6.0, reference=hold,
        disturbance=DisturbanceConfig(torque_step_time_s=2.0, torque_step_nm=(500.0, 0.0, 0.0)),
        vsc=dataclasses.replace(default_scenario.vsc, integral_per_s2=(integral,) * 3),
    )  # fmt: skip
    status, _, m = run_metrics(sc)
    offset = abs(m["disturbance"]["psi"]["residual_offset_deg"])
    if integral == 0.0:
        assert offset > 5e-3
    else:
        assert offset < 5e-4


def test_a_start_off_the_reference_is_bumpless(default_scenario):
    # At rest 1.5/-1/2 deg off the reference at t = 0: the controller starts
    # from its measurement and joins the reference along a quintic (before:
    # 10 cycles at vapour pressure, 38 saturated, the preload at -85 kN).
    sc = dataclasses.replace(quiet(default_scenario, 2.0), initial_pose_deg=(1.5, -1.0, 2.0))
    r = run_closed_loop(sc, show_progress=False)
    np.testing.assert_allclose(
        np.degrees(r.rows.x[0, STATE.slice("q")]), [1.5, -1.0, 2.0], atol=1e-12
    )
    assert r.rows.x[:, STATE.slice("pa", "pb")].min() > 0.5e6
    assert not np.any(r.rows.diag[:, D.status] == 1)  # no allocation saturation
    # Joined: after the return (|c| / 0.05 rad/s = 0.7 s) it tracks as usual.
    rms = np.degrees(np.sqrt(np.mean(errors(r)[1000:] ** 2, axis=0)))
    assert np.all(rms < 0.01 * np.array([2.5, 2.5, 4.0])), rms


def test_an_initial_pose_outside_the_workspace_is_refused(default_scenario):
    from plant.config import ParameterError

    with pytest.raises(ParameterError, match="initial_pose_deg"):
        dataclasses.replace(default_scenario, initial_pose_deg=(0.0, 4.0, 0.0))
