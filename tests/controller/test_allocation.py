"""Redundant force allocation: exactness, bounds, null space, saturation."""

from __future__ import annotations

import numpy as np
import pytest

from controller.allocation import (
    ALLOC_OK,
    ALLOC_RANK_DEFICIENT,
    ALLOC_SATURATED,
    allocate,
    three_leg_rank_ok,
)
from plant.hydraulics import CylinderParams
from plant.kinematics import jacobian_rates

FMIN, FMAX = CylinderParams().force_limits_n()
LO, HI = np.full(4, 0.9 * FMIN), np.full(4, 0.9 * FMAX)


def poses(rng, n=50):
    return np.radians(rng.uniform(-3, 3, (n, 3)) * [1, 1, 5 / 3])


def test_feasible_allocation_is_exact_and_within_bounds(rng, geometry):
    for q in poses(rng):
        je = jacobian_rates(geometry, q)
        tau = rng.normal(0, 3000, 3)
        f, n, status, lam = allocate(je, tau, LO, HI, preload_n=5000.0)
        assert status == ALLOC_OK
        np.testing.assert_allclose(je.T @ f, tau, atol=1e-7)
        assert np.all(f >= LO - 1e-9) and np.all(f <= HI + 1e-9)
        np.testing.assert_allclose(je.T @ n, 0.0, atol=1e-12)
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert lam == pytest.approx(5000.0)  # target inside the interval


def test_null_vector_matches_svd(rng, geometry):
    for q in poses(rng, 10):
        je = jacobian_rates(geometry, q)
        _, n, _, _ = allocate(je, np.zeros(3), LO, HI)
        v = np.linalg.svd(je.T)[2][-1]
        assert abs(abs(n @ v) - 1.0) < 1e-10
        assert n.sum() > 0  # documented orientation


def test_preload_target_is_clipped_to_the_feasible_interval(geometry):
    je = jacobian_rates(geometry, np.zeros(3))
    f, n, status, lam = allocate(je, np.zeros(3), LO, HI, preload_n=1e9)
    assert status == ALLOC_OK
    # At home n = (1, 1, 1, 0)/sqrt(3): the largest preload puts legs 1-3 at f_max.
    np.testing.assert_allclose(n, [1 / np.sqrt(3)] * 3 + [0.0], atol=1e-12)
    assert lam == pytest.approx(HI[0] * np.sqrt(3))
    np.testing.assert_allclose(f[:3], HI[:3])


def test_infeasible_request_saturates_deterministically(geometry):
    je = jacobian_rates(geometry, np.radians([1.0, -1.0, 2.0]))
    tau = np.array([80e3, 0.0, 0.0])  # far beyond what the legs can give
    a = allocate(je, tau, LO, HI, 5000.0)
    b = allocate(je, tau, LO, HI, 5000.0)
    assert a[2] == ALLOC_SATURATED
    np.testing.assert_array_equal(a[0], b[0])
    assert np.all(a[0] >= LO) and np.all(a[0] <= HI)


def test_three_legs_solve_exactly_without_preload(rng, geometry):
    for dropped in range(3):
        w = np.ones(4)
        w[dropped] = 0.0
        for q in poses(rng, 10):
            je = jacobian_rates(geometry, q)
            tau = rng.normal(0, 2000, 3)
            f, n, status, lam = allocate(je, tau, LO, HI, 5000.0, weights=w)
            assert status == ALLOC_OK and lam == 0.0
            assert f[dropped] == 0.0
            np.testing.assert_allclose(je.T @ f, tau, atol=1e-7)


def test_losing_leg4_is_rank_deficient(rng, geometry):
    w = np.array([1.0, 1.0, 1.0, 0.0])
    for q in poses(rng, 10):
        je = jacobian_rates(geometry, q)
        assert not three_leg_rank_ok(je, 3)
        assert all(three_leg_rank_ok(je, j) for j in range(3))
        assert allocate(je, np.ones(3), LO, HI, weights=w)[2] == ALLOC_RANK_DEFICIENT
