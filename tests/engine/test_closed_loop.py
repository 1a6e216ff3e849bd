"""Closed-loop behaviour on short runs of the default scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.base import D_MODE, MODE_HOLD, MODE_THREE_LEGS
from engine.closed_loop import make_controller, run_closed_loop
from engine.scenario import DisturbanceConfig

from .conftest import shortened, with_fault


def errors(result):
    return result.rows.x[:, :3] - result.rows.ref[:, :3]


def quiet(sc, duration):
    return shortened(sc, duration, disturbance=DisturbanceConfig())


def test_short_vsc_run_tracks_within_one_percent(default_scenario):
    r = run_closed_loop(quiet(default_scenario, 3.0), show_progress=False)
    rms = np.degrees(np.sqrt(np.mean(errors(r) ** 2, axis=0)))
    assert np.all(rms < 0.01 * np.array([2.5, 2.5, 4.0]))
    assert r.rows.x[:, 14:22].min() > 0.5e6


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
    mode = r.rows.diag[:, D_MODE]
    assert np.all(mode[:1500] == 0) and np.all(mode[1501:] == MODE_THREE_LEGS)
    after = errors(r)[2000:]
    rms = np.degrees(np.sqrt(np.mean(after**2, axis=0)))
    assert np.all(rms < 0.03 * np.array([2.5, 2.5, 4.0])), rms
    assert np.all(r.rows.u[1501:, leg - 1] == 0.0)  # the lost drive gets nothing
    healthy = [14 + i for i in range(4) if i != leg - 1] + [
        18 + i for i in range(4) if i != leg - 1
    ]
    assert r.rows.x[:, healthy].min() > 0.5e6  # the floating leg drains to tank, as it should


def test_losing_leg_4_holds_safely(default_scenario):
    sc = with_fault(quiet(default_scenario, 3.0), 4, 1.5)
    r = run_closed_loop(sc, show_progress=False)
    assert np.all(r.rows.diag[1501:, D_MODE] == MODE_HOLD)
    q = r.rows.x[:, :3]
    q_fault = q[1500]
    drift = np.degrees(np.abs(q[1500:] - q_fault).max(axis=0))
    # Roll and pitch locked on the oil columns; yaw (the floating leg) coasts
    # to a stop on its own cylinder's friction.
    assert drift[0] < 0.2 and drift[1] < 0.2 and drift[2] < 3.0, drift
    assert np.abs(r.rows.x[-200:, 3:6]).max() < 0.01  # at rest at the end
    assert np.all(r.rows.u[1501:] == 0.0)
    cyl = sc.plant.cylinder
    p = r.rows.x[:, 14:22]
    assert p.min() >= cyl.vapour_pressure_pa and p.max() <= cyl.relief_pressure_pa


def test_computation_delay_still_tracks(default_scenario):
    sc = dataclasses.replace(quiet(default_scenario, 2.0), computation_delay=True)
    r = run_closed_loop(sc, show_progress=False)
    assert np.degrees(np.abs(errors(r)).max()) < 0.1
