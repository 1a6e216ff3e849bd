"""Closed-loop stability margins of a sampled controller on the linearised plant.

The plant is linearised at a pose (plant.linearize: valves at their holding
command, chambers at the holding pressures) with the drive sensors' 12
readings as outputs (piston positions, p_A, p_B; quantisation and noise
left out), and discretised with a zero-order hold at the control period T.
The controller's compiled cycle, (state, meas) -> (state', u), is
linearised by central differences of its continuous states at the same
operating point: x_c' = A_c x_c + B_c y, u = C_c x_c + D_c y. The loop is
broken at the four valve commands; the scenario's latency (sensor latency
in whole periods, plus one period if ``computation_delay``) is a pure delay
z^-n in the loop. With L(z) the loop gain at the plant input (negative
feedback: u = -L e), each valve channel's loop-at-a-time return ratio is
l_i = 1 / S_ii - 1 (S = (I + L)^-1, the other three loops closed); its gain,
phase and delay margins come from ``control.stability_margins`` on its
frequency response, the balanced disk margin of the whole 4 x 4 loop from
``control.disk_margins`` (simultaneous perturbations in all four
channels). Closed-loop stability is checked separately (the eigenvalues of
the closed-loop matrix inside the unit circle): margins of an unstable loop
are not margins.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import control
import numpy as np
from scipy.linalg import matrix_balance

from controller.base import N_MEAS, REF, CompiledController
from controller.estimator import E
from engine.closed_loop import make_controller
from engine.scenario import Scenario
from plant.linearize import linearize, without_dry_friction
from plant.model import Plant
from plant.sensors import N_NOISE
from plant.types import F64

KINDS = ("vsc", "pd", "pid")
N_VALVES = 4


def continuous_states(kind: str, ctl: CompiledController) -> list[int]:
    """The controller state entries that are continuous signals (the rest are
    flags, modes and counters, which a perturbation must not touch)."""
    if kind == "vsc":
        from controller.pressure_prediction import PP
        from controller.vsc import CS, G

        g = ctl.gains
        obs = list(range(CS.dob, CS.dob + 9)) if g.observer_cutoff_hz > 0.0 else []
        st = list(range(CS.st, CS.st + 3)) if max(g.super_twisting_k2) > 0.0 else []
        # The pressure predictor's spool model and the commands it keeps.
        n_pred = int(ctl.kernel_args()[3][G.pp_cycles])
        pred = [*range(CS.pp + PP.spool, CS.pp + PP.spool + 8)] if n_pred > 0 else []
        sent = [*range(CS.pp + PP.commands, CS.pp + PP.commands + 4 * n_pred)]
        return [*range(E.q, E.qdot + 3), *range(CS.int_, CS.int_ + 3), *obs, *st, *pred, *sent]
    if kind == "pd":
        from controller.baselines import PD

        live = max(ctl.gains.ki_nm_per_rad_s) > 0.0  # an unused integral is a dead state
        return [*range(E.q, E.qdot + 3), *(range(PD.int_, PD.int_ + 3) if live else [])]
    if kind == "pid":
        from controller.baselines import P

        start = P.int_ if ctl.gains.ki_per_m_s > 0.0 else P.prev
        return [*range(E.q, E.qdot + 3), *range(start, P.init)]
    raise ValueError(f"no margins for controller {kind!r} (choose {', '.join(KINDS)})")


def controller_linear(
    ctl: CompiledController, kind: str, meas0: F64, q: F64, warmup: int = 3
) -> control.StateSpace:
    """The controller's cycle linearised at (meas0, reference q at rest), a
    discrete StateSpace (dt = T) from the 12 readings to the 4 valve commands."""
    ref = np.zeros(9)
    ref[REF.q : REF.q + 3] = q
    health = np.ones(4)
    diag = np.zeros(64)
    u = np.zeros(N_VALVES)
    state0 = ctl.initial_state(q)
    for _ in range(warmup):  # the estimator's first cycle initialises it
        ctl.step(state0, meas0, ref, health, u, diag)
    idx = continuous_states(kind, ctl)

    def cycle(xc: F64, y: F64) -> F64:
        st = state0.copy()
        st[idx] = xc
        out = np.zeros(N_VALVES)
        ctl.step(st, y.copy(), ref, health, out, np.zeros(64))
        return np.concatenate([st[idx], out])

    xc0 = state0[idx].copy()
    n, m = len(idx), N_MEAS
    jx = np.empty((n + N_VALVES, n))
    jy = np.empty((n + N_VALVES, m))
    for k in range(n):
        d = np.zeros(n)
        d[k] = 1e-6 * max(1.0, abs(xc0[k]))
        jx[:, k] = (cycle(xc0 + d, meas0) - cycle(xc0 - d, meas0)) / (2.0 * d[k])
    for k in range(m):
        d = np.zeros(m)
        d[k] = 1e-6 * max(1.0, abs(meas0[k]))
        jy[:, k] = (cycle(xc0, meas0 + d) - cycle(xc0, meas0 - d)) / (2.0 * d[k])
    return control.ss(jx[:n], jy[:n], jx[n:], jy[n:], ctl.period_s)


def plant_to_sensors(plant: Plant, q: F64, period_s: float) -> tuple[control.StateSpace, F64]:
    """The plant from the 4 valve commands to the 12 readings, discretised
    (ZOH at ``period_s``), and the readings at the operating point."""
    cfg = plant.config
    clean = dataclasses.replace(cfg.sensors, position_resolution_m=0.0)
    model = without_dry_friction(Plant(dataclasses.replace(cfg, sensors=clean)))
    x0 = model.equilibrium(q)
    u0 = model.holding_command(x0)
    sys = linearize(model, x0, u0)
    zero = np.zeros(N_NOISE)

    def readings(x: F64) -> F64:
        out = np.empty(16)
        model.measure_into(x, zero, out)
        return out[:N_MEAS]

    c = np.empty((N_MEAS, sys.nstates))
    for k in range(sys.nstates):
        d = np.zeros(sys.nstates)
        d[k] = 1e-7 * max(1.0, abs(x0[k]))
        c[:, k] = (readings(x0 + d) - readings(x0 - d)) / (2.0 * d[k])
    # States span Pa and rad: balance them (a diagonal similarity, the same
    # system), or python-control's frequency responses lose their accuracy.
    _, scale = matrix_balance(sys.A, permute=False, separate=True)
    s = scale[0] if isinstance(scale, tuple) else scale
    a = sys.A * s[None, :] / s[:, None]
    b = sys.B[:, :N_VALVES] / s[:, None]
    cont = control.ss(a, b, c * s[None, :], np.zeros((N_MEAS, N_VALVES)))
    return control.c2d(cont, period_s, "zoh"), readings(x0)


def delay(n: int, channels: int, period_s: float) -> control.StateSpace:
    """z^-n on each of ``channels`` channels (identity for n = 0)."""
    if n == 0:
        return control.ss([], [], [], np.eye(channels), period_s)
    a = np.zeros((n * channels, n * channels))
    b = np.zeros((n * channels, channels))
    c = np.zeros((channels, n * channels))
    for ch in range(channels):
        base = ch * n
        b[base, ch] = 1.0
        for j in range(1, n):
            a[base + j, base + j - 1] = 1.0
        c[ch, base + n - 1] = 1.0
    return control.ss(a, b, c, np.zeros((channels, channels)), period_s)


def siso_margins(l_response: np.ndarray, omega: F64) -> dict[str, float]:
    """Gain (dB), phase (deg) and delay (s) margins of a SISO loop from its
    frequency response (``control.stability_margins`` on an FRD)."""
    # returns gm, pm, sm and the phase-crossover, gain-crossover and sm frequencies
    gm, pm, _, _, wgc, _ = control.stability_margins(control.frd(l_response, omega))
    gm_db = 20.0 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    ok = np.isfinite(pm) and np.isfinite(wgc) and wgc > 0 and pm > 0
    dm = math.radians(pm) / wgc if ok else math.nan
    wc_hz = float(wgc) / (2 * math.pi) if np.isfinite(wgc) else math.nan
    return {"gain_margin_db": gm_db, "phase_margin_deg": float(pm), "delay_margin_s": float(dm),
            "crossover_hz": wc_hz}  # fmt: skip


def frequency_response(sys: control.StateSpace, omega: F64) -> np.ndarray:
    """C (zI - A)^-1 B + D at z = exp(j omega T), (outputs, inputs, n), by a
    direct solve per frequency (python-control's response of the 30-odd-state
    loop, whose states span Pa and rad, was off by tens of % in places)."""
    a, b, c, d = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    eye = np.eye(a.shape[0])
    out = np.empty((c.shape[0], b.shape[1], len(omega)), dtype=complex)
    for k, w in enumerate(omega):
        z = np.exp(1j * w * sys.dt)
        out[:, :, k] = c @ np.linalg.solve(z * eye - a, b) + d
    return out


def disk_margin(s_response: np.ndarray) -> tuple[float, float, float]:
    """Balanced (skew 0) disk margin, its gain (dB) and phase (deg) margins,
    from the input sensitivity S(e^jwT) (m, m, n): alpha = 1 / max_w
    mu(S - I/2) over diagonal complex perturbations, by SLICOT's AB13MD as
    ``control.disk_margins`` computes it (tests/engine/test_margins.py
    checks the two agree on a well-conditioned loop)."""
    from slycot import ab13md

    m = s_response.shape[0]
    eye = np.eye(m)
    mu = max(
        ab13md(s_response[:, :, k] - 0.5 * eye, np.ones(m, dtype=int), 2 * np.ones(m, dtype=int))[0]
        for k in range(s_response.shape[2])
    )
    alpha = 1.0 / mu
    if alpha >= 2.0:
        return alpha, math.inf, 90.0
    g_min = (1.0 - 0.5 * alpha) / (1.0 + 0.5 * alpha)
    dgm = 20.0 * math.log10(1.0 / g_min)
    dpm = math.degrees(math.acos(2.0 * g_min / (1.0 + g_min * g_min)))
    return alpha, dgm, dpm


def loop_margins(loop: control.StateSpace, period_s: float, n_freq: int = 1500) -> dict[str, Any]:
    """Margins of the discrete loop gain ``loop`` (4 x 4, negative feedback):
    per channel loop-at-a-time, the worst of them, the balanced disk margin,
    and whether the closed loop is stable."""
    omega = np.logspace(-2, math.log10(0.999 * math.pi / period_s), n_freq)
    resp = frequency_response(loop, omega)
    n = resp.shape[0]
    sens = np.stack([np.linalg.inv(np.eye(n) + resp[:, :, k]) for k in range(len(omega))], -1)
    channels = [siso_margins(1.0 / sens[i, i] - 1.0, omega) for i in range(n)]
    dm, dgm, dpm = disk_margin(sens)
    closed = control.feedback(loop, np.eye(n))
    rho = float(np.max(np.abs(np.linalg.eigvals(closed.A)))) if closed.nstates else 0.0
    worst = {
        "gain_margin_db": min(c["gain_margin_db"] for c in channels),
        "phase_margin_deg": min(c["phase_margin_deg"] for c in channels),
        "delay_margin_s": min(c["delay_margin_s"] for c in channels),
    }
    return {
        "closed_loop_stable": rho < 1.0,
        "spectral_radius": rho,
        "channels": channels,
        "worst_channel": worst,
        "disk_margin": dm,
        "disk_gain_margin_db": dgm,
        "disk_phase_margin_deg": dpm,
    }


def loop_gain(scenario: Scenario, kind: str, q: F64) -> tuple[control.StateSpace, int]:
    """The loop gain at the four valve inputs (4 x 4, negative feedback) of
    controller ``kind`` of ``scenario`` on its machine at pose ``q`` (rad),
    and the loop latency it holds (cycles); see the module."""
    period = scenario.period_s
    plant_d, meas0 = plant_to_sensors(Plant(scenario.plant), q, period)
    ctl = make_controller(scenario, kind)
    if not isinstance(ctl, CompiledController):
        raise ValueError(f"no margins for controller {kind!r}")
    k = controller_linear(ctl, kind, meas0, q)
    n_delay = scenario.latency_cycles + (1 if scenario.computation_delay else 0)
    # u = K y; the loop gain at the plant input for negative feedback is -K P z^-n
    return -1.0 * (k * plant_d * delay(n_delay, N_VALVES, period)), n_delay


def closed_loop_margins(scenario: Scenario, kind: str, q: F64) -> dict[str, Any]:
    """Margins of controller ``kind`` of ``scenario`` on its machine at pose
    ``q`` (rad), at the scenario's period and latency; see the module."""
    period = scenario.period_s
    loop, n_delay = loop_gain(scenario, kind, q)
    out = loop_margins(loop, period)
    out.update({"controller": kind, "period_s": period, "latency_cycles": n_delay})
    return out
