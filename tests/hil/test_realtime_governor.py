"""The real-time loop's per-cycle computation (hil.realtime.ControlStep)
governs the reference as the other loops do: driven cycle by cycle with the
measurements of a Python-loop run (no bus, no wall clock), it reproduces that
run's governed reference, time scale and commands to the bit."""

from __future__ import annotations

import dataclasses

import numpy as np

from controller.governor import GOVERNOR_ROW
from engine.closed_loop import make_controller, reference_samples, run_closed_loop
from engine.scenario import load_scenario
from hil.realtime import ControlStep


def _fast(sc, enabled):
    ref = dataclasses.replace(sc.reference, frequency_hz=(3.0, 3.0, 3.0))
    gov = dataclasses.replace(sc.governor, enabled=enabled)
    return dataclasses.replace(sc, reference=ref, governor=gov, duration_s=1.6)


def _replay(sc, rows):
    """ControlStep over the recorded measurements and health: (ref, governor, u, diag)."""
    t, ref = reference_samples(sc)
    step = ControlStep(make_controller(sc), sc, t, ref)
    n = len(rows.t)
    gov_rows, us, diags = np.empty((n, 2)), np.empty((n, 4)), np.empty_like(rows.diag)
    u, diag = np.zeros(4), np.zeros(rows.diag.shape[1])
    for k in range(n):
        step(k, rows.meas[k].copy(), rows.health[k].copy(), u, diag, gov_rows[k])
        us[k], diags[k] = u, diag
    return ref, gov_rows, us, diags


def _commands(sc, rows):
    """The controller's commands of each cycle from the valve inputs logged."""
    if sc.computation_delay:  # the plant got the previous cycle's command
        return rows.u[1:], slice(0, -1)
    return rows.u, slice(None)


def test_realtime_step_governs_as_the_python_loop():
    sc, _ = load_scenario(None)
    fast = _fast(sc, True)
    rows = run_closed_loop(fast, show_progress=False, compiled=False).rows
    scale = rows.governor[:, GOVERNOR_ROW.at.scale]
    assert scale.min() < 1.0  # the 3 Hz sines are governed from about 1.1 s
    ref, gov_rows, us, diags = _replay(fast, rows)
    assert np.array_equal(gov_rows, rows.governor)
    assert np.array_equal(ref, rows.ref)  # the governed rows, written in place
    assert np.array_equal(diags, rows.diag)
    logged, mine = _commands(fast, rows)
    assert np.array_equal(us[mine], logged)


def test_realtime_step_without_the_governor_tracks_the_reference_itself():
    sc, _ = load_scenario(None)
    off = _fast(sc, False)
    rows = run_closed_loop(off, show_progress=False, compiled=False).rows
    ref, gov_rows, _, diags = _replay(off, rows)
    _, original = reference_samples(off)
    assert np.array_equal(ref, original)
    assert np.array_equal(gov_rows, np.column_stack([np.ones(len(rows.t)), rows.t]))
    assert np.array_equal(diags, rows.diag)
