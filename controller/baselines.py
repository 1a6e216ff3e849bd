"""Baseline controllers for comparison (docs/model.md §5).

* Joint-space PID on the leg lengths: each valve closes its own position
  loop on l_d = IK(q_d) (nominal geometry), as a conventional servo-hydraulic
  axis controller would; no model, no allocation.
* Task-space PD with gravity compensation: tau = -K_p e - K_d edot + g(q)
  from the nominal model, allocated onto the legs and tracked by the same
  inner force loops as the VSC.

Both use the same estimator and report the same diagnostics row; the PD
shares the VSC's structure switching.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from controller.allocation import null_vector_into
from controller.base import (
    MEAS,
    MODE_HOLD,
    REF,
    CompiledController,
    D,
)
from controller.estimator import (
    E_SIZE,
    E,
    derivative_filter_coefficient,
    estimate_into,
)
from controller.nominal import M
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
from plant.config import require_non_negative, require_positive
from plant.kinematics import ik_into, matmul43_33_into, rate_map_into, rotation_into
from plant.layout import Layout, entries
from plant.ranges import Range, check_ranges
from plant.types import F64

Vec3 = tuple[float, float, float]


# ---------------------------------------------------------------- PID ----


@dataclass(frozen=True)
class PidGains:
    """Per-leg position loop: u = K_p e + K_i int e + K_d de/dt (e in m)."""

    kp_per_m: float = 60.0
    ki_per_m_s: float = 80.0
    kd_s_per_m: float = 0.0
    integral_limit: float = 0.2
    """Anti-windup: the integral term's contribution is kept within +-this."""
    derivative_cutoff_hz: float = 60.0
    internal_force_gain_per_kn: float = 0.004
    """Internal-force (null-space) loop: each leg's command adds this times
    n_i (lambda_d - lambda) in kN, lambda = n . f_meas the measured internal
    force along the unit null vector n of (J E)^T at the estimated pose
    (controller.allocation.null_vector_into): the four position loops cannot
    see it, and without it it drifts (+15 to -34 kN, issue 21). 0: off."""
    internal_force_n: float = 5000.0
    """Internal-force target lambda_d, N (the VSC's preload)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "internal_force_gain_per_kn": Range(0.0, 10.0, "1/kN", "internal-force loop gain"),
        "internal_force_n": Range(-1e6, 1e6, "N", "internal-force target"),
        "kp_per_m": Range(0.0, 1e5, "1/m", "position gain"),
        "ki_per_m_s": Range(0.0, 1e7, "1/(m s)", "integral gain"),
        "kd_s_per_m": Range(0.0, 1e3, "s/m", "derivative gain"),
        "integral_limit": Range(0.0, 1.0, "", "valve command authority"),
        "derivative_cutoff_hz": Range(
            0.1, 5000.0, "Hz", "below the Nyquist rate of the fastest controller"
        ),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        for name in ("kp_per_m", "ki_per_m_s", "kd_s_per_m", "integral_limit"):
            require_non_negative(name, getattr(self, name))
        require_positive("derivative_cutoff_hz", self.derivative_cutoff_hz)


class PidGainFields(NamedTuple):
    """The joint PID's packed gains (JointPidController.pack_gains)."""

    kp: int = entries(1, "1/m", "proportional gain")
    ki: int = entries(1, "1/(m s)", "integral gain")
    kd: int = entries(1, "s/m", "derivative gain")
    ilim: int = entries(1, "1", "bound on the integral term's command")
    filter_a: int = entries(1, "1", "derivative filter coefficient exp(-2 pi f_c T)")
    period: int = entries(1, "s", "control period T")
    k_lambda: int = entries(1, "1/kN", "internal-force (null-space) loop gain")
    lambda_d: int = entries(1, "N", "internal-force target")


PID_GAINS = Layout(PidGainFields)
PIDG = PID_GAINS.at


class PidStateFields(NamedTuple):
    """The joint PID's state: the estimator's (for logging q), then per leg."""

    est: int = entries(E_SIZE, "", "the estimator's (controller.estimator.ESTIMATE)")
    int_: int = entries(4, "m s", "integrals of the leg errors")
    prev: int = entries(4, "m", "the last cycle's leg errors")
    deriv: int = entries(4, "m/s", "filtered derivatives of the leg errors")
    init: int = entries(1, "", "1.0 after the first cycle")


PID_STATE = Layout(PidStateFields)
P = PID_STATE.at
N_PID_STATE = PID_STATE.size


@njit(cache=True)
def pid_cycle(state, meas, ref, health, model, base, plat, gains, scratch, u_out, diag):  # type: ignore[no-untyped-def,unused-ignore]
    r, e, b, ln, un, jac, je, w33, w3, w3b = scratch
    kp, ki, kd, ilim = gains[PIDG.kp], gains[PIDG.ki], gains[PIDG.kd], gains[PIDG.ilim]
    a, period = gains[PIDG.filter_a], gains[PIDG.period]
    lengths = np.empty(4)
    qn = np.empty(3)
    weights = np.abs(health)  # a locked leg's position is still measured
    estimate_into(
        base, plat, model[M.lhome : M.lhome + 4], meas[MEAS.x : MEAS.x + 4], weights,
        np.zeros(4), period, a, state, lengths, qn, scratch,
    )  # fmt: skip
    # The internal force along the null vector at the estimated pose.
    k_lam = gains[PIDG.k_lambda]
    n = np.zeros(4)
    lam_err = 0.0
    if k_lam > 0.0:
        rotation_into(state[E.q], state[E.q + 1], state[E.q + 2], r)
        ik_into(base, plat, r, b, ln, un, jac)
        rate_map_into(state[E.q + 1], state[E.q + 2], e)
        matmul43_33_into(jac, e, je)
        if null_vector_into(je, n) > 0.0:
            lam = 0.0
            for i in range(4):
                lam += n[i] * (meas[MEAS.pa + i] * model[M.aa] - meas[MEAS.pb + i] * model[M.ab])
            lam_err = (gains[PIDG.lambda_d] - lam) * 1e-3  # kN
            diag[D.lambda_] = lam
    rotation_into(ref[REF.q], ref[REF.q + 1], ref[REF.q + 2], r)
    ik_into(base, plat, r, b, ln, un, jac)  # ln = desired leg lengths
    first = state[P.init] == 0.0
    for i in range(4):
        err = (ln[i] - model[M.lhome + i]) - meas[MEAS.x + i]
        if health[i] <= 0.0:
            u_out[i] = 0.0
            continue
        if ki > 0.0:
            state[P.int_ + i] = min(ilim / ki, max(-ilim / ki, state[P.int_ + i] + err * period))
        de = 0.0 if first else (err - state[P.prev + i]) / period
        state[P.deriv + i] = a * state[P.deriv + i] + (1.0 - a) * de
        state[P.prev + i] = err
        u = kp * err + ki * state[P.int_ + i] + kd * state[P.deriv + i] + k_lam * n[i] * lam_err
        u_out[i] = min(1.0, max(-1.0, u))
        diag[D.fd + i] = 0.0
        diag[D.fmeas + i] = meas[MEAS.pa + i] * model[M.aa] - meas[MEAS.pb + i] * model[M.ab]
        diag[D.u + i] = u_out[i]
    state[P.init] = 1.0
    for k in range(3):
        diag[D.q + k] = state[E.q + k]
        diag[D.qdot + k] = state[E.qdot + k]
        diag[D.e + k] = state[E.q + k] - ref[REF.q + k]
        diag[D.s + k] = 0.0
        diag[D.tau + k] = 0.0
    diag[D.residual] = state[E.residual]
    if k_lam <= 0.0:
        diag[D.lambda_] = 0.0
    diag[D.status] = 0.0
    diag[D.mode] = 0.0


class JointPidController(CompiledController):
    """Independent PID position loop per cylinder on IK leg lengths."""

    name = "pid"
    state_size = N_PID_STATE
    default_gains = PidGains
    cycle = staticmethod(pid_cycle)
    gains: PidGains

    def pack_gains(self) -> F64:
        g = self.gains
        return PID_GAINS.pack(
            kp=g.kp_per_m,
            ki=g.ki_per_m_s,
            kd=g.kd_s_per_m,
            ilim=g.integral_limit,
            filter_a=derivative_filter_coefficient(g.derivative_cutoff_hz, self.period_s),
            period=self.period_s,
            k_lambda=g.internal_force_gain_per_kn,
            lambda_d=g.internal_force_n,
        )


# ----------------------------------------------------------------- PD ----


@dataclass(frozen=True)
class PdGains:
    """Task-space PD with gravity compensation, per axis."""

    kp_nm_per_rad: Vec3 = (3.0e5, 3.0e5, 2.0e5)
    kd_nm_s_per_rad: Vec3 = (1.3e4, 1.3e4, 9.0e3)
    ki_nm_per_rad_s: Vec3 = (0.0, 0.0, 0.0)
    """Integral gain on int e (the VSC's anti-windup: conditional integration
    within ``integral_limit_rad_s``); 0: the plain PD."""
    integral_limit_rad_s: float = 5e-3
    """Hard bound on |int e|, rad s."""
    acceleration_feedforward: float = 0.0
    """Weight of the nominal model's M(q) qddot_d in tau (the VSC's model
    feed-forward); with ki and the force loop's friction feed-forward the PD
    has every feed-forward and integral option the VSC has."""
    derivative_cutoff_hz: float = 60.0
    force_loop: ForceLoopGains = field(default_factory=ForceLoopGains)

    RANGES: ClassVar[dict[str, Range]] = {
        "kp_nm_per_rad": Range(0.0, 1e9, "N m/rad", "stiffness gain"),
        "kd_nm_s_per_rad": Range(0.0, 1e8, "N m s/rad", "damping gain"),
        "ki_nm_per_rad_s": Range(0.0, 1e11, "N m/(rad s)", "integral gain"),
        "integral_limit_rad_s": Range(0.0, 1.0, "rad s", "integral bound"),
        "acceleration_feedforward": Range(0.0, 2.0, "", "weight of M qddot_d"),
        "derivative_cutoff_hz": Range(
            0.1, 5000.0, "Hz", "below the Nyquist rate of the fastest controller"
        ),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        for name in ("kp_nm_per_rad", "kd_nm_s_per_rad", "ki_nm_per_rad_s"):
            for i, v in enumerate(getattr(self, name)):
                require_non_negative(f"{name}[{i}]", v)
        require_positive("derivative_cutoff_hz", self.derivative_cutoff_hz)


class PdGainFields(NamedTuple):
    """The task-space PD's packed gains (TaskPdController.pack_gains), per axis where 3."""

    kp: int = entries(3, "N m/rad", "stiffness gain")
    kd: int = entries(3, "N m s/rad", "damping gain")
    filter_a: int = entries(1, "1", "derivative filter coefficient exp(-2 pi f_c T)")
    kf: int = entries(1, "1/N", "force-loop gain (spool command per N)")
    kff: int = entries(1, "1", "weight of the load-flow feed-forward")
    period: int = entries(1, "s", "control period T")
    preload: int = entries(1, "N", "internal preload of the allocation")
    kff_ref: int = entries(1, "1", "reference share of the feed-forward's velocity")
    friction_ff: int = entries(1, "1", "weight of the friction feed-forward")
    ki: int = entries(3, "N m/(rad s)", "integral gain")
    acc_ff: int = entries(1, "1", "weight of M qddot_d")
    ilim: int = entries(1, "rad s", "hard bound on |int e|")


PD_GAINS = Layout(PdGainFields)
PDG = PD_GAINS.at


class PdStateFields(NamedTuple):
    """The task-space PD's state: the estimator's, then the VSC's structure
    switching (controller.structure: HOLD, RETURN) and its integral."""

    est: int = entries(E_SIZE, "", "the estimator's (controller.estimator.ESTIMATE)")
    mode: int = entries(1, "", "structure mode (MODE_*)")
    hold: int = entries(HOLD.size, "", "hold pose and rejoin blend (HOLD)")
    return_: int = entries(RETURN.size, "", "reference return (RETURN)")
    int_: int = entries(3, "rad s", "integral of e")
    sat: int = entries(1, "", "1.0 if the last cycle saturated (anti-windup)")


PD_STATE = Layout(PdStateFields)
PD = PD_STATE.at
N_PD_STATE = PD_STATE.size


@njit(cache=True)
def pd_cycle(state, meas, ref, health, model, base, plat, gains, scratch, u_out, diag):  # type: ignore[no-untyped-def,unused-ignore]
    r, e, b, ln, un, jac, je, w33, w3, w3b = scratch
    mode = observe_into(
        state, meas, health, model, base, plat, gains[PDG.period], gains[PDG.filter_a], scratch,
        PD.mode, PD.hold,
    )  # fmt: skip
    q = state[E.q : E.q + 3]
    qdot = state[E.qdot : E.qdot + 3]
    ref = structure_reference(ref, health, meas, model, base, plat, mode, state, PD.return_,
                              gains[PDG.period])  # fmt: skip
    m = np.empty((3, 3))
    h = np.empty(3)
    nominal_dynamics_into(q, np.zeros(3), model, r, e, m, h)  # h(q, 0): gravity only
    tau = np.empty(3)
    err = np.empty(3)
    for k in range(3):
        err[k] = q[k] - ref[REF.q + k]
        if mode != MODE_HOLD:
            state[PD.int_ + k] = integrate_conditionally(
                state[PD.int_ + k], err[k], gains[PDG.period], gains[PDG.ilim], state[PD.sat] != 0.0
            )
    acc = gains[PDG.acc_ff]
    for k in range(3):
        tau[k] = (
            -gains[PDG.kp + k] * err[k] - gains[PDG.kd + k] * (qdot[k] - ref[REF.qd + k])
            - gains[PDG.ki + k] * state[PD.int_ + k] + h[k]
            + acc * (m[k, 0] * ref[REF.qdd] + m[k, 1] * ref[REF.qdd + 1]
                     + m[k, 2] * ref[REF.qdd + 2])
        )  # fmt: skip
    allocate_and_drive(
        state, PD.mode, PD.hold, mode, je, health, tau, qdot, ref[REF.qd : REF.qd + 3], meas,
        meas[MEAS.pa : MEAS.pb + 4], model, gains[PDG.preload], gains[PDG.kf], gains[PDG.kff],
        gains[PDG.kff_ref], w33, w3b, u_out, diag, gains[PDG.period], gains[PDG.friction_ff],
    )  # fmt: skip
    state[PD.sat] = saturated(diag)
    for k in range(3):
        diag[D.q + k] = q[k]
        diag[D.qdot + k] = qdot[k]
        diag[D.e + k] = err[k]
        diag[D.s + k] = 0.0
        diag[D.tau + k] = tau[k]
    diag[D.residual] = state[E.residual]


class TaskPdController(CompiledController):
    """Task-space PD + gravity compensation, with allocation and force loops."""

    name = "pd"
    state_size = N_PD_STATE
    return_index = PD.return_
    default_gains = PdGains
    cycle = staticmethod(pd_cycle)
    gains: PdGains

    def pack_gains(self) -> F64:
        g = self.gains
        return PD_GAINS.pack(
            kp=g.kp_nm_per_rad,
            kd=g.kd_nm_s_per_rad,
            filter_a=derivative_filter_coefficient(g.derivative_cutoff_hz, self.period_s),
            kf=g.force_loop.gain_per_kn / 1000.0,
            kff=g.force_loop.feedforward,
            period=self.period_s,
            preload=g.force_loop.preload_n,
            kff_ref=g.force_loop.feedforward_reference,
            friction_ff=g.force_loop.friction_feedforward,
            ki=g.ki_nm_per_rad_s,
            acc_ff=g.acceleration_feedforward,
            ilim=g.integral_limit_rad_s,
        )
