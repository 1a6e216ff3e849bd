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


def test_common_tension_of_legs_1_to_3_restores_yaw(geometry):
    # Why a floating leg 4 is not hopeless: legs 1-3 in common tension gain a
    # restoring yaw moment as the platform yaws (finite differences of their
    # moment J E^T f about the vertical), compression a destabilising one.
    from controller.allocation import FLOAT_TENSION_N

    def yaw_moment(phi, force):
        return jacobian_rates(geometry, np.array([0.0, 0.0, phi]))[:3, 2] @ np.full(3, force)

    h = 1e-4
    k_tension = -(yaw_moment(h, -FLOAT_TENSION_N) - yaw_moment(-h, -FLOAT_TENSION_N)) / (2 * h)
    k_compression = -(yaw_moment(h, 2900.0) - yaw_moment(-h, 2900.0)) / (2 * h)
    assert k_tension == pytest.approx(4361, rel=0.01)  # N m/rad: about +436 per kN
    assert k_compression < -1200  # the old compression preload destabilised yaw


def test_tension_allocation_carries_roll_pitch_and_the_tension(rng, geometry):
    # Against numpy's least squares on the same three equations, and the
    # resulting moments recomputed from the Jacobian.
    from controller.allocation import allocate_tension_into

    for q in poses(rng, 20):
        je = jacobian_rates(geometry, q)
        tau = rng.normal(0, 2000, 3)
        f = np.zeros(4)
        status = allocate_tension_into(
            je, 3, tau, LO, HI, 10000.0, f, np.empty((3, 3)), np.empty(3)
        )
        assert status == ALLOC_OK
        a = np.vstack([je[:3, 0], je[:3, 1], np.ones(3)])
        want = np.linalg.lstsq(a, [tau[0], tau[1], -30000.0], rcond=None)[0]
        np.testing.assert_allclose(f[:3], want, rtol=1e-9, atol=1e-6)
        assert f[3] == 0.0
        np.testing.assert_allclose((je.T @ f)[:2], tau[:2], atol=1e-6)


@pytest.mark.parametrize("locked", [0, 3])
def test_a_locked_leg_is_loaded_into_compression_by_the_preload(rng, geometry, locked):
    # Leg 1 locked anywhere, leg 4 locked with the platform yawed (its only
    # lever on the internal force): the preload moves so that the locked
    # leg's share is the 1 kN minimum, tau still exact, every force in range.
    from controller.allocation import LOCKED_MIN_FORCE_N, load_locked_leg

    health = np.ones(4)
    health[locked] = -1.0
    checked = 0
    for q in poses(rng, 40):
        if locked == 3:
            q[2] = np.radians(rng.choice([-4.0, 4.0]))
        je = jacobian_rates(geometry, q)
        tau = rng.normal(0, 1000, 3)
        f, n, status, lam = allocate(je, tau, LO, HI, preload_n=5000.0)
        f = f.copy()
        status2, lam2, _ = load_locked_leg(
            je,
            health,
            tau,
            LO,
            HI,
            5000.0,
            status,
            lam,
            f,
            n,
            np.empty((3, 3)),
            np.empty(3),
            0.0,
            np.inf,
        )  # fmt: skip (no slew limit: the shift is the one wanted)
        np.testing.assert_allclose(je.T @ f, tau, atol=1e-6)
        assert np.all(f >= LO - 1e-6) and np.all(f <= HI + 1e-6)
        if abs(lam2 - 5000.0) < 15000.0 - 1e-6 and status2 == ALLOC_OK:
            assert f[locked] >= LOCKED_MIN_FORCE_N - 1e-6
            checked += 1
    assert checked > 10


def test_loading_a_locked_leg_4_moves_the_preload_at_its_slew_and_then_holds(geometry):
    """Leg 4 locked near zero yaw, where the null vector reaches it by ~0.03:
    as the yaw torque sweeps its share through the 1 kN minimum, cycle by
    cycle with the shift carried over, the preload never moves by more than
    the slew allows a cycle (unlimited, it went from 15 kN to none within
    0.5 kN of share: the free legs' force targets jumped by 9 kN, a 0.053
    command step on entering the lock), reaches the wanted shift when the
    sweep dwells, leg 4's share then at the minimum, and returns to the
    preload at the slew once the share is above it; tau stays exact."""
    from controller.allocation import (
        LOCKED_MIN_FORCE_N,
        LOCKED_SHIFT_SLEW_N_PER_S,
        load_locked_leg,
    )

    step = LOCKED_SHIFT_SLEW_N_PER_S * 0.002
    health = np.array([1.0, 1.0, 1.0, -1.0])
    je = jacobian_rates(geometry, np.radians([1.6, 1.7, 2.5]))

    def share_4(tau_z: float) -> float:
        return float(allocate(je, np.array([-200.0, 250.0, tau_z]), LO, HI, 5000.0)[0][3])

    # dwell where leg 4 lacks 300 N, within what the 15 kN shift can give it
    per_nm = share_4(1000.0) - share_4(0.0)
    dwell = (LOCKED_MIN_FORCE_N - 300.0 - share_4(0.0)) / per_nm * 1000.0
    far = dwell + 3.0 * LOCKED_MIN_FORCE_N / per_nm * 1000.0
    sweep = np.concatenate([np.full(200, dwell), np.linspace(dwell, far, 50), np.full(100, far)])
    shift, preloads, shares = 0.0, [], []
    for tau_z in sweep:
        tau = np.array([-200.0, 250.0, tau_z])
        f, n, status, lam = allocate(je, tau, LO, HI, preload_n=5000.0)
        assert lam == 5000.0 and abs(n[3]) < 0.05  # the case: n barely reaches leg 4
        shares.append(f[3])
        f = f.copy()
        w33, w3 = np.empty((3, 3)), np.empty(3)
        status, lam, shift = load_locked_leg(
            je, health, tau, LO, HI, 5000.0, status, lam, f, n, w33, w3, shift, step
        )
        np.testing.assert_allclose(je.T @ f, tau, atol=1e-6)
        preloads.append(lam)
        if len(preloads) == 200:
            assert f[3] == pytest.approx(LOCKED_MIN_FORCE_N)  # dwelling: loaded to the minimum
    preloads, shares = np.array(preloads), np.array(shares)
    assert shares[0] < LOCKED_MIN_FORCE_N < shares[-1]  # the sweep crosses it
    assert np.abs(np.diff(np.concatenate([[5000.0], preloads]))).max() <= step + 1e-9
    assert abs(preloads[199] - 5000.0) > 10 * step  # a shift far beyond one cycle's
    assert preloads[-1] == 5000.0  # back once loaded by the torque alone
