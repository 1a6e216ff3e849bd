"""Step settling time and hydraulic power on synthetic logs whose answers
are closed forms: a first-order step settles into the 2 % band at
tau ln 50; a spool fully open against half the rated drop passes the
rated flow, so the supply delivers p_S Q_N."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.base import DIAG, REFERENCE
from engine.mcap_log import LogBlock, RunLogWriter, read_run
from engine.metrics import compute_metrics
from plant.hydraulics import CylinderParams
from plant.sensors import MEASUREMENTS
from plant.state import LEGS, STATE

T = 1e-3


def metrics_of(tmp_path, x, scenario, u=None):
    """compute_metrics of a log whose state rows are ``x`` (n, 22)."""
    n = len(x)
    block = LogBlock(
        t=np.arange(n) * T, x=x, ref=np.zeros((n, REFERENCE.size)),
        meas=np.zeros((n, MEASUREMENTS.size)),
        diag=np.zeros((n, DIAG.size)), u=np.zeros((n, 4)) if u is None else u,
        tau_ext=np.zeros((n, 3)), bypass=np.zeros((n, 4)), health=np.ones((n, 4)),
        legs=np.zeros((n, LEGS.size)), cycle_time_us=np.ones(n),
    )  # fmt: skip
    path = tmp_path / "syn.mcap"
    with RunLogWriter(path) as w:
        w.add_metadata("scenario", {"json": json.dumps({"period_s": T, **scenario})})
        w.add_metadata("run", {"controller": "synthetic"})
        w.write_block(block)
    return compute_metrics(read_run(path))


@pytest.mark.parametrize("tau", [0.05, 0.12])
def test_first_order_step_settles_into_the_2_percent_band_at_tau_ln_50(tmp_path, tau):
    n, t0, step_deg = 3000, 0.5, 2.0
    t = np.arange(n) * T
    y = np.where(t >= t0, 1.0 - np.exp(-(t - t0) / tau), 0.0)
    x = np.zeros((n, STATE.size))
    x[:, STATE.slice("pa", "pb")] = 5e6
    x[:, 1] = np.radians(step_deg) * y
    sc = {"reference": {"kind": "steps", "offset_deg": [0, 0, 0],
                        "steps": [{"time_s": t0, "target_deg": [0, step_deg, 0]}]}}  # fmt: skip
    st = metrics_of(tmp_path, x, sc)["steps"][0]["axes"]["theta"]
    # The first sample inside the band for good: within one sample of tau ln 50.
    assert tau * math.log(50) <= st["settling_time_s"] < tau * math.log(50) + T + 1e-9
    assert st["overshoot_pct"] == 0.0


def test_hydraulic_power_is_supply_pressure_times_the_supply_lands_flow(tmp_path):
    """Full spool against half the rated drop passes the rated flow Q_N
    (K_v's definition) times the laminar core's factor (1 + (p_cr/dp)^2)^(-1/4):
    leg 1 extends (A from supply), leg 2 retracts (B from supply; A at another
    pressure, which must not matter), leg 3 half open, leg 4 closed; all
    closed in the second half, so the mean is half the peak."""
    cyl = CylinderParams()
    ps, dp, p_cr = cyl.supply_pressure_pa, cyl.rated_drop_pa / 2, cyl.laminar_drop_pa
    q_n = cyl.rated_flow_l_per_min / 60e3
    n = 2000
    x = np.zeros((n, STATE.size))
    half = slice(0, n // 2)
    x[half, STATE.slice("y")] = [1.0, -1.0, 0.5, 0.0]
    x[:, STATE.slice("pa")] = [ps - dp, 12e6, ps - dp, 9e6]  # p_A
    x[:, STATE.slice("pb")] = [2e6, ps - dp, 2e6, 4e6]  # p_B
    effort = metrics_of(tmp_path, x, {})["effort"]
    peak_w = ps * q_n * (1.0 + 1.0 + 0.5) * (1.0 + (p_cr / dp) ** 2) ** -0.25
    assert effort["hydraulic_power_peak_kw"] == pytest.approx(peak_w / 1e3, rel=1e-9)
    assert effort["hydraulic_power_mean_kw"] == pytest.approx(peak_w / 2e3, rel=1e-9)


@pytest.mark.parametrize("ramp_s", [0.0, 0.4])
def test_hydraulic_power_follows_a_supply_drop(tmp_path, ramp_s):
    """Leg 1 fully open for the whole run with its chamber held half the
    rated drop below the supply of each cycle, the supply dropping 21 -> 14
    MPa at 1 s (a step, or a ramp): the power is p_S(t) Q_N f at each cycle,
    so its mean is Q_N f times the mean supply, the closed form of the
    schedule (a flat 21 MPa before, the ramp's midpoint over it, 14 after)."""
    cyl = CylinderParams()
    ps0, ps1, t0 = 21e6, 14e6, 1.0
    dp, p_cr = cyl.rated_drop_pa / 2, cyl.laminar_drop_pa
    q_f = cyl.rated_flow_l_per_min / 60e3 * (1.0 + (p_cr / dp) ** 2) ** -0.25
    n = 2000
    t = np.arange(n) * T
    after = np.clip((t - t0) / ramp_s, 0.0, 1.0) if ramp_s else (t >= t0 - 1e-9).astype(float)
    ps_t = ps0 + (ps1 - ps0) * after
    x = np.zeros((n, STATE.size))
    y, pa = STATE.slice("y"), STATE.slice("pa")
    x[:, y.start] = 1.0  # leg 1's spool
    x[:, pa] = 5e6
    x[:, pa.start] = ps_t - dp  # p_A of leg 1
    x[:, STATE.slice("pb")] = 2e6
    sc = {"plant": {"cylinder": {"supply_pressure_pa": ps0}},
          "supply": {"time_s": t0, "pressure_pa": ps1, "ramp_s": ramp_s}}  # fmt: skip
    effort = metrics_of(tmp_path, x, sc)["effort"]
    n_ramp = round(ramp_s / T)
    mean_ps = (
        round(t0 / T) * ps0 + n_ramp * 0.5 * (ps0 + ps1) + (n - round(t0 / T) - n_ramp) * ps1
    ) / n
    assert effort["hydraulic_power_mean_kw"] == pytest.approx(mean_ps * q_f / 1e3, rel=2e-3)
    assert effort["hydraulic_power_peak_kw"] == pytest.approx(ps0 * q_f / 1e3, rel=1e-9)
