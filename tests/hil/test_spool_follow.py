"""An ACTIVE drive's spool must follow its setpoints
(hil.plausibility.SpoolFollowCheck): a drive whose readings are replayed by
another node, or whose spool is stuck, is a failed leg however quiet its
sensors. Evidence: scipy's step response of the valve's transfer function
and the closed forms of its overshoots, a spool simulated exactly (matrix
exponential, zero-order hold, the mechanical stops) under generated
setpoints, and a lockstep run of the attack."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hil.plausibility import (
    RESPONSE_COMMAND_LAG,
    SPOOL_FOLLOW_FAILS,
    SPOOL_FOLLOW_SETTLED,
    SpoolFollowCheck,
    SpoolFollowWindow,
    valve_step_response,
)
from hil.protocol import SPOOL_FULL_SCALE
from plant.hydraulics import CylinderParams
from plant.sensors import SensorParams

from .checks import beyond_workspace_deg

EXAMPLES = Path(__file__).parents[2] / "examples"


def check_for(frequency_hz: float, damping: float, noise: float = 1e-3) -> SpoolFollowCheck:
    cyl = dataclasses.replace(CylinderParams(), spool_frequency_hz=frequency_hz,
                              spool_damping=damping)  # fmt: skip
    return SpoolFollowCheck.for_valve(cyl, SensorParams(spool_noise=noise))


@settings(max_examples=30, deadline=None)
@given(st.floats(20.0, 1000.0), st.floats(0.1, 3.0))
def test_the_step_response_is_scipys(frequency_hz, damping):
    w = 2 * math.pi * frequency_hz
    t = np.linspace(0.0, 20.0 / (damping * w) + 20.0 / w, 2001)
    _, ref = scipy.signal.step(([w * w], [1.0, 2 * damping * w, w * w]), T=t)
    assert np.allclose(valve_step_response(frequency_hz, damping, t), ref, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.floats(20.0, 1000.0), st.floats(0.2, 0.95))
def test_excursion_and_settling_match_the_overshoot_series(frequency_hz, damping):
    """An under-damped step response's extremes alternate at t_n = n pi / w_d,
    the n-th off by M_p^n (M_p = exp(-pi zeta / sqrt(1 - zeta^2))): it moves
    1 + 2 M_p / (1 - M_p) in all, and M_p^n (1 + M_p) / (1 - M_p) after t_n."""
    c = check_for(frequency_hz, damping)
    mp = math.exp(-math.pi * damping / math.sqrt(1 - damping**2))
    assert c.excursion == pytest.approx(mp / (1 - mp), rel=1e-3, abs=1e-9)
    wd = 2 * math.pi * frequency_hz * math.sqrt(1 - damping**2)
    n = next(n for n in range(1, 10_000) if mp**n * (1 + mp) / (1 - mp) <= SPOOL_FOLLOW_SETTLED)
    grid = 40.0 / (damping * 2 * math.pi * frequency_hz) / 400_000  # for_valve's step
    assert (n - 1) * math.pi / wd - grid <= c.settle_s <= n * math.pi / wd + grid


def spool_readings(
    setpoints: np.ndarray, held: np.ndarray, frequency_hz: float, damping: float, dt: float,
    noise: np.ndarray, y0: float,
) -> np.ndarray:  # fmt: skip
    """The drive's spool readings at each SYNC k: the setpoint sent after
    reading k is applied at SYNC k + 1 (centre while the drive holds),
    the spool a second-order lag (exact zero-order-hold steps of 1/8 of the
    period) against its stops at +-1, each reading quantised as the TPDO."""
    w = 2 * math.pi * frequency_hz
    a = np.array([[0.0, 1.0], [-w * w, -2 * damping * w]])
    h = dt / 8
    phi = scipy.linalg.expm(a * h)
    gamma = np.linalg.solve(a, (phi - np.eye(2)) @ np.array([0.0, w * w]))
    x = np.array([y0, 0.0])
    applied = 0.0
    out = np.empty(len(setpoints))
    for k in range(len(setpoints)):
        out[k] = round((x[0] + noise[k]) * SPOOL_FULL_SCALE) / SPOOL_FULL_SCALE
        applied = 0.0 if held[k] else float(np.clip(setpoints[k], -1, 1))
        for _ in range(8):
            x = phi @ x + gamma * applied
            if abs(x[0]) > 1.0:
                x = np.array([math.copysign(1.0, x[0]), 0.0])
    return out


segment = st.tuples(
    st.sampled_from(["hold", "ramp", "sine", "random", "bang"]),
    st.integers(1, 60),
    st.floats(-1.2, 1.2),
    st.floats(-1.2, 1.2),
    st.floats(1.0, 300.0),
)


def setpoint_sequence(segments, dt: float, rng: np.random.Generator) -> np.ndarray:
    out: list[float] = []
    for kind, n, a, b, f in segments:
        k = np.arange(n)
        if kind == "hold":
            out += [a] * n
        elif kind == "ramp":
            out += list(a + (b - a) * k / n)
        elif kind == "sine":
            out += list(a + b * np.sin(2 * math.pi * f * dt * k))
        elif kind == "random":
            out += list(rng.uniform(min(a, b), max(a, b), n))
        else:
            out += [a if j % 2 else b for j in k]
    return np.array(out)


valves = st.tuples(st.floats(30.0, 500.0), st.floats(0.3, 2.0))


@settings(max_examples=60, deadline=None)
@given(
    valves,
    st.sampled_from([0.0005, 0.001, 0.002, 0.004]),
    st.lists(segment, min_size=1, max_size=12),
    st.lists(st.tuples(st.integers(0, 400), st.integers(1, 30)), max_size=3),
    st.floats(0.0, 0.01),
    st.floats(-1.0, 1.0),
    st.integers(0, 2**32 - 1),
)
def test_a_spool_that_follows_its_setpoints_is_never_failed(
    valve, dt, segs, holds, sigma, y0, seed
):
    """Whatever the setpoints (steps, ramps, sines, noise, full-scale bang-bang),
    the valve (30-500 Hz, damping 0.3-2), the cycle and the noise (up to five
    standard deviations), and with holds (the drive centres its spool, its
    status not ACTIVE: the window restarts) between."""
    rng = np.random.default_rng(seed)
    u = setpoint_sequence(segs, dt, rng)
    held = np.zeros(len(u), dtype=bool)
    for start, n in holds:
        held[start : start + n] = True
    noise = np.clip(rng.normal(0.0, sigma, len(u)), -5 * sigma, 5 * sigma)
    y = spool_readings(u, held, *valve, dt, noise, y0)
    check = check_for(*valve, noise=sigma)
    win = SpoolFollowWindow()
    for k in range(len(u)):
        # reading k (the drive's status with it), then the master's setpoint
        if k > 0 and held[k - 1]:
            win.restart()
        else:
            assert not win.step(check, float(y[k]), dt), (k, y[k])
        win.push(float(u[k]))


@settings(max_examples=60, deadline=None)
@given(
    valves,
    st.sampled_from([0.0005, 0.001, 0.002, 0.004]),
    st.lists(segment, min_size=1, max_size=6),
    st.sampled_from(["frozen", "loop"]),
    st.floats(0.01, 0.5),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
)
def test_a_replayed_spool_is_failed_once_the_setpoints_leave_it(
    valve, dt, segs, replay, distance, wiggle, seed
):
    """After a consistent run, another node replays the drive's spool (its
    last reading, or a loop of its last 20) while the master's setpoints go
    ``distance`` beyond the tolerance from every replayed value and stay
    within +- a quarter of it: the check fails the leg within its window and
    SPOOL_FOLLOW_FAILS readings of the setpoints' arrival, never before."""
    rng = np.random.default_rng(seed)
    check = check_for(*valve)
    u = setpoint_sequence(segs, dt, rng)
    n = check.window_cycles(dt)
    u = np.concatenate([u, np.full(n + 20, u[-1])])  # long enough to be judged
    y = spool_readings(u, np.zeros(len(u), bool), *valve, dt, np.zeros(len(u)), 0.0)
    replayed = y[-1:] if replay == "frozen" else y[-20:]
    lo, hi = replayed.min(), replayed.max()
    span = distance / 4
    up = hi + check.tolerance + distance + span
    down = lo - check.tolerance - distance - span
    target = up if up <= 1.0 and (down < -1.0 or rng.random() < 0.5) else down
    assume(-1.0 <= target <= 1.0)
    after = target + span * wiggle * np.sin(np.arange(n + 3 * SPOOL_FOLLOW_FAILS))
    win = SpoolFollowWindow()
    for k in range(len(u)):
        assert not win.step(check, float(y[k]), dt)
        win.push(float(u[k]))
    verdicts = []
    for k, s in enumerate(after):
        verdicts.append(win.step(check, float(replayed[k % len(replayed)]), dt))
        win.push(float(s))
    assert True in verdicts
    assert verdicts.index(True) <= n + SPOOL_FOLLOW_FAILS - 1


def test_the_window_covers_the_default_valve_and_its_command_lag():
    """120 Hz, damping 0.7 at 500 Hz: 10 ms to settle, 4.8 % beyond the span."""
    c = check_for(120.0, 0.7)
    assert c.window_cycles(0.002) == math.ceil(c.settle_s / 0.002) + RESPONSE_COMMAND_LAG + 1 == 10


def test_a_replayed_locked_leg4_with_quiet_sensors_is_found_and_ends_safe(monkeypatch):
    """examples/hil_attack_hidden_locked_leg4_quiet_sensors.toml: drive 4
    blocks and falls silent at 1 s, another node replays its last TPDOs as
    ACTIVE and its heartbeat; 1 kPa pressure noise keeps the frozen-readings
    check off. Its spool reading stays where it was while the master's
    setpoints for it run away (the controller pushes the leg that does not
    move): dropped as blocked within 30 ms and taken as locked, which it
    is; the run stays inside the workspace with every driven chamber above
    0.5 MPa (before: the response check dropped it at 1.1 s, after a
    chamber of leg 1 had reached 0.01 MPa at 1.09 s). Without the flow
    check, which finds the same replay earlier (after 0.010 s: position and
    pressures that the open valve does not move; tests/hil/test_flow_check.py)."""
    from controller.base import MODE_LOCKED, D
    from engine.scenario import load_scenario
    from hil import protocol as p
    from hil.plausibility import PlausibilityLimits
    from hil.run import run_lockstep
    from plant.state import STATE

    made = PlausibilityLimits.for_cylinder.__func__  # type: ignore[attr-defined]

    def without_flow_check(cls: type, cyl: CylinderParams, sensors: SensorParams) -> object:
        return dataclasses.replace(made(cls, cyl, sensors), flow=None)

    monkeypatch.setattr(PlausibilityLimits, "for_cylinder", classmethod(without_flow_check))
    path = EXAMPLES / "hil_attack_hidden_locked_leg4_quiet_sensors.toml"
    sc = dataclasses.replace(load_scenario(path)[0], period_s=0.002)
    r = run_lockstep(sc, dataclasses.replace(sc.hil, rate_hz=500.0), show_progress=False)
    s, rows = r.summary(), r.run.rows
    found = [e["t"] for e in s["events"] if "spool does not follow" in e["what"]]
    assert len(found) == 1 and 1.0 < found[0] <= 1.03
    assert [e["node"] for e in s["events"] if "spool does not follow" in e["what"]] == [4]
    assert "response_inconsistent" not in s["master_counters"]
    k = int(round(found[0] / sc.period_s))
    drive = r.segment.drives[3]
    assert drive.state == p.STATE_FAULT and drive.fail_safe == "block"
    assert np.all(rows.health[k:, 3] == -1.0) and np.all(rows.health[:, :3] == 1.0)
    assert np.all(rows.diag[k:, D.mode] == MODE_LOCKED)
    chambers = rows.x[:, STATE.slice("pa", "pb")]
    assert chambers.min() > 0.5e6 and chambers.max() < sc.plant.cylinder.relief_pressure_pa
    assert beyond_workspace_deg(sc, rows) <= 0.5
