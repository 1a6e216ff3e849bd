"""The joint PID's internal-force (null-space) loop, checked on the plant's
own state: the internal force along the null vector of (J E)^T at the true
pose, from the true chamber pressures, not from the controller's log."""

from __future__ import annotations

import dataclasses

import numpy as np

from controller.allocation import null_vector_into
from controller.base import D
from engine.closed_loop import make_controller, run_closed_loop
from engine.scenario import load_scenario
from plant.kinematics import ik_into, matmul43_33_into, rate_map_into, rotation_into
from plant.model import Plant
from plant.state import STATE


def internal_force_n(plant: Plant, area_a: float, area_b: float, x: np.ndarray) -> float:
    r, e, b = np.empty((3, 3)), np.empty((3, 3)), np.empty((4, 3))
    ln, un, jac, je, n = (
        np.empty(4),
        np.empty((4, 3)),
        np.empty((4, 3)),
        np.empty((4, 3)),
        np.empty(4),
    )
    rotation_into(x[0], x[1], x[2], r)
    ik_into(plant._base, plant._plat, r, b, ln, un, jac)
    rate_map_into(x[1], x[2], e)
    matmul43_33_into(jac, e, je)
    null_vector_into(je, n)
    return float(n @ (x[STATE.slice("pa")] * area_a - x[STATE.slice("pb")] * area_b))


def test_internal_force_loop_holds_the_preload_the_position_loops_cannot_see():
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(sc, duration_s=3.0)
    plant = Plant(sc.plant)
    cyl = sc.plant.cylinder
    deviation = {}
    for gain in (0.0, 0.01):
        s = dataclasses.replace(
            sc, pid=dataclasses.replace(sc.pid, internal_force_gain_per_kn=gain)
        )
        rows = run_closed_loop(s, make_controller(s, "pid"), show_progress=False).rows
        lam = np.array([internal_force_n(plant, cyl.area_a_m2, cyl.area_b_m2, x) for x in rows.x])
        late = rows.t >= 1.0
        deviation[gain] = float(np.sqrt(np.mean((lam[late] - sc.pid.internal_force_n) ** 2)))
        if gain > 0.0:
            # what the controller measured (from its sensors, at its estimated pose)
            # is the plant's internal force, to within pressure noise
            np.testing.assert_allclose(rows.diag[late, D.lambda_], lam[late], atol=500.0)
    assert deviation[0.01] < 0.5 * deviation[0.0]
