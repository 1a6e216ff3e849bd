"""Performance indices: closed-form batch kernel against numpy SVD."""

from __future__ import annotations

import numpy as np
import pytest

from plant.indices import indices_per_pose_reference, performance_indices, symmetric3_eigenvalues
from plant.workspace import Workspace, evaluate_slice, table_row


def test_batch_indices_equal_per_pose_svd(rng, geometry):
    q = np.radians(rng.uniform(-15, 15, size=(500, 3)))
    fast = performance_indices(geometry, q)
    ref = indices_per_pose_reference(geometry, q)
    for name in ("load_max", "load_min", "drive", "condition"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=1e-12)


def test_home_indices(geometry):
    idx = performance_indices(geometry, np.zeros(3))
    assert float(idx.load_max) == pytest.approx(0.28716, abs=5e-6)
    assert float(idx.load_min) == pytest.approx(0.25, abs=1e-12)
    assert float(idx.drive) == pytest.approx(0.020615, abs=5e-7)


def test_closed_form_eigenvalues(rng):
    for _ in range(200):
        a = rng.normal(size=(3, 3))
        a = a @ a.T
        got = symmetric3_eigenvalues(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2])
        np.testing.assert_allclose(got, np.linalg.eigvalsh(a)[::-1], rtol=1e-9, atol=1e-12)
    # Repeated and diagonal cases.
    assert symmetric3_eigenvalues(2.0, 0.0, 0.0, 2.0, 0.0, 1.0) == (2.0, 2.0, 1.0)


def test_slice_table_row_bounds_contain_grid(geometry):
    s = evaluate_slice(geometry, Workspace(), "theta", 0.0, 0.5)
    row = table_row(s)
    assert s.indices.load_max.shape == (13, 21)
    assert row.load_min <= 0.28716 + 1e-5 <= row.load_max + 1e-5
    assert row.drive_max == pytest.approx(0.020615, abs=5e-7)  # home lies on this slice


def test_axis_values_include_both_bounds():
    ws = Workspace()
    np.testing.assert_allclose(ws.axis_values_deg("phi", 0.3)[[0, -1]], [-5.0, 5.0])
    assert len(ws.axis_values_deg("psi", 0.25)) == 25
