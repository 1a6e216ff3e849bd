"""The assembled plant: rigid platform + four valve-controlled cylinders.

State vector x (22,), SI, in this order (``STATE_NAMES``):

    0:3    q = (psi, theta, phi)     platform angles, rad
    3:6    omega                     angular velocity in the fixed frame, rad/s
    6:10   y_i                       normalised spool positions, 1
    10:14  ydot_i                    spool velocities, 1/s
    14:18  p_A,i                     piston-side pressure states, Pa
    18:22  p_B,i                     rod-side pressure states, Pa

A pressure state is the chamber's absolute pressure while oil fills it;
below the vapour pressure the chamber holds a vapour void at p_vap and the
state measures the void (plant.hydraulics.chamber_pressure,
vapour_volume; :func:`chamber_pressures` maps states to pressures).

Input vector u (15,): four valve commands in [-1, 1] (clipped), the
external torque about O in the fixed frame, N m, four bypass openings
in [0, 1] and four load-holding valve states (``INPUT_NAMES``). A bypass
connects both chambers of its cylinder to tank through an orifice the size
of a servo-valve land: it is the fail-safe "float" of a faulted drive,
which leaves that cylinder passive so that the other three can move the
platform. A closed load-holding valve (pilot-operated check valves in both
lines, > 0.5 closed) stops all flow out of the chambers towards the servo
valve and lets oil in only above its cracking pressure: the "block" of a
drive built with them, which with a centred tight valve leaves only the
cross-piston leakage to creep the cylinder (and the bypass, which sits at
the cylinder).

The legs are massless (piston and rod mass can be lumped into the payload);
piston position and velocity follow from the leg kinematics:
x_i = l_i(q) - l_i(home), xdot_i = (J omega)_i.

Integration is classical fourth-order Runge-Kutta at a fixed step with the
input held (zero-order hold) over each call. After every step the state is
projected onto its physical bounds: spools onto [-1, 1] (mechanical stop,
velocity zeroed when pushing outward) and pressures onto (., p_relief]
(inside the derivative a pressure at the relief setting does not rise: an
ideal relief valve to tank). Cavitation is not a bound: the void it opens
is part of the oil's mass balance (plant.hydraulics.chamber_state_rate).
Same inputs and seed give the same trajectory bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from plant.hydraulics import (
    chamber_pressure,
    chamber_state_rate,
    end_stop_force,
    friction_force,
    held_valve_flows,
    signed_sqrt,
    valve_flows,
)
from plant.kinematics import (
    ik_into,
    leg_lengths,
    make_scratch,
    rotation_from_trig_into,
    rotation_into,
)
from plant.layout import Layout, entries
from plant.params import PlantConfig
from plant.rigid_body import GRAVITY_M_PER_S2, gravity_torque_at_into
from plant.sensors import MEAS, N_MEASUREMENTS, N_NOISE, measure_into, pack_sensor_params
from plant.state import INPUTS, LEGS, LG, STATE, S, U
from plant.types import F64

Scratch = tuple[F64, F64, F64, F64, F64, F64, F64, F64, F64, F64]

N_STATES = STATE.size
N_INPUTS = INPUTS.size
STATE_NAMES: tuple[str, ...] = (
    "psi", "theta", "phi", "omega_x", "omega_y", "omega_z",
    *(f"spool_{i}" for i in range(1, 5)),
    *(f"spool_rate_{i}" for i in range(1, 5)),
    *(f"p_A_{i}" for i in range(1, 5)),
    *(f"p_B_{i}" for i in range(1, 5)),
)  # fmt: skip
INPUT_NAMES: tuple[str, ...] = (
    *(f"valve_command_{i}" for i in range(1, 5)), "tau_ext_x", "tau_ext_y", "tau_ext_z",
    *(f"bypass_{i}" for i in range(1, 5)), *(f"hold_{i}" for i in range(1, 5)),
)  # fmt: skip


class ConstantFields(NamedTuple):
    """The packed constant vector the plant kernels read (see pack_constants)."""

    aa: int = entries(1, "m^2", "piston area A_A")
    ab: int = entries(1, "m^2", "annulus area A_B")
    va0: int = entries(1, "m^3", "piston-side volume V_A at home (mid-stroke)")
    vb0: int = entries(1, "m^3", "rod-side volume V_B at home")
    beta: int = entries(1, "Pa", "bulk modulus of the oil (without air)")
    air: int = entries(1, "1", "entrained air volume fraction at atmospheric pressure")
    ps: int = entries(1, "Pa", "supply pressure")
    pt: int = entries(1, "Pa", "tank pressure")
    prel: int = entries(1, "Pa", "relief setting")
    pvap: int = entries(1, "Pa", "vapour pressure")
    kv: int = entries(1, "m^3/(s sqrt(Pa))", "valve flow coefficient")
    pcr: int = entries(1, "Pa", "width p_cr of the laminar region of the orifice law")
    y0: int = entries(1, "1", "null-leakage opening of every valve land")
    pcrack: int = entries(1, "Pa", "cracking pressure of the load-holding check valves")
    vent: int = entries(1, "1", "1: a held cylinder's valve lines vented to tank (checks shut)")
    wv: int = entries(1, "rad/s", "spool natural frequency")
    zv: int = entries(1, "1", "spool damping ratio")
    cin: int = entries(1, "m^3/(s Pa)", "cross-piston leakage coefficient C_in")
    visc: int = entries(1, "N s/m", "viscous friction")
    coul: int = entries(1, "N", "Coulomb friction")
    strib: int = entries(1, "N", "Stribeck peak above Coulomb")
    vs: int = entries(1, "m/s", "Stribeck velocity")
    veps: int = entries(1, "m/s", "friction smoothing velocity")
    half: int = entries(1, "m", "half stroke")
    kes: int = entries(1, "N/m", "end-stop stiffness")
    ces: int = entries(1, "N s/m", "end-stop damping")
    mg: int = entries(1, "N", "payload weight m g")
    com: int = entries(3, "m", "centre of mass in the moving frame")
    im: int = entries(9, "kg m^2", "inertia about O in the moving frame, row-major")
    iminv: int = entries(9, "1/(kg m^2)", "its inverse, row-major")
    base: int = entries(12, "m", "base hinge points (4, 3), row-major")
    plat: int = entries(12, "m", "platform hinge points (4, 3), row-major")
    lhome: int = entries(4, "m", "leg lengths at the home pose")


CONSTANTS = Layout(ConstantFields)
C = CONSTANTS.at
N_CONSTANTS = CONSTANTS.size

#: Limits beyond which a run counts as blown up (with RK4 at a too-large step).
MAX_ANGLE_RAD = 1.2
MAX_RATE_RAD_S = 200.0
MAX_SPOOL_RATE = 1e5


class SimulationError(RuntimeError):
    """The integration produced NaN or left the physical range."""

    cycle: int = -1
    """The closed loop's control cycle it happened in (set by the loop), or -1."""


def pack_constants(cfg: PlantConfig) -> F64:
    """Flatten a PlantConfig into the constant vector the compiled kernels read."""
    c = cfg.cylinder
    im = cfg.payload.inertia_matrix
    return CONSTANTS.pack(
        aa=c.area_a_m2,
        ab=c.area_b_m2,
        va0=c.volume_a0_m3,
        vb0=c.volume_b0_m3,
        beta=c.bulk_modulus_pa,
        air=c.air_fraction,
        ps=c.supply_pressure_pa,
        pt=c.tank_pressure_pa,
        prel=c.relief_pressure_pa,
        pvap=c.vapour_pressure_pa,
        kv=c.valve_coefficient,
        pcr=c.laminar_drop_pa,
        y0=c.null_leak_opening,
        pcrack=c.check_cracking_pa,
        vent=1.0 if c.check_lines_vented else 0.0,
        wv=2.0 * math.pi * c.spool_frequency_hz,
        zv=c.spool_damping,
        cin=c.leakage_m3_per_s_pa,
        visc=c.viscous_n_s_per_m,
        coul=c.coulomb_n,
        strib=c.stribeck_peak_n,
        vs=c.stribeck_velocity_m_per_s,
        veps=c.friction_smoothing_m_per_s,
        half=c.stroke_m / 2.0,
        kes=c.end_stop_stiffness_n_per_m,
        ces=c.end_stop_damping_n_s_per_m,
        mg=cfg.payload.mass_kg * GRAVITY_M_PER_S2,
        com=cfg.payload.com_m,
        im=im,
        iminv=np.linalg.inv(im),
        base=cfg.geometry.base_points,
        plat=cfg.geometry.platform_points,
        lhome=leg_lengths(cfg.geometry, np.zeros(3)),
    )


# --------------------------------------------------------------------------
# Compiled derivative and integrator
# --------------------------------------------------------------------------


@njit(cache=True, fastmath=True)
def plant_derivatives_into(
    x: F64, u: F64, p: F64, base: F64, plat: F64, scratch: Scratch, dx: F64
) -> None:
    """dx = f(x, u) for the state and input layout of this module.

    ``p`` from :func:`pack_constants`; ``base``/``plat`` the hinge points
    (4, 3); ``scratch`` from :func:`plant.kinematics.make_scratch`.
    Nothing is allocated (this runs ~10^5 times per simulated second).
    """
    r, b, ln, un, jac, tg = scratch[0], scratch[2], scratch[3], scratch[4], scratch[5], scratch[8]
    derivatives_into(x, u, p, base, plat, r, b, ln, un, jac, tg, dx)


@njit(cache=True, fastmath=True, inline="always")
def derivatives_into(
    x: F64, u: F64, p: F64, base: F64, plat: F64, r: F64, b: F64, ln: F64, un: F64, jac: F64,
    tg: F64, dx: F64,
) -> None:  # fmt: skip
    """:func:`plant_derivatives_into` with the scratch arrays passed one by one.

    The integrator's hot path: taking arrays out of a tuple or slicing one
    costs an atomic reference-count update each (numba's NRT), which was
    40 % of a step.
    """
    wx, wy, wz = x[S.w], x[S.w + 1], x[S.w + 2]
    cps, sps = math.cos(x[S.q]), math.sin(x[S.q])
    cth, sth = math.cos(x[S.q + 1]), math.sin(x[S.q + 1])
    cph, sph = math.cos(x[S.q + 2]), math.sin(x[S.q + 2])
    rotation_from_trig_into(cps, sps, cth, sth, cph, sph, r)
    ik_into(base, plat, r, b, ln, un, jac)

    aa, ab = p[C.aa], p[C.ab]
    ps, pt, prel, pvap = p[C.ps], p[C.pt], p[C.prel], p[C.pvap]
    wv, zv = p[C.wv], p[C.zv]
    tx, ty, tz = u[U.tau], u[U.tau + 1], u[U.tau + 2]
    for i in range(4):
        xi = ln[i] - p[C.lhome + i]
        vi = jac[i, 0] * wx + jac[i, 1] * wy + jac[i, 2] * wz
        y = min(1.0, max(-1.0, x[S.y + i]))
        yd = x[S.yd + i]
        sa, sb = x[S.pa + i], x[S.pb + i]
        pa, pb = chamber_pressure(sa, pvap), chamber_pressure(sb, pvap)
        if u[U.hold + i] > 0.5:  # load-holding valves closed: check valves into the chambers
            if p[C.vent] > 0.5:  # the lines at tank behind them: they stay shut
                qa, qb = 0.0, 0.0
            else:
                qa, qb = held_valve_flows(y, pa, pb, ps, pt, p[C.kv], p[C.pcr], p[C.y0],
                                          p[C.pcrack])  # fmt: skip
        else:
            qa, qb = valve_flows(y, pa, pb, ps, pt, p[C.kv], p[C.pcr], p[C.y0])
        va = p[C.va0] + aa * xi
        vb = p[C.vb0] - ab * xi
        ql = p[C.cin] * (pa - pb)
        byp = min(1.0, max(0.0, u[U.bypass + i]))
        if byp > 0.0:
            qa -= p[C.kv] * byp * signed_sqrt(pa - pt, p[C.pcr])
            qb += p[C.kv] * byp * signed_sqrt(pb - pt, p[C.pcr])
        beta, air = p[C.beta], p[C.air]
        dpa = chamber_state_rate(sa, qa - aa * vi - ql, qa - ql, va, beta, air, pvap)
        dpb = chamber_state_rate(sb, -qb + ab * vi + ql, -qb + ql, vb, beta, air, pvap)
        # Ideal relief valve to tank; below the vapour pressure a void opens (no bound).
        if sa >= prel and dpa > 0.0:
            dpa = 0.0
        if sb >= prel and dpb > 0.0:
            dpb = 0.0
        cmd = min(1.0, max(-1.0, u[U.valve + i]))
        dx[S.y + i] = yd
        dx[S.yd + i] = wv * wv * (cmd - y) - 2.0 * zv * wv * yd
        dx[S.pa + i] = dpa
        dx[S.pb + i] = dpb
        f = (
            pa * aa
            - pb * ab
            - friction_force(vi, p[C.visc], p[C.coul], p[C.strib], p[C.vs], p[C.veps])
            + end_stop_force(xi, vi, p[C.half], p[C.kes], p[C.ces])
        )
        tx += jac[i, 0] * f
        ty += jac[i, 1] * f
        tz += jac[i, 2] * f

    gravity_torque_at_into(r, p, C.com, p[C.mg], tg)
    tx += tg[0]
    ty += tg[1]

    # omega in the moving frame, I^m omega_m, back to the fixed frame.
    wmx = r[0, 0] * wx + r[1, 0] * wy + r[2, 0] * wz
    wmy = r[0, 1] * wx + r[1, 1] * wy + r[2, 1] * wz
    wmz = r[0, 2] * wx + r[1, 2] * wy + r[2, 2] * wz
    hmx = p[C.im + 0] * wmx + p[C.im + 1] * wmy + p[C.im + 2] * wmz
    hmy = p[C.im + 3] * wmx + p[C.im + 4] * wmy + p[C.im + 5] * wmz
    hmz = p[C.im + 6] * wmx + p[C.im + 7] * wmy + p[C.im + 8] * wmz
    hx = r[0, 0] * hmx + r[0, 1] * hmy + r[0, 2] * hmz
    hy = r[1, 0] * hmx + r[1, 1] * hmy + r[1, 2] * hmz
    hz = r[2, 0] * hmx + r[2, 1] * hmy + r[2, 2] * hmz
    # Net torque minus gyroscopic term omega x (I_B omega).
    nx = tx - (wy * hz - wz * hy)
    ny = ty - (wz * hx - wx * hz)
    nz = tz - (wx * hy - wy * hx)
    # omegadot = R I^-1 R^T n
    nmx = r[0, 0] * nx + r[1, 0] * ny + r[2, 0] * nz
    nmy = r[0, 1] * nx + r[1, 1] * ny + r[2, 1] * nz
    nmz = r[0, 2] * nx + r[1, 2] * ny + r[2, 2] * nz
    amx = p[C.iminv + 0] * nmx + p[C.iminv + 1] * nmy + p[C.iminv + 2] * nmz
    amy = p[C.iminv + 3] * nmx + p[C.iminv + 4] * nmy + p[C.iminv + 5] * nmz
    amz = p[C.iminv + 6] * nmx + p[C.iminv + 7] * nmy + p[C.iminv + 8] * nmz
    dx[S.w] = r[0, 0] * amx + r[0, 1] * amy + r[0, 2] * amz
    dx[S.w + 1] = r[1, 0] * amx + r[1, 1] * amy + r[1, 2] * amz
    dx[S.w + 2] = r[2, 0] * amx + r[2, 1] * amy + r[2, 2] * amz

    # qdot = E(q)^-1 omega
    psid = (cph * wx + sph * wy) / cth
    dx[S.q] = psid
    dx[S.q + 1] = -sph * wx + cph * wy
    dx[S.q + 2] = wz + sth * psid


@njit(cache=True, inline="always")
def _project(x: F64, p: F64) -> None:
    for i in range(4):
        y = x[S.y + i]
        if y > 1.0:
            x[S.y + i] = 1.0
            if x[S.yd + i] > 0.0:
                x[S.yd + i] = 0.0
        elif y < -1.0:
            x[S.y + i] = -1.0
            if x[S.yd + i] < 0.0:
                x[S.yd + i] = 0.0
        for k in (S.pa + i, S.pb + i):
            x[k] = min(p[C.prel], x[k])


@njit(cache=True, inline="always")
def _check(x: F64) -> int:
    """Index of the first state that is NaN or out of range, or -1."""
    for k in range(N_STATES):
        v = x[k]
        if not math.isfinite(v):
            return k
        if k < S.w and abs(v) > MAX_ANGLE_RAD:
            return k
        if S.w <= k < S.y and abs(v) > MAX_RATE_RAD_S:
            return k
        if S.yd <= k < S.pa and abs(v) > MAX_SPOOL_RATE:
            return k
    return -1


# No reference counting (numba's NRT): it would count references atomically
# on every array passed to the inlined derivative, about half of a step. The
# integrator allocates nothing; compiling fails loudly if it ever does.
@njit(cache=True, _nrt=False)  # type: ignore[call-overload]
def rk4_advance(
    x: F64, u: F64, p: F64, base: F64, plat: F64, h: float, n_steps: int, work: F64,
    scratch: Scratch,
) -> tuple[int, int]:  # fmt: skip
    """Advance ``x`` in place by ``n_steps`` RK4 steps of ``h`` with input ``u`` held.

    ``work`` is (5, N_STATES); ``scratch`` from make_scratch(). Returns
    (-1, 0) on success, else (index of the bad state, step number); a
    non-finite input k is reported as index N_STATES + k at step 0.
    """
    for k in range(N_INPUTS):
        if not math.isfinite(u[k]):
            return N_STATES + k, 0
    k1, k2, k3, k4, xt = work[0], work[1], work[2], work[3], work[4]
    r, b, ln, un, jac, tg = scratch[0], scratch[2], scratch[3], scratch[4], scratch[5], scratch[8]
    for step in range(n_steps):
        derivatives_into(x, u, p, base, plat, r, b, ln, un, jac, tg, k1)
        for k in range(N_STATES):
            xt[k] = x[k] + 0.5 * h * k1[k]
        derivatives_into(xt, u, p, base, plat, r, b, ln, un, jac, tg, k2)
        for k in range(N_STATES):
            xt[k] = x[k] + 0.5 * h * k2[k]
        derivatives_into(xt, u, p, base, plat, r, b, ln, un, jac, tg, k3)
        for k in range(N_STATES):
            xt[k] = x[k] + h * k3[k]
        derivatives_into(xt, u, p, base, plat, r, b, ln, un, jac, tg, k4)
        for k in range(N_STATES):
            x[k] += h / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
        _project(x, p)
        bad = _check(x)
        if bad >= 0:
            return bad, step + 1
    return -1, 0


@njit(cache=True)
def rk4_simulate(
    x0: F64, inputs: F64, p: F64, base: F64, plat: F64, h: float, steps_per_sample: int,
    states: F64, work: F64, scratch: Scratch,
) -> tuple[int, int]:  # fmt: skip
    """Run a whole input sequence (M, 15), each row held for ``steps_per_sample``
    steps; writes the state at every sample boundary into ``states`` (M + 1, 22)."""
    x = states[0]
    x[:] = x0
    for m in range(inputs.shape[0]):
        states[m + 1] = states[m]
        bad, step = rk4_advance(
            states[m + 1], inputs[m], p, base, plat, h, steps_per_sample, work, scratch
        )
        if bad >= 0:
            return bad, m * steps_per_sample + step
    return -1, 0


@njit(cache=True)
def _leg_motion_into(x: F64, base: F64, plat: F64, home: F64, scratch: Scratch, out: F64) -> None:
    r, b, ln, un, jac = scratch[0], scratch[2], scratch[3], scratch[4], scratch[5]
    rotation_into(x[S.q], x[S.q + 1], x[S.q + 2], r)
    ik_into(base, plat, r, b, ln, un, jac)
    for i in range(4):
        out[LG.position + i] = ln[i] - home[i]
        out[LG.velocity + i] = jac[i, 0] * x[S.w] + jac[i, 1] * x[S.w + 1] + jac[i, 2] * x[S.w + 2]


def chamber_pressures(x: F64, vapour_pressure_pa: float) -> F64:
    """Absolute chamber pressures (..., 8) = p_A 1-4, p_B 1-4, Pa, of states
    ``x`` (..., 22): the pressure states with a void's held at the vapour
    pressure (plant.hydraulics.chamber_pressure)."""
    return np.maximum(np.asarray(x)[..., S.pa : S.pb + 4], vapour_pressure_pa)


# --------------------------------------------------------------------------
# Python-facing plant
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantOutputs:
    """True plant quantities derived from a state (for reference and logging)."""

    q: F64
    """Platform angles (3,), rad."""
    omega: F64
    """Angular velocity in the fixed frame (3,), rad/s."""
    piston_position: F64
    """x_i = l_i - l_i(home), (4,), m."""
    piston_velocity: F64
    """xdot_i, (4,), m/s."""
    p_a: F64
    p_b: F64
    spool: F64
    force: F64
    """Hydraulic force p_A A_A - p_B A_B of each cylinder (4,), N (before friction)."""


@dataclass(frozen=True)
class SensorReadings:
    """What the drives measure (docs/model.md §4)."""

    piston_position: F64
    """(4,), m, quantised to the transducer resolution."""
    p_a: F64
    """(4,), Pa."""
    p_b: F64
    spool: F64
    """(4,), normalised."""


def _check_shapes(x: Any, u: Any) -> None:
    """The kernels read x and u unchecked: a short input would be read past its end."""
    if np.shape(x) != (N_STATES,) or np.shape(u) != (N_INPUTS,):
        raise ValueError(
            f"state must be ({N_STATES},) and input ({N_INPUTS},) ({', '.join(INPUT_NAMES)}), "
            f"got {np.shape(x)} and {np.shape(u)}"
        )


class Plant:
    """The 4-SPS/S platform with four servo-hydraulic cylinders.

    Holds parameters only; the state is a plain (22,) array the caller owns.
    """

    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __init__(self, config: PlantConfig | None = None) -> None:
        self.config = config or PlantConfig()
        self.constants = pack_constants(self.config)
        self.step_s = self.config.simulation.step_s
        self._base = np.ascontiguousarray(self.config.geometry.base_points)
        self._plat = np.ascontiguousarray(self.config.geometry.platform_points)
        self._work = np.zeros((5, N_STATES))
        self._scratch = make_scratch()
        self._home_lengths = self.constants[C.lhome : C.lhome + 4].copy()
        self._sensor_params = pack_sensor_params(
            self.config.sensors, self.config.cylinder.vapour_pressure_pa
        )

    # -- dynamics ---------------------------------------------------------
    def derivatives(self, t: float, x: F64, u: F64) -> F64:
        """f(t, x, u): state derivative (22,) for state (22,) and input (15,)."""
        del t  # autonomous
        _check_shapes(x, u)
        dx = np.empty(N_STATES)
        plant_derivatives_into(
            np.ascontiguousarray(x, dtype=np.float64),
            np.ascontiguousarray(u, dtype=np.float64),
            self.constants,
            self._base,
            self._plat,
            self._scratch,
            dx,
        )
        return dx

    def advance(self, x: F64, u: F64, duration_s: float, t0_s: float = 0.0) -> F64:
        """State after ``duration_s`` with input ``u`` held (a new array).

        ``duration_s`` is rounded to a whole number of steps; ``t0_s`` only
        serves the error message.
        """
        _check_shapes(x, u)
        n = int(round(duration_s / self.step_s))
        out = np.array(x, dtype=np.float64)
        bad, step = rk4_advance(
            out, np.asarray(u, dtype=np.float64), self.constants, self._base, self._plat,
            self.step_s, n, self._work, self._scratch,
        )  # fmt: skip
        if bad >= 0:
            self._raise(bad, t0_s + step * self.step_s, out)
        return out

    def advance_in_place(self, x: F64, u: F64, n_steps: int, t0_s: float = 0.0) -> None:
        """Advance ``x`` in place by ``n_steps`` fixed steps (the closed loop's hot path)."""
        bad, step = rk4_advance(
            x, u, self.constants, self._base, self._plat, self.step_s, n_steps, self._work,
            self._scratch,
        )  # fmt: skip
        if bad >= 0:
            self._raise(bad, t0_s + step * self.step_s, x)

    def simulate(self, x0: F64, inputs: F64, sample_s: float) -> tuple[F64, F64]:
        """Open-loop run with inputs (M, 15) held for ``sample_s`` each.

        Returns times (M + 1,) and states (M + 1, 22) at the sample boundaries.
        """
        u = np.ascontiguousarray(inputs, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != N_INPUTS:
            raise ValueError(f"inputs must have shape (M, {N_INPUTS}), got {u.shape}")
        steps = int(round(sample_s / self.step_s))
        if steps < 1 or abs(steps * self.step_s - sample_s) > 1e-9 * sample_s:
            raise ValueError(
                f"sample period {sample_s} s must be a whole multiple of the step {self.step_s} s"
            )
        states = np.empty((u.shape[0] + 1, N_STATES))
        bad, step = rk4_simulate(
            np.asarray(x0, dtype=np.float64), u, self.constants, self._base, self._plat,
            self.step_s, steps, states, self._work, self._scratch,
        )  # fmt: skip
        if bad >= N_STATES:  # input row at the start of the failing sample
            bad_row = int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])
            self._raise(bad, bad_row * sample_s, states[0])
        if bad >= 0:
            m = (step - 1) // steps
            self._raise(bad, step * self.step_s, states[m + 1])
        times = sample_s * np.arange(u.shape[0] + 1)
        return times, states

    def _raise(self, index: int, t: float, x: F64) -> None:
        if index >= N_STATES:
            raise SimulationError(
                f"input {INPUT_NAMES[index - N_STATES]} is not finite at t = {t:.6f} s "
                "(check the controller output or the input samples)"
            )
        name = STATE_NAMES[index]
        raise SimulationError(
            f"simulation diverged at t = {t:.6f} s: state {name} = {float(x[index]):.6g} "
            f"(NaN or beyond its physical range). Likely cause: the integration step "
            f"{self.step_s:g} s is too large for the stiffest dynamics (spool "
            f"{self.config.cylinder.spool_frequency_hz:g} Hz, end stops, pressure dynamics); "
            "reduce [simulation] step_s."
        )

    # -- states and outputs ----------------------------------------------
    def equilibrium(self, q: F64 | None = None, leg_forces_n: F64 | None = None) -> F64:
        """State at rest at pose ``q`` with the valves (nearly) centred and chamber
        pressures that hold the payload.

        The leg forces default to the minimum-norm solution of J^T f =
        -tau_gravity (no internal preload); pressures follow
        :meth:`CylinderParams.holding_point`. With internal or null leakage
        the spool sits at the small opening (a few 1e-3) whose land flows
        replace the leaks; hold the state with :meth:`holding_command`.
        """
        from plant.kinematics import jacobian, rotation_matrix
        from plant.rigid_body import gravity_torque

        cyl = self.config.cylinder
        q = np.zeros(3) if q is None else np.asarray(q, dtype=np.float64)
        if leg_forces_n is None:
            jac = jacobian(self.config.geometry, q)
            tau_g = gravity_torque(self.config.payload, rotation_matrix(q))
            leg_forces_n = np.linalg.pinv(jac.T) @ (-tau_g)
        x = np.zeros(N_STATES)
        x[S.q : S.q + 3] = q
        for i, f in enumerate(np.asarray(leg_forces_n, dtype=np.float64)):
            x[S.pa + i], x[S.pb + i], x[S.y + i] = cyl.holding_point(float(f))
        return x

    @staticmethod
    def holding_command(x: F64) -> F64:
        """Input (15,) that holds an equilibrium state: valve commands = spool positions."""
        u = np.zeros(N_INPUTS)
        u[U.valve : U.valve + 4] = x[S.y : S.y + 4]
        return u

    def outputs(self, x: F64) -> PlantOutputs:
        legs = np.empty(LEGS.size)
        self.leg_motion_into(x, legs)
        c = self.config.cylinder
        p = chamber_pressures(x, c.vapour_pressure_pa)
        return PlantOutputs(
            q=x[S.q : S.q + 3].copy(),
            omega=x[S.w : S.w + 3].copy(),
            piston_position=legs[LEGS.slice("position")],
            piston_velocity=legs[LEGS.slice("velocity")],
            p_a=p[0:4],
            p_b=p[4:8],
            spool=x[S.y : S.y + 4].copy(),
            force=p[0:4] * c.area_a_m2 - p[4:8] * c.area_b_m2,
        )

    def kernel_args(self, steps_per_cycle: int) -> tuple[Any, ...]:
        """What a compiled caller passes to the step kernels (engine.compiled_loop):
        constants, hinge points, home lengths, sensor parameters, step, steps per
        cycle, RK4 work arrays and kinematics scratch."""
        return (
            self.constants, self._base, self._plat, self._home_lengths, self._sensor_params,
            self.step_s, steps_per_cycle, self._work, self._scratch,
        )  # fmt: skip

    def leg_motion_into(self, x: F64, out: F64) -> None:
        """True piston positions (4, m) and velocities (4, m/s) into ``out``
        (LEGS.size,), layout plant.state.LEGS."""
        _leg_motion_into(x, self._base, self._plat, self._home_lengths, self._scratch, out)

    def sensor_rng(self, seed: int | None = None) -> np.random.Generator:
        """The seeded noise source of the sensors (seed from [simulation] by default)."""
        return np.random.default_rng(self.config.simulation.seed if seed is None else seed)

    def sensor_noise(self, seed: int, n_samples: int) -> F64:
        """Standard-normal variates for ``n_samples`` measurements (n, N_NOISE),
        drawn up front from the seeded generator so that a run's noise does not
        depend on what else consumes random numbers."""
        return self.sensor_rng(seed).standard_normal((n_samples, N_NOISE))

    def measure(self, x: F64, rng: np.random.Generator) -> SensorReadings:
        """Sensor readings at state ``x``; draws N_NOISE normal variates from ``rng``."""
        out = np.empty(N_MEASUREMENTS)
        self.measure_into(x, rng.standard_normal(N_NOISE), out)
        return SensorReadings(
            out[MEAS.x : MEAS.x + 4], out[MEAS.pa : MEAS.pa + 4], out[MEAS.pb : MEAS.pb + 4],
            out[MEAS.spool : MEAS.spool + 4],
        )  # fmt: skip

    def measure_into(self, x: F64, noise: F64, out: F64) -> None:
        """Readings (16,) = positions, p_A, p_B, spool into ``out`` from given
        standard-normal ``noise`` (N_NOISE,) (the closed loop's hot path)."""
        measure_into(
            x, self._base, self._plat, self._home_lengths, self._sensor_params, noise,
            self._scratch, out,
        )  # fmt: skip
