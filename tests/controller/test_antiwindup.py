"""Anti-windup by conditional integration, and the rejection it leaves uncapped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.structure import integrate_conditionally
from engine.batch import paired_residual_offset_deg
from engine.scenario import DisturbanceConfig, load_scenario
from plant.model import SimulationError


def test_conditional_integration_only_unwinds_while_saturated():
    rng = np.random.default_rng(3)
    for integral, err, lim in zip(
        rng.normal(0, 1e-3, 500), rng.normal(0, 1e-2, 500), rng.uniform(1e-4, 1e-2, 500),
        strict=True,
    ):  # fmt: skip
        integral = float(np.clip(integral, -lim, lim))
        free = integrate_conditionally(integral, err, 1e-3, lim, False)
        held = integrate_conditionally(integral, err, 1e-3, lim, True)
        # unsaturated: the plain clamped Euler step
        assert free == pytest.approx(float(np.clip(integral + err * 1e-3, -lim, lim)), abs=0)
        # saturated: never further from zero than before
        assert abs(held) <= abs(integral) + 1e-18 or abs(integral) < abs(err) * 1e-3
        if err * integral > 0:
            assert held == integral


def test_large_torque_step_leaves_no_offset():
    # 5 kN m about X and 2 kN m about Z at 6 s: the old 1e-4 rad s clamp left
    # 0.108 deg (psi) for good; conditional integration absorbs it all. The
    # offset is measured against the same run without the step.
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(
        sc, disturbance=DisturbanceConfig(torque_step_time_s=6.0,
                                          torque_step_nm=(5000.0, 0.0, 2000.0)),
    )  # fmt: skip
    offsets = paired_residual_offset_deg(sc)
    assert np.all(np.abs(offsets) <= 0.005), offsets
    # and the clamp, had it stayed, caps it: the test can tell the two apart.
    # The old clamp held at most Lambda_I lim (K_d + K / Phi) = 900 * 1e-4 *
    # 32000 = 2.88 kN m on psi at the gains of its day; the same torque cap at
    # the present gains is the clamp that cannot absorb the 5 kN m step.
    g = sc.vsc
    cap_nm = 2.88e3
    slope = g.damping_nm_s[0] + g.switching_nm[0] / g.boundary_layer_rad_s[0]
    lim = cap_nm / (g.integral_per_s2[0] * slope)
    capped = dataclasses.replace(sc, vsc=dataclasses.replace(g, integral_limit_rad_s=lim))
    try:
        assert max(np.abs(paired_residual_offset_deg(capped))) > 0.05
    except SimulationError:  # pragma: no cover - a diverged capped run tells them apart too
        pass


def test_pd_with_the_vscs_integral_option_rejects_the_step_too():
    # The PD baseline gets the same integral (and anti-windup): with K_i it
    # leaves no offset after the large step; without it, K_p alone leaves
    # tau / K_p (5 kN m over 1.9e6 N m/rad: ~0.15 deg).
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(
        sc, controller="pd",
        disturbance=DisturbanceConfig(torque_step_time_s=6.0,
                                      torque_step_nm=(5000.0, 0.0, 2000.0)),
    )  # fmt: skip
    slope = (32000.0, 32000.0, 22000.0)
    pd = dataclasses.replace(
        sc.pd, kp_nm_per_rad=tuple(60.0 * d for d in slope), kd_nm_s_per_rad=slope,
        acceleration_feedforward=1.0,
    )  # fmt: skip
    with_i = dataclasses.replace(pd, ki_nm_per_rad_s=tuple(900.0 * d for d in slope))
    plain = paired_residual_offset_deg(dataclasses.replace(sc, pd=pd), "pd")
    integral = paired_residual_offset_deg(dataclasses.replace(sc, pd=with_i), "pd")
    assert abs(plain[0]) > 0.05, plain
    assert np.all(np.abs(integral) <= 0.005), integral
