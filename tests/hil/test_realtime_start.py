"""A bumpless start in the real-time HIL loop: its drive side's machine
starts at the scenario's ``initial_pose_deg`` and its per-cycle computation
(hil.realtime.ControlStep) joins the reference from there, as the direct
run does. Host-side: the drive side's machine and ControlStep are driven
cycle by cycle in simulation time (no bus, no wall clock)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.allocation import ALLOC_SATURATED
from controller.base import N_DIAG, D
from engine.closed_loop import make_controller, reference_samples, run_closed_loop
from engine.scenario import load_scenario
from hil.machine import Machine
from hil.realtime import ControlStep
from plant.state import S

OFF_DEG = (1.5, -1.0, 2.0)


@pytest.fixture(scope="module")
def scenario():
    sc, _ = load_scenario(None)
    return dataclasses.replace(sc, duration_s=2.0, initial_pose_deg=OFF_DEG)


def _realtime_cycles(sc):
    """The real-time loop's cycles without the bus: at each SYNC the drive
    side advances its machine one period with the commands of the previous
    cycle and samples it; ControlStep computes the next commands from the
    sample. Returns the machine's states (n, 22) at the samples and the
    controller's diagnostics (n, N_DIAG)."""
    t, ref = reference_samples(sc)
    machine = Machine.for_scenario(sc, spare=1)
    step = ControlStep(make_controller(sc), sc, t, ref)
    n = sc.n_cycles
    xs, diags = np.empty((n, 22)), np.empty((n, N_DIAG))
    u, diag, governed, health = np.zeros(4), np.zeros(N_DIAG), np.zeros(2), np.ones(4)
    for k in range(n):
        if k > 0:
            machine.advance(sc.steps_per_cycle)
        machine.sample(k)
        xs[k] = machine.x
        step(k, machine.meas.copy(), health, u, diag, governed)
        diags[k] = diag
        for leg in range(4):
            machine.set_valve(leg, float(u[leg]), 0.0)
    return xs, diags


def test_the_realtime_drive_side_starts_where_the_direct_run_does(scenario):
    short = dataclasses.replace(scenario, duration_s=0.01)
    direct = run_closed_loop(short, show_progress=False, compiled=False)
    machine = Machine.for_scenario(scenario, spare=1)
    np.testing.assert_allclose(np.degrees(machine.x[S.q : S.q + 3]), OFF_DEG, atol=1e-12)
    assert np.array_equal(machine.x, direct.rows.x[0])


def test_a_realtime_start_off_the_reference_is_bumpless(scenario):
    # Before: ControlStep started the controller on the reference and the
    # machine at its first pose, so the pose was ignored altogether; a plant
    # 1.5/-1/2 deg off it with a controller that believes otherwise cavitates
    # and saturates the allocation (the direct run's figures before its fix).
    xs, diags = _realtime_cycles(scenario)
    np.testing.assert_allclose(np.degrees(xs[0, S.q : S.q + 3]), OFF_DEG, atol=1e-12)
    assert xs[:, S.pa : S.pb + 4].min() > 0.5e6
    assert not np.any(diags[:, D.status] == ALLOC_SATURATED)
    # Joined: after the return (0.7 s) the pose tracks the reference.
    _, ref = reference_samples(scenario)
    err = np.degrees(np.abs(xs[1000:, S.q : S.q + 3] - ref[1000:, 0:3]))
    assert np.all(err.max(axis=0) < 0.05 * np.array([2.5, 2.5, 4.0])), err.max(axis=0)


def test_realtime_step_joins_the_reference_as_the_python_loop(scenario):
    # ControlStep over a Python-loop run's measurements: the same commands to
    # the bit, the join included.
    sc = dataclasses.replace(scenario, duration_s=1.0)
    rows = run_closed_loop(sc, show_progress=False, compiled=False).rows
    t, ref = reference_samples(sc)
    step = ControlStep(make_controller(sc), sc, t, ref)
    u, diag, governed = np.zeros(4), np.zeros(N_DIAG), np.zeros(2)
    diags = np.empty_like(rows.diag)
    for k in range(len(rows.t)):
        step(k, rows.meas[k].copy(), rows.health[k].copy(), u, diag, governed)
        diags[k] = diag
    assert np.array_equal(diags, rows.diag)
