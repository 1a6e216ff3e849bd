"""The reference governor against closed forms, brute force and the physics of its runs."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from controller.base import REFERENCE
from controller.governor import GOVERNOR_ROW, _forward_max, leg_velocities, reference_at
from controller.reference import build_reference
from engine.closed_loop import run_closed_loop
from engine.metrics import compute_metrics
from engine.scenario import load_scenario
from plant.state import LEGS, STATE


def _fast(sc, enabled=True, duration_s=10.0):
    ref = dataclasses.replace(sc.reference, frequency_hz=(3.0, 3.0, 3.0))
    gov = dataclasses.replace(sc.governor, enabled=enabled)
    return dataclasses.replace(sc, reference=ref, governor=gov, duration_s=duration_s)


def test_reference_between_samples_is_the_sine_itself():
    # Quintic Hermite from (q, q', q'') at 1 ms samples: the sine's own value,
    # rate and acceleration at random instants between them.
    rng = np.random.default_rng(1)
    h, w, a = 1e-3, 2 * math.pi * 3.0, 0.07
    t = np.arange(200) * h
    ref = np.zeros((200, 9))
    ref[:, 0], ref[:, 3], ref[:, 6] = (
        a * np.sin(w * t),
        a * w * np.cos(w * t),
        -a * w * w * np.sin(w * t),
    )
    out = np.empty(9)
    for _ in range(50):
        j, u = int(rng.integers(0, 198)), float(rng.uniform(0.01, 0.99))
        tau = (j + u) * h
        reference_at(ref, j, u, h, out)
        assert out[0] == pytest.approx(a * math.sin(w * tau), abs=1e-12)
        assert out[3] == pytest.approx(a * w * math.cos(w * tau), abs=1e-9)
        assert out[6] == pytest.approx(-a * w * w * math.sin(w * tau), abs=1e-5)
    reference_at(ref, 7, 0.0, h, out)
    assert np.array_equal(out, ref[7])  # on a sample: the row itself, bit for bit


def test_forward_max_is_the_brute_force_window_max():
    rng = np.random.default_rng(2)
    for size in (1, 2, 7, 64):
        a = rng.normal(size=(300, 4))
        want = np.array([a[k : k + size].max(axis=0) for k in range(300)])
        assert np.array_equal(_forward_max(a, size), want)


@pytest.fixture(scope="module")
def runs_3hz():
    sc, _ = load_scenario(None)
    return {on: run_closed_loop(_fast(sc, on), show_progress=False) for on in (False, True)}


def _flow_ratio(sc, rows, v):
    """Flow a leg velocity v (N, 4) needs over what the fully open valve passes
    into its driven chamber at the logged (true) pressure."""
    cyl = sc.plant.cylinder
    pa, pb = rows.x[:, STATE.slice("pa")], rows.x[:, STATE.slice("pb")]
    need = np.where(v >= 0, cyl.area_a_m2 * v, -cyl.area_b_m2 * v)
    drop = np.maximum(cyl.supply_pressure_pa - np.where(v >= 0, pa, pb), 0.0)
    return need / np.maximum(cyl.valve_coefficient * np.sqrt(drop), 1e-12)


def test_3_hz_governed_no_chamber_below_half_a_megapascal(runs_3hz):
    sc, _ = load_scenario(None)
    free, gov = runs_3hz[False].rows, runs_3hz[True].rows
    chambers = STATE.slice("pa", "pb")
    assert free.x[:, chambers].min() < 0.5e6  # without it: cavitation (the case)
    assert gov.x[:, chambers].min() >= 0.5e6
    # Physics: each leg's true velocity needs at most what its open valve
    # passes at the chamber pressure of the moment (ungoverned it needs more).
    assert _flow_ratio(sc, free, free.legs[:, LEGS.slice("velocity")]).max() > 1.0
    assert _flow_ratio(sc, gov, gov.legs[:, LEGS.slice("velocity")]).max() <= 1.0
    # ... and never more than the no-load flow / area at the supply.
    cyl = sc.plant.cylinder
    no_load = cyl.valve_coefficient * math.sqrt(cyl.supply_pressure_pa - cyl.tank_pressure_pa)
    v_ref = leg_velocities(sc.plant.geometry, gov.ref)
    assert v_ref.max() <= no_load / cyl.area_a_m2 and -v_ref.min() <= no_load / cyl.area_b_m2


def test_governed_reference_is_the_original_on_a_slowed_clock(runs_3hz):
    # The logged reference is the original one at t_ref, its rate scaled by s;
    # t_ref advances at s (trapezoid); s, sdot bounded; no step in the pose.
    sc, _ = load_scenario(None)
    rows = runs_3hz[True].rows
    s, t_ref = rows.governor[:, GOVERNOR_ROW.at.scale], rows.governor[:, GOVERNOR_ROW.at.t_ref]
    fast = _fast(sc)
    q, qd, _ = build_reference(fast.reference, sc.plant.workspace, Path(".")).evaluate(t_ref)
    np.testing.assert_allclose(rows.ref[:, REFERENCE.slice("q")], q, atol=1e-10)
    np.testing.assert_allclose(rows.ref[:, REFERENCE.slice("qd")], s[:, None] * qd, atol=1e-7)
    h, g = sc.period_s, sc.governor
    np.testing.assert_allclose(np.diff(t_ref), 0.5 * h * (s[1:] + s[:-1]), atol=1e-12)
    assert s.min() >= g.min_scale and s.max() == 1.0 and s.min() < 0.9
    sdot = np.diff(s) / h
    assert np.abs(sdot).max() <= g.max_rate_per_s * (1 + 1e-6) + 1e-9
    assert np.abs(np.diff(sdot)).max() / h <= g.max_accel_per_s2 * (1 + 1e-6) + 1e-6
    step = np.abs(np.diff(rows.ref[:, REFERENCE.slice("q")], axis=0)).max()
    assert step <= 1.01 * np.abs(rows.ref[:, REFERENCE.slice("qd")]).max() * h


def test_default_run_is_the_same_to_the_bit_with_and_without_it():
    sc, _ = load_scenario(None)
    off = dataclasses.replace(sc, governor=dataclasses.replace(sc.governor, enabled=False))
    a, b = run_closed_loop(sc, show_progress=False), run_closed_loop(off, show_progress=False)
    for name in ("x", "ref", "u", "diag"):
        assert np.array_equal(getattr(a.rows, name), getattr(b.rows, name)), name
    assert np.all(a.rows.governor[:, GOVERNOR_ROW.at.scale] == 1.0)


def test_python_loop_governs_as_the_compiled_one():
    sc, _ = load_scenario(None)
    fast = _fast(sc, duration_s=1.6)  # governed from about 1.1 s
    a = run_closed_loop(fast, show_progress=False)
    b = run_closed_loop(fast, show_progress=False, compiled=False)
    assert a.rows.governor[:, GOVERNOR_ROW.at.scale].min() < 1.0
    for name in ("x", "ref", "governor"):
        assert np.array_equal(getattr(a.rows, name), getattr(b.rows, name)), name


def test_metrics_and_report_say_what_the_governor_did(runs_3hz, tmp_path):
    from engine.batch import scenario_metadata
    from engine.mcap_log import RunLogWriter, read_run

    sc, _ = load_scenario(None)
    rows = runs_3hz[True].rows
    path = tmp_path / "run.mcap"
    with RunLogWriter(path) as w:
        for name, data in scenario_metadata(_fast(sc), "vsc").items():
            w.add_metadata(name, data)
        w.write_block(rows)
    metrics = compute_metrics(read_run(path))
    m = metrics["governor"]
    s = rows.governor[:, GOVERNOR_ROW.at.scale]
    assert m["min_scale"] == s.min()
    assert m["time_governed_s"] == pytest.approx(np.count_nonzero(s < 1) * sc.period_s)
    assert m["reference_lag_s"] == pytest.approx(
        rows.t[-1] - rows.governor[-1, GOVERNOR_ROW.at.t_ref]
    )
    assert m["tracking_measured_against"] == "governed reference"
    from hvsc.report import sections

    table = dict(sections(metrics))["Reference governor"]
    assert ["tracking error measured against", "governed reference"] in table
    roll = STATE.at.q  # the log's q_d is the governed one
    e = np.degrees(rows.x[:, roll] - rows.ref[:, REFERENCE.at.q])
    assert compute_metrics(read_run(path))["psi"]["rms_error_deg"] == pytest.approx(
        np.sqrt(np.mean(e**2)), rel=1e-12
    )


def test_leg_velocities_in_blocks_are_the_finite_difference_of_the_leg_lengths():
    # Rows across a block boundary: J E qdot_d against (l(q + qdot h) - l(q - qdot h)) / 2h.
    from controller import governor
    from plant.geometry import Geometry
    from plant.kinematics import leg_lengths

    rng = np.random.default_rng(3)
    n = governor.BLOCK_ROWS + 7
    ref = np.zeros((n, 9))
    ref[:, 0:3] = rng.uniform(-0.1, 0.1, (n, 3))
    ref[:, 3:6] = rng.uniform(-1.0, 1.0, (n, 3))
    geo = Geometry()
    v = governor.leg_velocities(geo, ref)
    k = np.r_[0:3, governor.BLOCK_ROWS - 2 : n]
    h = 1e-6
    fd = (leg_lengths(geo, ref[k, 0:3] + h * ref[k, 3:6])
          - leg_lengths(geo, ref[k, 0:3] - h * ref[k, 3:6])) / (2 * h)  # fmt: skip
    np.testing.assert_allclose(v[k], fd, atol=1e-8)
