"""Reference generators: derivatives against finite differences, CSV validation."""

from __future__ import annotations

import numpy as np
import pytest

from controller.reference import (
    CsvTrajectory,
    MultiSine,
    SineComponent,
    SmoothSteps,
    StepSegment,
    smoothstep7,
)
from plant.config import ConfigError


def check_derivatives(ref, t0=0.05, t1=4.0):
    t = np.linspace(t0, t1, 400)
    h = 1e-5
    q, qd, qdd = ref.evaluate(t)
    qp, qdp, _ = ref.evaluate(t + h)
    qm, qdm, _ = ref.evaluate(t - h)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-5)


def test_smoothstep_is_rest_to_rest_with_bounded_jerk():
    tau = np.linspace(0, 1, 10001)
    s, ds, dds = smoothstep7(tau)
    assert s[0] == 0 and s[-1] == pytest.approx(1.0)
    assert ds[0] == ds[-1] == 0 and dds[0] == dds[-1] == 0
    jerk = np.gradient(dds, tau)
    # jerk = 840 tau (1 - tau) (1 - 5 tau + 5 tau^2): zero at both ends, at most 84.
    assert abs(jerk[1]) < 0.1 and np.abs(jerk).max() < 84.5


def test_sine_with_ramp_derivatives():
    ref = MultiSine((SineComponent((2.5, 2.5, 4.0), (0.5, 0.4, 0.3), (0, 30, 60)),), ramp_s=1.0)
    check_derivatives(ref)
    q, _, _ = ref.evaluate(np.array([0.0, 5.0]))
    assert np.all(q[0] == 0.0)
    np.testing.assert_allclose(
        q[1], np.radians([2.5, 2.5, 4.0]) * np.sin(2 * np.pi * np.array([0.5, 0.4, 0.3]) * 5
                                                   + np.radians([0, 30, 60]))
    )  # fmt: skip


def test_multisine_sums_components():
    a = SineComponent((1, 0, 0), (0.5, 0, 0))
    b = SineComponent((0, 2, 1), (0, 1.5, 2.0), (0, 90, 0))
    both = MultiSine((a, b), ramp_s=0.0).evaluate(np.array([0.3, 1.7]))[0]
    sep = (
        MultiSine((a,), ramp_s=0.0).evaluate(np.array([0.3, 1.7]))[0]
        + MultiSine((b,), ramp_s=0.0).evaluate(np.array([0.3, 1.7]))[0]
    )
    np.testing.assert_allclose(both, sep)
    check_derivatives(MultiSine((a, b), ramp_s=0.7))


def test_smooth_steps_reach_and_hold_targets():
    ref = SmoothSteps((StepSegment(0.5, (1, -1, 2), 0.4), StepSegment(2.0, (0, 0, -2), 0.5)))
    q, qd, qdd = ref.evaluate(np.array([0.0, 0.95, 1.5, 2.6, 5.0]))
    np.testing.assert_allclose(np.degrees(q[[0, 2, 3, 4]]), [[0, 0, 0], [1, -1, 2], [0, 0, -2],
                                                            [0, 0, -2]], atol=1e-12)  # fmt: skip
    assert np.all(qd[[0, 2, 4]] == 0)
    check_derivatives(ref, 0.0, 3.0)


def write_csv(tmp_path, text):
    p = tmp_path / "traj.csv"
    p.write_text(text)
    return p


def test_csv_trajectory_interpolates_its_points(tmp_path):
    p = write_csv(tmp_path, "time_s,psi_deg,theta_deg,phi_deg\n0,0,0,0\n1,1,0.5,-1\n2,2,1,-2\n"
                  "3,1,0,0\n")  # fmt: skip
    ref = CsvTrajectory.load(p, header=True)
    q, qd, _ = ref.evaluate(np.array([0.0, 1.0, 2.0, 3.0, 10.0]))
    np.testing.assert_allclose(np.degrees(q[:4]), [[0, 0, 0], [1, 0.5, -1], [2, 1, -2], [1, 0, 0]],
                               atol=1e-12)  # fmt: skip
    assert np.all(qd[0] == 0) and np.all(qd[4] == 0)  # starts at rest, holds after the end
    check_derivatives(ref, 0.1, 2.9)


@pytest.mark.parametrize(
    ("text", "where", "message"),
    [
        ("0,0,0,0\n1,0,0,0\n1,0,0,0\n", "line 3, time_s", "time must increase"),
        ("0,0,0,0\n1,4,0,0\n", "line 2, psi_deg", "outside the workspace"),
        ("0,0,0,0\n1,0,x,0\n", "line 2, theta_deg", "not a number"),
        ("0,0,0\n", "line 1", "expected 4 columns"),
        ("0,0,0,0\n", "", "at least two rows"),
        ("0,0,0,0\n1,0,0,nan\n", "line 2, phi_deg", "finite"),
        # A header the file was not declared to have, a BOM-typo header: never silently dropped.
        ("time_s,psi_deg,theta_deg,phi_deg\n0,0,0,0\n1,0,0,0\n", "line 1, time_s", "header = true"),
        ("\ufeff0,0,0,0\n1,0,0,O\n", "line 2, phi_deg", "not a number"),
        ("tme_s,0,0,0\n0,0,0,0\n1,0,0,0\n", "line 1, time_s", "not a number"),
    ],
)
def test_bad_csv_names_line_and_column(tmp_path, text, where, message):
    p = write_csv(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        CsvTrajectory.load(p)
    assert info.value.field == where and message in info.value.message
    assert str(p) in str(info.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [("time_s,psi,theta,phi\n0,0,0,0\n1,0,0,0\n", "header must be"), ("", "empty file")],
)
def test_a_declared_header_must_be_exactly_the_columns(tmp_path, text, message):
    p = write_csv(tmp_path, text)
    with pytest.raises(ConfigError, match=message) as info:
        CsvTrajectory.load(p, header=True)
    assert info.value.field == "line 1"
