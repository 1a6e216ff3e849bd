"""Variable-structure (sliding-mode) controller, docs/model.md §5 / paper Fig. 2.

Per cycle, from the drives' sensors only:

1. q by forward kinematics, qdot by a filtered derivative (estimator);
2. e = q - q_d, s = edot + Lambda e + Lambda_I int e (an integral sliding
   surface: a steady disturbance torque leaves no offset, the switching and
   reaching law stay those of a sliding-mode design);
3. tau* = M(q) (qddot_d - Lambda edot - Lambda_I e) + h(q, qdot) - K sat(s / Phi) - K_d s
   with M = E^T I_B E and h = E^T (I_B Edot qdot + omega x I_B omega - tau_g)
   from the controller's nominal model (generalised forces conjugate to q);
4. leg forces with (J E)^T f = tau* and the internal preload (allocation);
5. spool commands from the inner force loop (on the chamber pressures
   carried over a sensor latency, controller.pressure_prediction);
6. structure switching: a lost or faulted drive is dropped and the
   allocation continues on three legs when they control all three axes
   (any one of legs 1-3); a passive leg 4 leaves yaw without a moment arm:
   legs 1-3 track roll and pitch and hold yaw by a common tension (its
   restoring moment, controller.allocation.allocate_tension_into);
   otherwise (two drives) the controller latches a safe hold: every healthy
   valve is centred, which locks the cylinders on their oil columns.

The cycle is one compiled function; the Python class only holds gains.
Steps 1, 4-6 and the reference a structure can follow are the framework the
task-space PD shares (controller.structure); this module is the sliding law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from controller.base import MEAS, MODE_HOLD, REF, CompiledController, D
from controller.estimator import E_SIZE, E, derivative_filter_coefficient
from controller.force_loop import nominal_friction_n
from controller.nominal import M
from controller.pressure_prediction import (
    PREDICTOR_SIZE,
    predict_pressures_into,
    prediction_cycles,
    prediction_steps,
    record_commands,
)
from controller.sliding_laws import reaching_term, super_twisting_step
from controller.structure import (
    HOLD,
    RETURN,
    ForceLoopGains,
    allocate_and_drive,
    integrate_conditionally,
    nominal_dynamics_into,
    observe_into,
    saturated,
    structure_reference,
)
from plant.config import ParameterError, require_non_negative, require_positive
from plant.layout import Layout, entries
from plant.ranges import Range, check_ranges
from plant.types import F64

Vec3 = tuple[float, float, float]


class GainFields(NamedTuple):
    """The VSC's packed gains (see pack_gains), per axis where 3."""

    lambda_: int = entries(3, "1/s", "sliding-surface slope Lambda")
    k: int = entries(3, "N m", "switching gain K")
    phi: int = entries(3, "rad/s", "boundary layer Phi")
    kd: int = entries(3, "N m s/rad", "damping K_d")
    preload: int = entries(1, "N", "internal preload of the allocation")
    kf: int = entries(1, "1/N", "force-loop gain (spool command per N)")
    kff: int = entries(1, "1", "weight of the load-flow feed-forward")
    filter_a: int = entries(1, "1", "derivative filter coefficient exp(-2 pi f_c T)")
    period: int = entries(1, "s", "control period T")
    lambda_i: int = entries(3, "1/s^2", "integral sliding-surface gain Lambda_I")
    ilim: int = entries(1, "rad s", "hard bound on |int e|")
    kff_ref: int = entries(1, "1", "reference share of the feed-forward's velocity")
    friction_ff: int = entries(1, "1", "weight of the friction feed-forward")
    obs_a: int = entries(1, "1", "disturbance observer's Q filter coefficient (1: off)")
    obs_gain: int = entries(1, "1", "share of the observed disturbance compensated")
    acc_ff: int = entries(1, "1", "weight of the model term M w")
    latency: int = entries(1, "s", "latency the estimate is predicted over")
    st_k1: int = entries(3, "N m (rad/s)^-1/2", "super-twisting k1 (controller.sliding_laws)")
    st_k2: int = entries(3, "N m/s", "super-twisting k2")
    st_eps: int = entries(1, "rad/s", "super-twisting linear layer eps")
    st_vmax: int = entries(3, "N m", "bound on the magnitude of the super-twisting integrator v")
    rl_k: int = entries(3, "N m", "reaching-term gain outside the layer (controller.sliding_laws)")
    rl_in: int = entries(1, "rad/s", "inner edge of the reaching layer")
    rl_out: int = entries(1, "rad/s", "outer edge of the reaching layer")
    pp_cycles: int = entries(
        1, "cycles", "periods the force loops' chamber pressures are predicted over (0: off)"
    )
    pp_steps: int = entries(1, "", "RK4 steps per period of that prediction")


GAINS = Layout(GainFields)
G = GAINS.at
N_GAINS = GAINS.size


class ObserverFields(NamedTuple):
    """The disturbance observer's state (see observe_disturbance)."""

    d: int = entries(3, "N m", "estimated disturbance d_hat")
    tf: int = entries(3, "N m", "filtered F (tau_l - h)")
    qdot_prev: int = entries(3, "rad/s", "the last cycle's qdot")
    init: int = entries(1, "", "1.0 once initialised")


OBSERVER = Layout(ObserverFields)
OB = OBSERVER.at
OBS_SIZE = OBSERVER.size


class StateFields(NamedTuple):
    """The VSC's state vector."""

    est: int = entries(E_SIZE, "", "the estimator's (controller.estimator.ESTIMATE)")
    mode: int = entries(1, "", "structure mode (MODE_*)")
    hold: int = entries(HOLD.size, "", "hold pose and rejoin blend (HOLD)")
    int_: int = entries(3, "rad s", "integral of e")
    return_: int = entries(RETURN.size, "", "reference return (RETURN)")
    sat: int = entries(1, "", "1.0 if the last cycle saturated (anti-windup)")
    dob: int = entries(OBS_SIZE, "", "disturbance observer (OBSERVER)")
    st: int = entries(3, "N m", "super-twisting integrator v")
    pp: int = entries(PREDICTOR_SIZE, "", "pressure predictor (controller.pressure_prediction)")


STATE = Layout(StateFields)
CS = STATE.at
N_CSTATE = STATE.size


@dataclass(frozen=True)
class VscGains:
    """Sliding-mode gains per axis (psi, theta, phi)."""

    lambda_per_s: Vec3 = (60.0, 60.0, 60.0)
    """Sliding-surface slope Lambda (1/s)."""
    switching_nm: Vec3 = (2400.0, 2400.0, 2000.0)
    """K, sized from the model-uncertainty bound (payload, friction), N m."""
    boundary_layer_rad_s: Vec3 = (0.2, 0.2, 0.2)
    """Phi: width of the boundary layer against chattering, rad/s. With K
    it sets the slope K / Phi inside the layer (12000/12000/10000 N m s/rad,
    as with the former 600/600/500 N m and 0.05 rad/s); the wider layer keeps
    s inside it at 2 Hz, where the former one saturated and lost gain."""
    damping_nm_s: Vec3 = (13000.0, 13000.0, 7800.0)
    """K_d, N m s/rad. Re-derived for the loop's cycle of computation delay
    (the CAN loop's latency, the default scenario's): the former
    20000/20000/12000 put the mismatch machine (examples/eval_mismatch.toml)
    in a limit cycle (1.48 %, chattering 3e-2); the loop's derivative gain is
    K_d + K / Phi + M Lambda (the model term), and 0.65 of the former K_d
    keeps it out of the cycle, the lost gain restored at low frequency by
    Lambda_I (see the README's study)."""
    integral_per_s2: Vec3 = (3000.0, 3000.0, 3000.0)
    """Lambda_I of the integral sliding surface s = edot + Lambda e + Lambda_I int e:
    a steady disturbance leaves no offset (0 gives the classical surface). On
    the surface e'' + Lambda e' + Lambda_I e = 0: the default's poles are
    -30 +- 45.8j 1/s (damping 0.55; Lambda^2 / 4 = 900, the former default,
    is the critically damped one). The larger Lambda_I buys back the low-frequency
    gain the smaller K_d gives up (with 0.7 of the former K_d, 3500 puts the
    mismatch machine in its limit cycle again)."""
    integral_limit_rad_s: float = 5e-3
    """A hard bound on |int e|, rad s (a last resort, not the anti-windup:
    at the default gains it stands for Lambda_I lim (K_d + K / Phi) = 375
    kN m, beyond what the legs can push, so it never caps rejection). The
    anti-windup is conditional integration: while the last cycle saturated
    (the allocation clipped a leg force or a valve command reached +-1),
    the integral only moves towards zero."""
    derivative_cutoff_hz: float = 60.0
    """Cut-off of the filtered derivative that estimates qdot."""
    observer_cutoff_hz: float = 0.0
    """Bandwidth of the disturbance (torque) observer's Q filter, Hz; 0 turns
    the observer off (see :func:`observe_disturbance`)."""
    observer_gain: float = 1.0
    """Share of the observed disturbance subtracted from tau* (1: all of it)."""
    acceleration_feedforward: float = 1.0
    """Weight of the model term M(q) (qddot_d - Lambda edot - Lambda_I e) in
    tau*. 0 leaves tau* = h - K sat(s / Phi) - K_d s: with K = 0 a PD + I on
    the nominal model's h (the ablation's linear core, bench/controllers.py)."""
    latency_compensation_s: float = 0.0
    """The latency L the controller predicts over, s: the law uses
    q + L qdot + L^2 qddot_d / 2 and qdot + L qddot_d, and (with
    ``pressure_prediction``) the force loops close on the chamber pressures
    carried over round(L / T) periods with the commands sent in them
    (controller.pressure_prediction). Set it to ``[plant.sensors] latency_s``
    of the machine, with or without the loop's cycle of computation delay
    (bench/latency.py: adding that cycle aims the pose a cycle ahead of the
    reference row, 10.5 x the error); 0: no prediction."""
    pressure_prediction: bool = True
    """With ``latency_compensation_s`` > 0, predict the force loops' chamber
    pressures over it too; False: the pose estimate only."""
    super_twisting_k1: Vec3 = (0.0, 0.0, 0.0)
    """k1 of the super-twisting term -k1 |s|^(1/2) sign(s) + v added to tau*,
    N m (rad/s)^-1/2 (controller.sliding_laws; 0 with k2 = 0: off)."""
    super_twisting_k2: Vec3 = (0.0, 0.0, 0.0)
    """k2 of the super-twisting integrator vdot = -k2 sign(s), N m/s."""
    super_twisting_layer_rad_s: float = 1e-3
    """eps: sign and |s|^(1/2) sign are linear inside |s| < eps (rad/s), so
    the law's slope at s = 0 is k1 / sqrt(eps) and its integrator's k2 / eps."""
    super_twisting_limit_nm: Vec3 = (8000.0, 8000.0, 8000.0)
    """Bound on |v|, N m: the disturbance torque the integrator is sized for."""
    reaching_nm: Vec3 = (0.0, 0.0, 0.0)
    """Gain of the reaching term -k sign(s) w(|s|) that acts only outside the
    layer |s| <= ``reaching_inner_rad_s`` (full beyond ``reaching_outer_rad_s``),
    N m; 0: off (controller.sliding_laws.reaching_term)."""
    reaching_inner_rad_s: float = 0.05
    """Where the reaching term starts, rad/s (its slope at s = 0 is 0)."""
    reaching_outer_rad_s: float = 0.1
    """Where the reaching term reaches its full gain, rad/s (> inner)."""
    force_loop: ForceLoopGains = field(default_factory=ForceLoopGains)

    RANGES: ClassVar[dict[str, Range]] = {
        "reaching_nm": Range(0.0, 1e6, "N m", "reaching gain"),
        "reaching_inner_rad_s": Range(0.0, 10.0, "rad/s", "inner edge of the reaching layer"),
        "reaching_outer_rad_s": Range(1e-6, 10.0, "rad/s", "outer edge of the reaching layer"),
        "super_twisting_k1": Range(0.0, 1e7, "N m (rad/s)^-1/2", "super-twisting k1"),
        "super_twisting_k2": Range(0.0, 1e9, "N m/s", "super-twisting k2"),
        "super_twisting_layer_rad_s": Range(1e-9, 10.0, "rad/s", "linear layer of sign"),
        "super_twisting_limit_nm": Range(0.0, 1e6, "N m", "bound on the integrator"),
        "observer_cutoff_hz": Range(0.0, 500.0, "Hz", "below the Nyquist rate"),
        "observer_gain": Range(0.0, 1.0, "", "share of the observed disturbance compensated"),
        "acceleration_feedforward": Range(0.0, 2.0, "", "weight of the model term M w"),
        "latency_compensation_s": Range(0.0, 0.1, "s", "sensor latency of a servo loop"),
        "lambda_per_s": Range(0.01, 1e4, "1/s", "sliding-surface slope below the sampling rate"),
        "switching_nm": Range(0.0, 1e7, "N m", "switching gain"),
        "boundary_layer_rad_s": Range(1e-6, 100.0, "rad/s", "boundary layer width"),
        "damping_nm_s": Range(0.0, 1e8, "N m s/rad", "linear damping"),
        "integral_per_s2": Range(0.0, 1e6, "1/s^2", "integral sliding-surface gain"),
        "integral_limit_rad_s": Range(0.0, 1.0, "rad s", "integral anti-windup bound"),
        "derivative_cutoff_hz": Range(
            0.1, 5000.0, "Hz", "below the Nyquist rate of the fastest controller"
        ),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        for name in ("lambda_per_s", "boundary_layer_rad_s"):
            for i, v in enumerate(getattr(self, name)):
                require_positive(f"{name}[{i}]", v)
        for name in ("switching_nm", "damping_nm_s", "integral_per_s2"):
            for i, v in enumerate(getattr(self, name)):
                require_non_negative(f"{name}[{i}]", v)
        require_positive("derivative_cutoff_hz", self.derivative_cutoff_hz)
        if self.reaching_outer_rad_s <= self.reaching_inner_rad_s:
            raise ParameterError("reaching_outer_rad_s", "must be above reaching_inner_rad_s")


def pack_gains(g: VscGains, period_s: float) -> F64:
    return GAINS.pack(
        lambda_=g.lambda_per_s,
        k=g.switching_nm,
        phi=g.boundary_layer_rad_s,
        kd=g.damping_nm_s,
        preload=g.force_loop.preload_n,
        kf=g.force_loop.gain_per_kn / 1000.0,
        kff=g.force_loop.feedforward,
        filter_a=derivative_filter_coefficient(g.derivative_cutoff_hz, period_s),
        period=period_s,
        lambda_i=g.integral_per_s2,
        ilim=g.integral_limit_rad_s,
        kff_ref=g.force_loop.feedforward_reference,
        friction_ff=g.force_loop.friction_feedforward,
        obs_a=observer_coefficient(g.observer_cutoff_hz, period_s),
        obs_gain=g.observer_gain if g.observer_cutoff_hz > 0.0 else 0.0,
        acc_ff=g.acceleration_feedforward,
        latency=g.latency_compensation_s,
        st_k1=g.super_twisting_k1,
        st_k2=g.super_twisting_k2,
        st_eps=g.super_twisting_layer_rad_s,
        st_vmax=g.super_twisting_limit_nm,
        rl_k=g.reaching_nm,
        rl_in=g.reaching_inner_rad_s,
        rl_out=g.reaching_outer_rad_s,
        pp_cycles=(
            prediction_cycles(g.latency_compensation_s, period_s) if g.pressure_prediction else 0
        ),
        pp_steps=prediction_steps(period_s),
    )


def observer_coefficient(cutoff_hz: float, period_s: float) -> float:
    """a = exp(-2 pi f_c T) of the observer's first-order Q filter (1.0: off)."""
    return math.exp(-2.0 * math.pi * cutoff_hz * period_s) if cutoff_hz > 0.0 else 1.0


@njit(cache=True)
def observe_disturbance(
    state: F64, index: int, m: F64, h: F64, je: F64, qdot: F64, qdot_ref: F64, meas: F64,
    health: F64, mode: int, model: F64, filter_a: float, q_a: float, friction_ff: float,
    period_s: float,
) -> None:  # fmt: skip
    """Disturbance (torque) observer from the measured leg forces.

    The legs' generalised force tau_l = (J E)^T (f_meas - w F_nom(v_ref)),
    f_meas = p_A A_A - p_B A_B, w the friction feed-forward's weight on a
    commanded leg (0 otherwise), is what the nominal model says moves the
    platform: M qddot + h = tau_l + d. The observer's estimate of d is

        d_hat = Q [ M (qdot_k - qdot_{k-1}) / T - F (tau_l - h) ],

    with F the estimator's derivative filter (so the force term has the
    velocity's lag) and Q a first-order low-pass (``q_a``). d gathers what the
    nominal model misses: torque steps, payload and friction error. State at
    ``index``: d_hat (3), F (tau_l - h) (3), the last qdot (3), initialised.
    """
    d_i, tf_i, qp_i, init_i = index + OB.d, index + OB.tf, index + OB.qdot_prev, index + OB.init
    tl0 = tl1 = tl2 = 0.0
    for i in range(4):
        f = meas[MEAS.pa + i] * model[M.aa] - meas[MEAS.pb + i] * model[M.ab]
        if mode != MODE_HOLD and health[i] > 0.0 and friction_ff != 0.0:
            v_ref = je[i, 0] * qdot_ref[0] + je[i, 1] * qdot_ref[1] + je[i, 2] * qdot_ref[2]
            f -= friction_ff * nominal_friction_n(v_ref, model)
        tl0 += je[i, 0] * f
        tl1 += je[i, 1] * f
        tl2 += je[i, 2] * f
    tl = (tl0 - h[0], tl1 - h[1], tl2 - h[2])
    if state[init_i] == 0.0:
        for k in range(3):
            state[tf_i + k] = tl[k]
            state[qp_i + k] = qdot[k]
            state[d_i + k] = 0.0
        state[init_i] = 1.0
        return
    acc = np.empty(3)
    for k in range(3):
        state[tf_i + k] = filter_a * state[tf_i + k] + (1.0 - filter_a) * tl[k]
        acc[k] = (qdot[k] - state[qp_i + k]) / period_s
        state[qp_i + k] = qdot[k]
    for k in range(3):
        raw = m[k, 0] * acc[0] + m[k, 1] * acc[1] + m[k, 2] * acc[2] - state[tf_i + k]
        state[d_i + k] = q_a * state[d_i + k] + (1.0 - q_a) * raw


@njit(cache=True)
def predict(state: F64, ref: F64, latency_s: float) -> tuple[F64, F64]:
    """The estimate (q, qdot) carried over the sensor latency ``latency_s``
    with the reference's acceleration (copies; the estimator's own state stays
    as measured)."""
    q = state[E.q : E.q + 3].copy()
    qdot = state[E.qdot : E.qdot + 3].copy()
    if latency_s > 0.0:
        for k in range(3):
            a = ref[REF.qdd + k]
            q[k] += latency_s * qdot[k] + 0.5 * latency_s * latency_s * a
            qdot[k] += latency_s * a
    return q, qdot


@njit(cache=True)
def vsc_cycle(
    state: F64,
    meas: F64,
    ref: F64,
    health: F64,
    model: F64,
    base: F64,
    plat: F64,
    gains: F64,
    scratch: tuple[F64, F64, F64, F64, F64, F64, F64, F64, F64, F64],
    u_out: F64,
    diag: F64,
) -> None:
    """One VSC cycle; see the module docstring. Writes ``u_out`` (4) and ``diag``."""
    r, e, b, ln, un, jac, je, w33, w3, w3b = scratch
    mode = observe_into(
        state, meas, health, model, base, plat, gains[G.period], gains[G.filter_a], scratch,
        CS.mode, CS.hold,
    )  # fmt: skip
    ref = structure_reference(ref, health, meas, model, base, plat, mode, state, CS.return_,
                              gains[G.period])  # fmt: skip
    q, qdot = predict(state, ref, gains[G.latency])

    err = np.empty(3)
    s = np.empty(3)
    tau = np.zeros(3)
    m = np.empty((3, 3))
    h = np.empty(3)
    nominal_dynamics_into(q, qdot, model, r, e, m, h)
    lim = gains[G.ilim]
    for k in range(3):
        err[k] = q[k] - ref[REF.q + k]
        edot = qdot[k] - ref[REF.qd + k]
        if mode != MODE_HOLD:
            state[CS.int_ + k] = integrate_conditionally(
                state[CS.int_ + k], err[k], gains[G.period], lim, state[CS.sat] != 0.0
            )
        s[k] = edot + gains[G.lambda_ + k] * err[k] + gains[G.lambda_i + k] * state[CS.int_ + k]
        w3[k] = ref[REF.qdd + k] - gains[G.lambda_ + k] * edot - gains[G.lambda_i + k] * err[k]
    obs = gains[G.obs_gain]
    if obs > 0.0:
        observe_disturbance(
            state, CS.dob, m, h, je, qdot, ref[REF.qd : REF.qd + 3], meas, health, mode, model,
            gains[G.filter_a], gains[G.obs_a], gains[G.friction_ff], gains[G.period],
        )  # fmt: skip
    for k in range(3):
        sat = s[k] / gains[G.phi + k]
        sat = min(1.0, max(-1.0, sat))
        tau[k] = (
            gains[G.acc_ff] * (m[k, 0] * w3[0] + m[k, 1] * w3[1] + m[k, 2] * w3[2]) + h[k]
            - gains[G.k + k] * sat - gains[G.kd + k] * s[k] - obs * state[CS.dob + k]
        )  # fmt: skip
        if mode != MODE_HOLD and (gains[G.st_k1 + k] > 0.0 or gains[G.st_k2 + k] > 0.0):
            u_st, state[CS.st + k] = super_twisting_step(
                s[k], state[CS.st + k], gains[G.st_k1 + k], gains[G.st_k2 + k], gains[G.st_eps],
                gains[G.period], gains[G.st_vmax + k], state[CS.sat] != 0.0,
            )  # fmt: skip
            tau[k] += u_st
        if gains[G.rl_k + k] > 0.0:
            tau[k] += reaching_term(s[k], gains[G.rl_k + k], gains[G.rl_in], gains[G.rl_out])

    # The chamber pressures the force loops close on: the readings, or with a
    # latency predicted their value now (controller.pressure_prediction).
    n_pred, pred_steps = int(gains[G.pp_cycles]), int(gains[G.pp_steps])
    pressures = np.empty(8)
    if n_pred > 0:
        predict_pressures_into(
            state, CS.pp, n_pred, pred_steps, gains[G.period], meas, health, je,
            state[E.qdot : E.qdot + 3], ref[REF.qdd : REF.qdd + 3], model, pressures,
        )  # fmt: skip
    else:
        for i in range(4):
            pressures[i], pressures[4 + i] = meas[MEAS.pa + i], meas[MEAS.pb + i]
    mode = allocate_and_drive(
        state, CS.mode, CS.hold, mode, je, health, tau, qdot, ref[REF.qd : REF.qd + 3], meas,
        pressures, model, gains[G.preload], gains[G.kf], gains[G.kff], gains[G.kff_ref], w33,
        w3b, u_out, diag, gains[G.period], gains[G.friction_ff],
    )  # fmt: skip
    if n_pred > 0:
        record_commands(state, CS.pp, n_pred, pred_steps, gains[G.period], u_out, model)
    state[CS.sat] = saturated(diag)
    for k in range(3):
        diag[D.q + k] = q[k]
        diag[D.qdot + k] = qdot[k]
        diag[D.s + k] = s[k]
        diag[D.tau + k] = tau[k]
        diag[D.e + k] = err[k]
    diag[D.residual] = state[E.residual]


class VariableStructureController(CompiledController):
    """The paper's VSC with redundant force allocation and inner force loops."""

    name = "vsc"
    state_size = N_CSTATE
    return_index = CS.return_
    default_gains = VscGains
    cycle = staticmethod(vsc_cycle)
    gains: VscGains

    def pack_gains(self) -> F64:
        return pack_gains(self.gains, self.period_s)
