"""Kinematics against independent evidence: finite differences, closed forms,
round trips, the documented sanity values (docs/model.md §2) and virtual work."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from plant import kinematics as kin
from plant.geometry import Geometry


def random_poses(rng: np.random.Generator, n: int, limit_deg: float = 10.0) -> np.ndarray:
    return np.radians(rng.uniform(-limit_deg, limit_deg, size=(n, 3)))


def test_rotation_matches_scipy_extrinsic_xyz(rng):
    q = random_poses(rng, 50, 40.0)
    # Fixed-axis X-Y-Z = scipy's extrinsic "xyz" with angles (psi, theta, phi).
    expected = Rotation.from_euler("xyz", q).as_matrix()
    np.testing.assert_allclose(kin.rotation_matrix(q), expected, atol=1e-14)


def test_ik_platform_points_are_the_rotated_hinges(rng, geometry):
    q = random_poses(rng, 20, 30.0)
    legs = kin.inverse_kinematics(geometry, q)
    expected_b = np.einsum("nij,kj->nki", kin.rotation_matrix(q), geometry.platform_points)
    np.testing.assert_allclose(legs.platform_points, expected_b, atol=1e-15)


def test_home_sanity_values(geometry):
    sv = np.linalg.svd(kin.jacobian(geometry, np.zeros(3)), compute_uv=False)
    np.testing.assert_allclose(sv, [0.28716, 0.28716, 0.25000], atol=5e-6)
    assert np.prod(sv) == pytest.approx(0.020615, abs=5e-7)


def test_leg4_is_perpendicular_to_o_b4_at_home(geometry):
    legs = kin.inverse_kinematics(geometry, np.zeros(3))
    assert legs.lengths[3] == pytest.approx(0.60)
    assert abs(legs.units[3] @ geometry.platform_points[3]) < 1e-15
    assert abs(legs.units[3, 2]) < 1e-15


def test_jacobian_rates_against_central_differences(rng, geometry):
    q = random_poses(rng, 40)
    je = kin.jacobian_rates(geometry, q)
    h = 1e-6
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = h
        fd = (kin.leg_lengths(geometry, q + dq) - kin.leg_lengths(geometry, q - dq)) / (2 * h)
        np.testing.assert_allclose(je[:, :, k], fd, atol=1e-9)


def test_jacobian_omega_against_differences_of_rotation(rng, geometry):
    # ldot = J omega for omega = a small rotation applied in the fixed frame.
    q = random_poses(rng, 20)
    jac = kin.jacobian(geometry, q)
    r0 = Rotation.from_euler("xyz", q)
    h = 1e-6
    for k in range(3):
        w = np.zeros(3)
        w[k] = h
        plus = (Rotation.from_rotvec(w) * r0).as_euler("xyz")
        minus = (Rotation.from_rotvec(-w) * r0).as_euler("xyz")
        fd = (kin.leg_lengths(geometry, plus) - kin.leg_lengths(geometry, minus)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k], fd, atol=1e-9)


def test_rate_map_against_angular_velocity_of_rotation(rng):
    # omega^ = Rdot R^T, Rdot by central differences along a random qdot.
    q = random_poses(rng, 10, 30.0)
    qdot = rng.normal(size=(10, 3))
    h = 1e-6
    rdot = (kin.rotation_matrix(q + h * qdot) - kin.rotation_matrix(q - h * qdot)) / (2 * h)
    w_hat = rdot @ np.swapaxes(kin.rotation_matrix(q), -1, -2)
    omega = np.stack([w_hat[:, 2, 1], w_hat[:, 0, 2], w_hat[:, 1, 0]], axis=-1)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", kin.rate_map(q), qdot), omega, atol=1e-8)


def test_batch_equals_single_pose(rng, geometry):
    q = random_poses(rng, 7)
    batch = kin.inverse_kinematics(geometry, q)
    for n in range(7):
        one = kin.inverse_kinematics(geometry, q[n])
        assert one.lengths.shape == (4,)
        np.testing.assert_array_equal(one.jacobian_rates, batch.jacobian_rates[n])


def test_fk_round_trip(rng, geometry):
    q = random_poses(rng, 200)
    res = kin.forward_kinematics(geometry, kin.leg_lengths(geometry, q))
    assert res.converged.all()
    np.testing.assert_allclose(res.q, q, atol=1e-10)
    assert res.residual_m.max() < 1e-12


def test_fk_from_last_solution_converges_in_few_iterations(rng, geometry):
    q = random_poses(rng, 50)
    near = q + np.radians(0.05)
    res = kin.forward_kinematics(geometry, kin.leg_lengths(geometry, q), q0=near)
    assert res.converged.all()
    assert res.iterations.max() <= 4


def test_fk_residual_identifies_a_wrong_sensor(geometry):
    q = np.radians([1.0, -2.0, 3.0])
    lengths = kin.leg_lengths(geometry, q)
    lengths[2] += 2e-3
    res = kin.forward_kinematics(geometry, lengths, max_residual_m=None)
    assert res.residual_m > 1e-4  # far above a 1 um sensor


def test_fk_unreachable_lengths_raise(geometry):
    lengths = kin.leg_lengths(geometry, np.zeros(3))
    lengths[0] += 0.3
    with pytest.raises(kin.UnreachableLengthsError, match="no pose reaches"):
        kin.forward_kinematics(geometry, lengths)
    with pytest.raises(kin.UnreachableLengthsError, match="finite and positive"):
        kin.forward_kinematics(geometry, [1.0, -1.0, 1.0, 1.0])


def test_statics_against_virtual_work(rng, geometry):
    """Virtual work with lengths from IK, not from J: rotating the platform by a
    small angle delta about axis w (fixed frame) changes the leg lengths by dl,
    and the work f . dl equals tau . (delta w)."""
    from scipy.spatial.transform import Rotation

    q = random_poses(rng, 20)
    f = rng.normal(scale=1e4, size=(20, 4))
    tau = kin.torque_from_forces(kin.jacobian(geometry, q), f)
    delta = 1e-6
    for k in range(20):
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        r0 = kin.rotation_matrix(q[k])

        def lengths_after(angle: float, r0=r0, w=w) -> np.ndarray:
            r1 = Rotation.from_rotvec(angle * w).as_matrix() @ r0
            phi, theta, psi = Rotation.from_matrix(r1).as_euler("ZYX")  # R = Rz Ry Rx
            return kin.leg_lengths(geometry, np.array([psi, theta, phi]))

        dl = (lengths_after(delta) - lengths_after(-delta)) / 2  # central: no 2nd-order term
        assert f[k] @ dl == pytest.approx(tau[k] @ (delta * w), rel=1e-5, abs=1e-9)


def test_statics_equals_sum_of_moments(rng, geometry):
    # Independent: torque about O of forces f_i q_i applied at b_i.
    q = random_poses(rng, 10)
    f = rng.normal(scale=1e4, size=(10, 4))
    legs = kin.inverse_kinematics(geometry, q)
    moments = np.cross(legs.platform_points, legs.units * f[..., None]).sum(axis=1)
    np.testing.assert_allclose(kin.torque_from_forces(legs.jacobian, f), moments, atol=1e-9)


def test_mobility_counts():
    assert kin.platform_mobility(4, "S") == 3  # 4-SPS/S of docs/model.md §1
    assert kin.platform_mobility(3, "S") == 3  # 3-SPS/S
    assert kin.platform_mobility(6, None) == 6  # Stewart-Gough 6-SPS
    assert kin.mobility(4, ["R"] * 4, passive=0, order=3) == 1  # planar four-bar


def test_bad_pose_shapes_rejected(geometry):
    with pytest.raises(ValueError, match="shape"):
        kin.leg_lengths(geometry, [0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        kin.leg_lengths(geometry, [np.nan, 0.0, 0.0])


def test_geometry_arrays_are_read_only():
    g = Geometry()
    with pytest.raises(ValueError):
        g.base_points[0, 0] = 1.0
