"""The plant derivative written the way a user of python-control or
``scipy.integrate`` would write it: plain numpy, no compilation.

It is an independent second implementation of the equations of
:mod:`plant.model` (docs/model.md §3 and §4), used to cross-check the
compiled kernel and as the side-by-side reference of ``bench/plant.py``.
It has no state projection (spool stop, relief bound); away from them the
two agree to rounding. Its valve is four land orifices, each with the same
leak area, sized from the catalogue's null leakage in its own terms. Its
cavitation is written from the mass balance in its own terms: the oil
filling a chamber, V_oil = V exp((s - p_vap) / beta) below the vapour
pressure, changes by the inflow, dV_oil/dt = Q_in. Its load-holding check
valves decide from the line's dead-head pressure (where the servo valve's
port flow is zero, found by bisection): oil flows in only while that beats
the chamber by the cracking pressure.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant.kinematics import leg_lengths
from plant.params import PlantConfig
from plant.rigid_body import GRAVITY_M_PER_S2


def reference_params(cfg: PlantConfig) -> dict[str, Any]:
    """Parameter dict for :func:`derivatives` (python-control's ``params``)."""
    c = cfg.cylinder
    return {
        "base": np.array(cfg.geometry.base_points),
        "plat": np.array(cfg.geometry.platform_points),
        "l_home": leg_lengths(cfg.geometry, np.zeros(3)),
        "A_A": c.area_a_m2, "A_B": c.area_b_m2,
        "V_A0": c.volume_a0_m3, "V_B0": c.volume_b0_m3,
        "beta": c.bulk_modulus_pa, "p_vap": c.vapour_pressure_pa,
        "p_S": c.supply_pressure_pa, "p_T": c.tank_pressure_pa,
        "K_v": c.valve_coefficient, "p_cr": c.laminar_drop_pa,
        "Q_null": c.null_leakage_l_per_min / 60e3, "dp_N": c.rated_drop_pa,
        "p_crack": c.check_cracking_pa,
        "vented": c.check_lines_vented,
        "w_v": 2 * np.pi * c.spool_frequency_hz, "zeta_v": c.spool_damping,
        "C_in": c.leakage_m3_per_s_pa,
        "b_v": c.viscous_n_s_per_m, "F_c": c.coulomb_n, "F_s": c.stribeck_peak_n,
        "v_s": c.stribeck_velocity_m_per_s, "v_eps": c.friction_smoothing_m_per_s,
        "half_stroke": c.stroke_m / 2, "k_es": c.end_stop_stiffness_n_per_m,
        "c_es": c.end_stop_damping_n_s_per_m,
        "m": cfg.payload.mass_kg, "c_m": np.array(cfg.payload.com_m),
        "I_m": cfg.payload.inertia_matrix,
    }  # fmt: skip


def _rot(q: np.ndarray) -> np.ndarray:
    ps, th, ph = q
    rx = np.array([[1, 0, 0], [0, np.cos(ps), -np.sin(ps)], [0, np.sin(ps), np.cos(ps)]])
    ry = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    rz = np.array([[np.cos(ph), -np.sin(ph), 0], [np.sin(ph), np.cos(ph), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _state_rate(
    s: np.ndarray, q_in: np.ndarray, vdot: np.ndarray, vol: np.ndarray, P: dict[str, Any]
) -> np.ndarray:
    """ds/dt of pressure states s (constant bulk modulus, no air)."""
    beta, pvap = P["beta"], P["p_vap"]
    filled = beta / vol * (q_in - vdot)
    # Void: V_oil = V e, e = exp((s - p_vap)/beta); dV_oil/dt = Vdot e + V e sdot/beta = Q_in.
    e = np.exp(np.minimum(s - pvap, 0.0) / beta)
    void = beta / (vol * e) * (q_in - vdot * e)
    return np.where(s >= pvap, filled, void)


def _dead_head(inflow: Any, lo: float, hi: float, n: int = 4) -> np.ndarray:
    """Pressure (n,) in [lo, hi] at which ``inflow(p)``, a flow that falls with
    the line pressure p, is zero: the pressure of a line that nothing leaves."""
    a, b = np.full(n, lo), np.full(n, hi)
    for _ in range(80):  # bisection: 2^-80 of the supply is far below rounding
        mid = (a + b) / 2
        up = inflow(mid) > 0
        a, b = np.where(up, mid, a), np.where(up, b, mid)
    return (a + b) / 2


def derivatives(t: float, x: np.ndarray, u: np.ndarray, params: dict[str, Any]) -> np.ndarray:
    """dx/dt for state (22,) and input (15,), layout as in :mod:`plant.model`."""
    P = params
    q, w = x[0:3], x[3:6]
    y, yd = np.clip(x[6:10], -1, 1), x[10:14]
    sa, sb = x[14:18], x[18:22]
    pa, pb = np.maximum(sa, P["p_vap"]), np.maximum(sb, P["p_vap"])
    R = _rot(q)
    b = P["plat"] @ R.T
    legs = b - P["base"]
    lengths = np.linalg.norm(legs, axis=1)
    units = legs / lengths[:, None]
    J = np.cross(b, units)
    xp = lengths - P["l_home"]
    v = J @ w

    def sq(dp: np.ndarray) -> np.ndarray:
        return dp / (dp**2 + P["p_cr"] ** 2) ** 0.25

    # Four lands, P->A, A->T, P->B, B->T, each an orifice of area K_v (opening
    # + leak): the leak a_0 is the one whose two paths pass Q_null at null
    # with the ports blocked (each land then drops dp_N / 2).
    a0 = P["Q_null"] / (2 * sq(P["dp_N"] / 2))
    open_p, open_n = P["K_v"] * np.maximum(y, 0) + a0, P["K_v"] * np.maximum(-y, 0) + a0

    # The flows a port sends into its chamber at line pressure p (B's is A's
    # with the lands swapped).
    def into_a(p: np.ndarray) -> np.ndarray:
        return open_p * sq(P["p_S"] - p) - open_n * sq(p - P["p_T"])

    def into_b(p: np.ndarray) -> np.ndarray:
        return open_n * sq(P["p_S"] - p) - open_p * sq(p - P["p_T"])

    qa, qb = into_a(pa), -into_b(pb)
    # Closed load-holding valves (check valves, pilot off): a line whose port
    # would push oil in dead-heads at p_line; the check opens when that beats
    # the chamber by p_crack and the line then sits at p + p_crack.
    held = u[11:15] > 0.5
    pc = P["p_crack"]
    if P["vented"]:  # the lines at p_T behind the checks, below any chamber: shut
        open_a = open_b = np.zeros(4, dtype=bool)
    else:
        open_a = _dead_head(into_a, P["p_T"], P["p_S"]) > pa + pc
        open_b = _dead_head(into_b, P["p_T"], P["p_S"]) > pb + pc
    qa = np.where(held, np.where(open_a, into_a(pa + pc), 0.0), qa)
    qb = np.where(held, np.where(open_b, -into_b(pb + pc), 0.0), qb)
    va = P["V_A0"] + P["A_A"] * xp
    vb = P["V_B0"] - P["A_B"] * xp
    ql = P["C_in"] * (pa - pb)
    byp = np.clip(u[7:11], 0, 1)
    qa = qa - P["K_v"] * byp * sq(pa - P["p_T"])
    qb = qb + P["K_v"] * byp * sq(pb - P["p_T"])
    dpa = _state_rate(sa, qa - ql, P["A_A"] * v, va, P)
    dpb = _state_rate(sb, -qb + ql, -P["A_B"] * v, vb, P)

    fric = P["b_v"] * v + (P["F_c"] + P["F_s"] * np.exp(-((v / P["v_s"]) ** 2))) * np.tanh(
        v / P["v_eps"]
    )
    over = np.maximum(np.abs(xp) - P["half_stroke"], 0.0) * np.sign(xp)
    stop = -P["k_es"] * over - P["c_es"] * v * (over != 0)
    stop = np.where(over > 0, np.minimum(stop, 0), np.where(over < 0, np.maximum(stop, 0), 0))
    f = pa * P["A_A"] - pb * P["A_B"] - fric + stop

    tau = J.T @ f + np.cross(R @ P["c_m"], [0, 0, -P["m"] * GRAVITY_M_PER_S2]) + u[4:7]
    I_B = R @ P["I_m"] @ R.T
    wdot = np.linalg.solve(I_B, tau - np.cross(w, I_B @ w))

    th, ph = q[1], q[2]
    E = np.array(
        [[np.cos(ph) * np.cos(th), -np.sin(ph), 0], [np.sin(ph) * np.cos(th), np.cos(ph), 0],
         [-np.sin(th), 0, 1]]
    )  # fmt: skip
    qdot = np.linalg.solve(E, w)
    cmd = np.clip(u[0:4], -1, 1)
    ydd = P["w_v"] ** 2 * (cmd - y) - 2 * P["zeta_v"] * P["w_v"] * yd
    return np.concatenate([qdot, wdot, yd, ydd, dpa, dpb])
