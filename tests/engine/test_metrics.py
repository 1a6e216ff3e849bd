"""Metrics on synthetic logs with closed-form answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.base import DIAG, REFERENCE
from engine.mcap_log import LogBlock, RunLogWriter, read_run
from engine.metrics import compute_metrics
from plant.sensors import MEASUREMENTS
from plant.state import LEGS, STATE

T = 1e-3


def synthetic_log(tmp_path, q, qd, scenario, u=None):
    n = len(q)
    t = np.arange(n) * T
    x = np.zeros((n, STATE.size))
    x[:, STATE.slice("q")] = q
    x[:, STATE.slice("pa", "pb")] = 5e6
    ref = np.zeros((n, REFERENCE.size))
    ref[:, :3] = qd
    block = LogBlock(
        t=t, x=x, ref=ref, meas=np.zeros((n, MEASUREMENTS.size)), diag=np.zeros((n, DIAG.size)),
        u=np.zeros((n, 4)) if u is None else u, tau_ext=np.zeros((n, 3)),
        bypass=np.zeros((n, 4)), health=np.ones((n, 4)), legs=np.zeros((n, LEGS.size)),
        cycle_time_us=np.ones(n),
    )  # fmt: skip
    path = tmp_path / "syn.mcap"
    with RunLogWriter(path) as w:
        w.add_metadata("scenario", {"json": json.dumps(scenario)})
        w.add_metadata("run", {"controller": "synthetic"})
        w.write_block(block)
    return compute_metrics(read_run(path)), t


def test_sine_error_rms_iae_itae(tmp_path):
    n = 4000  # 4 s: whole periods of 1 Hz
    t = np.arange(n) * T
    a = np.radians(0.01)
    e = a * np.sin(2 * np.pi * t)
    sc = {"reference": {"kind": "sine", "amplitude_deg": [2.0, 2.0, 4.0]}, "period_s": T}
    m, t = synthetic_log(tmp_path, np.c_[e, 2 * e, 0 * e], np.zeros((n, 3)), sc)
    assert m["psi"]["rms_error_deg"] == pytest.approx(0.01 / np.sqrt(2), rel=1e-3)
    assert m["theta"]["max_error_deg"] == pytest.approx(0.02, rel=1e-4)
    assert m["psi"]["iae_deg_s"] == pytest.approx(0.01 * 2 / np.pi * 4, rel=1e-3)
    # int_0^4 t |sin 2 pi t| dt = (2/pi) * int_0^4 t dt (averaged over whole periods) = 16/pi
    assert m["psi"]["itae_deg_s2"] == pytest.approx(0.01 * 16 / np.pi, rel=2e-3)
    assert m["psi"]["rms_error_pct_of_amplitude"] == pytest.approx(100 * 0.00707107 / 2, rel=1e-3)


def test_step_overshoot_and_settling(tmp_path):
    n = 3000
    t = np.arange(n) * T
    zeta, wn = 0.5, 20.0
    wd = wn * np.sqrt(1 - zeta**2)
    tt = np.maximum(t - 0.5, 0)
    y = 1 - np.exp(-zeta * wn * tt) * (
        np.cos(wd * tt) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * tt)
    )
    step = np.radians(1.0)
    q = np.c_[step * y, np.zeros(n), np.zeros(n)]
    sc = {
        "reference": {
            "kind": "steps",
            "offset_deg": [0, 0, 0],
            "steps": [{"time_s": 0.5, "target_deg": [1.0, 0, 0], "duration_s": 0.01}],
        }
    }
    m, _ = synthetic_log(tmp_path, q, q, sc)  # fmt: skip
    st = m["steps"][0]["axes"]["psi"]
    assert st["overshoot_pct"] == pytest.approx(100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)),
                                                rel=1e-3)  # fmt: skip
    env = -np.log(0.02 * np.sqrt(1 - zeta**2)) / (zeta * wn)  # envelope bound of the 2 % time
    assert 0.5 * env < st["settling_time_s"] <= env + 1e-3
    assert abs(st["steady_state_error_deg"]) < 1e-6


def test_disturbance_recovery_is_counted_only_if_it_lasts(tmp_path):
    """A tracking ripple of 0.005 deg before the step; after it, a decaying
    error (recovers between tau ln 5 and tau ln 10: the 2x band is 0.01 deg),
    a decay onto a constant offset (never recovers; the offset is measured),
    and one that is back in the band only in the last 0.3 s (not recovered)."""
    n = 6000
    t = np.arange(n) * T
    tau = 0.2
    ripple = np.radians(0.005) * np.sin(2 * np.pi * 3.0 * t)
    step = t >= 2.0
    decay = np.where(step, np.radians(0.05) * np.exp(-(t - 2.0) / tau), 0.0)
    offset = np.where(step, np.radians(0.02) * (1 - np.exp(-(t - 2.0) / tau)), 0.0)
    late = np.where(step & (t < t[-1] - 0.3), np.radians(0.05), 0.0)
    e = np.c_[ripple + decay, ripple + offset, ripple + late]
    sc = {"disturbance": {"torque_step_time_s": 2.0, "torque_step_nm": [500, 0, 0]}}
    m, _ = synthetic_log(tmp_path, e, np.zeros((n, 3)), sc)
    d = m["disturbance"]
    assert d["psi"]["recovered"] and tau * np.log(5) <= d["psi"]["recovery_time_s"] <= tau * np.log(
        10
    )
    assert d["psi"]["residual_offset_deg"] == pytest.approx(0.0, abs=5e-4)
    assert not d["theta"]["recovered"] and d["theta"]["recovery_time_s"] is None
    assert d["theta"]["residual_offset_deg"] == pytest.approx(0.02, abs=5e-4)
    assert not d["phi"]["recovered"]


def test_chattering_index_sees_only_high_frequency(tmp_path):
    n = 4000
    t = np.arange(n) * T
    u = np.zeros((n, 4))
    u[:, 0] = 0.1 * np.sin(2 * np.pi * 2 * t)  # 2 Hz: not chattering
    u[:, 1] = 0.1 * np.sin(2 * np.pi * 100 * t)  # 100 Hz: power 0.005
    m, _ = synthetic_log(tmp_path, np.zeros((n, 3)), np.zeros((n, 3)), {"period_s": T}, u=u)
    legs = m["effort"]["legs"]
    assert legs["1"]["chattering_index"] < 1e-5
    assert legs["2"]["chattering_index"] == pytest.approx(0.005, rel=0.05)
    assert legs["2"]["command_rms"] == pytest.approx(0.1 / np.sqrt(2), rel=1e-3)


def test_force_loop_error_is_measured_minus_desired_per_leg():
    """An offset plus a ripple over whole periods: mean = offset and
    RMS = sqrt(offset^2 + A^2 / 2) in closed form."""
    from engine.metrics import _force_loop

    t = np.arange(1000) / 1000
    desired = np.column_stack([1e4 * np.sin(2 * np.pi * t)] * 4)
    offset = np.array([300.0, -500.0, 0.0, 1000.0])
    ripple = 100.0 * np.cos(2 * np.pi * 5 * t)[:, None]
    got = _force_loop({"f_desired": desired, "f_measured": desired + offset + ripple})
    for i in range(4):
        assert got[str(i + 1)]["mean_error_kn"] == pytest.approx(offset[i] / 1e3, abs=1e-12)
        rms = np.sqrt(offset[i] ** 2 + 100.0**2 / 2) / 1e3
        assert got[str(i + 1)]["rms_error_kn"] == pytest.approx(rms, rel=1e-12)


def test_rms_error_counts_a_steady_offset():
    """RMS of e = c + A sin(2 pi f t) over whole periods is sqrt(c^2 + A^2 / 2);
    a standard deviation would miss the offset c."""
    from pathlib import Path

    from engine.mcap_log import RunLog
    from engine.metrics import compute_metrics

    t = np.arange(2000) * 1e-3
    qd = np.column_stack([0.02 * np.sin(2 * np.pi * 0.5 * t)] * 3)
    c, a = np.radians(0.01), np.radians(0.004)
    e = c + a * np.sin(2 * np.pi * 5 * t)
    q = qd + np.column_stack([e, 0 * e, -e])
    log = RunLog(
        Path("synthetic.mcap"),
        {"/platform/state": {"t": t, "q": q}, "/platform/reference": {"t": t, "q_d": qd}},
        {}, {},
    )  # fmt: skip
    m = compute_metrics(log)
    want = np.degrees(np.sqrt(c**2 + a**2 / 2))
    assert m["psi"]["rms_error_deg"] == pytest.approx(want, rel=1e-9)
    assert m["phi"]["rms_error_deg"] == pytest.approx(want, rel=1e-9)
    assert m["theta"]["rms_error_deg"] == 0.0
