"""Structure switching: the framework the task-space controllers share.

The VSC (controller.vsc) and the task-space PD (controller.baselines) run
the same cycle around their own control law:

1. ``observe_into``: the estimate from the measured piston positions, the
   kinematics of that pose, and the structure switch (``update_mode``): a
   lost or faulted drive is dropped and the allocation continues on three
   legs when they control all three axes (any one of legs 1-3); a passive
   leg 4 leaves yaw without a moment arm: legs 1-3 track roll and pitch and
   hold yaw by a common tension; a locked leg ("block") is a constraint
   the reference is projected onto; otherwise (two drives) a safe hold
   centres every healthy valve, which locks the cylinders on their oil
   columns, until every drive is back;
2. ``structure_reference``: the reference this structure can follow, and
   after a locked phase or a safe hold its smooth return to the
   scenario's;
3. the law (the caller's) gives tau, with ``nominal_dynamics_into`` and
   ``integrate_conditionally`` (anti-windup) if it wants them;
4. ``allocate_and_drive``: tau onto the healthy legs, a bumpless rejoin of
   a drive that is back, the inner force loops; ``saturated`` feeds the
   anti-windup of the next cycle.

A controller's state holds the mode, a HOLD block and a RETURN block at
indices it passes in (its own layout), after the estimator's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from controller.allocation import (
    ALLOC_OK,
    ALLOC_RANK_DEFICIENT,
    ALLOC_SATURATED,
    FLOAT_TENSION_N,
    LOCKED_SHIFT_SLEW_N_PER_S,
    allocate_into,
    allocate_tension_into,
    load_locked_leg,
    tension_rank_ok,
    three_leg_rank_ok,
)
from controller.base import (
    MEAS,
    MODE_FOUR_LEGS,
    MODE_HOLD,
    MODE_LOCKED,
    MODE_TENSION,
    MODE_THREE_LEGS,
    REF,
    D,
)
from controller.estimator import E, estimate_into
from controller.force_loop import force_command, nominal_friction_n
from controller.nominal import M
from plant.config import ParameterError, require_non_negative, require_positive
from plant.kinematics import ik_into, matmul43_33_into, rate_map_into, rotation_into
from plant.layout import Layout, entries
from plant.ranges import Range, check_ranges
from plant.rigid_body import gravity_torque_into, rotated_inertia_into
from plant.types import F64


class HoldFields(NamedTuple):
    """What the structure switch keeps in a controller's state (at its hold index)."""

    pose: int = entries(3, "rad", "the pose a safe hold keeps")
    blend: int = entries(1, "1", "remaining fraction of a rejoin or lock-entry blend")
    blend_leg: int = entries(
        1, "", "the leg that rejoins (0-3); BLEND_HELD: all, from the forces held"
    )
    locked_shift: int = entries(
        1, "N", "preload shift loading a locked leg (slew-limited; 0 when none is locked)"
    )
    u_last: int = entries(4, "1", "each leg's last valve command")
    u_fresh: int = entries(
        4, "1", "each leg's command of the last cycle its position reading changed"
    )
    x_prev: int = entries(4, "m", "each leg's previous position reading")
    stale: int = entries(4, "cycles", "cycles its position reading has not changed")
    fade_step: int = entries(
        4, "1", "per-cycle step of a locked leg's command fade to 0 (0: none under way)"
    )
    spool_prev: int = entries(4, "1", "each leg's previous spool reading")
    pa_prev: int = entries(4, "Pa", "each leg's previous p_A reading")
    pb_prev: int = entries(4, "Pa", "each leg's previous p_B reading")
    held: int = entries(
        4, "cycles", "cycles in a row a healthy leg's readings repeated bit for bit (held)"
    )
    locked_cycles: int = entries(1, "cycles", "cycles of the current or last locked phase")


HOLD = Layout(HoldFields)
H = HOLD.at


class ReturnFields(NamedTuple):
    """The reference return after a locked phase (at a state's return index,
    see structure_reference)."""

    offset: int = entries(3, "rad", "offset of the followed reference from the scenario's")
    left: int = entries(1, "cycles", "cycles of the return left")
    cycles: int = entries(1, "cycles", "cycles of the return in all")


RETURN = Layout(ReturnFields)
RT = RETURN.at


PASSIVE_SENSOR_WEIGHT = 1e-3
"""Forward-kinematics weight of a passive leg's position: negligible beside
three legs that fix the pose, but a floating leg 4 is the only one that sees
yaw (legs 1-3 are radial), and without it the estimate of yaw is singular."""
REJOIN_S = 0.2
"""A drive that comes back takes over its share of the forces over this time."""
REJOIN_PER_LOCKED = 10.0
REJOIN_MAX_S = 0.4
"""After a locked phase of length T_l the blend from the held forces lasts
clip(REJOIN_PER_LOCKED T_l, REJOIN_S, REJOIN_MAX_S) (issue 22): short locks
(a flickering drive) keep REJOIN_S, locks of 40 ms and more get
REJOIN_MAX_S. The blend f_d = (1 - r) f_alloc + r f_held scales the force
loops' gain by 1 - r; after a long lock the reference's return (a quintic
over up to 1 s) moves the platform while that gain is still low, the
sliding surface and its integral wind up, and the gain coming back over
0.2 s released them: the leg that rejoined overshot and decelerated on
its own piston chamber (node 3's frames dropped at p 0.461, bursts of 2,
0.297-0.898 s: 22 locked cycles, 0.133 MPa at 0.978 s, leg 3 at 108 mm/s;
2.53 MPa with this, 2.97 with the fade by the command, locked_fade_s). A
0.4 s blend after every lock cost the flickering yaw leg 4 tracking (+15 %:
0.197 -> 0.227 deg, drop p 0.375 on node 4); the integral held (only
unwinding) during the blend, 0.369 -> 0.463 deg on the node-3 case."""
LOCK_ENTRY_S = 0.2
"""Entering the locked-leg structure, the legs' force targets blend from the
forces they hold (measured) to the locked-leg allocation's over this time:
that allocation loads the locked leg as a rigid link, and without the blend
the free legs' targets jumped from 3 to 20 kN in one cycle (commands stepped
by up to 0.27 against a bumpless 0.037; tests/controller/test_rejoin_slew.py).
Measured at 500 Hz, legs 1/2/3 locked, largest command step: 0.013 / 0.030 /
0.009 over 0.2 s; over 0.05 s the forces overshot as the blend ended (0.056)."""
LOCKED_FADE_S = 0.03
"""A locked leg's valve command fades linearly to 0 over this time, from
its last good command (that of the last cycle its position reading changed,
at most FRESH_CYCLES ago; else from 0), instead of stepping to 0 (issue 22).
Centred at once while extending at ~0.1 m/s, a leg stopped the platform on
its own oil column and its piston chamber fell from 10.5 MPa to vapour in
24 ms (node 2's frames dropped at p 0.31, 0.28-1.0 s). Measured on that
case, lowest chamber of the leg at 0 / 0.02 / 0.03 / 0.04 / 0.06 s: 0.01 /
1.75 / 3.29 / 3.59 / 3.72 MPa when fading from the last command sent; a
silent leg moves unseen as it fades (the constraint holds its last reading:
node 2 silent 0.5-1.0 s 2.60 / 2.19 / 1.99 / - / 0.12 MPa), and fading
from the last command sent took a command the force loop had raised
against the stale reading (node 4 silent: 0.33 -> 0.01 MPa, from 0.78 when
stepped). From the last good one at 0.03 s: 2.42, node 2 silent 3.30, node
4 silent 0.80 MPa. A drive that hears no setpoints centres on its own
watchdog (0x2000) whatever it was last sent."""
LOCKED_FADE_RATE_PER_S = 2.0
LOCKED_FADE_MAX_S = 0.1
"""The fade lasts clip(|u_0| / LOCKED_FADE_RATE_PER_S, LOCKED_FADE_S,
LOCKED_FADE_MAX_S) for a fade from u_0 (issue 22): the leg's flow, and so
its velocity, falls with its command, and a leg that was commanded fast is
decelerated by its own oil column as the command fades. Leg 4, yaw's only
lever (4160 kg of reflected yaw inertia), locked while extending at 52 mm/s
(u_0 0.134, node 4's frames dropped at p 0.359, bursts of 5), still sped up
to 64 mm/s and stopped within the 30 ms fade: its piston chamber fell from
6.1 to 1.07 MPa; faded over 67 ms, 2.00 MPa. The fade is bounded because
a leg that moves unseen (a silent drive: the constraint holds its last
reading) moves further the longer it fades (node 2 silent 0.5-1.0 s, every
fade over 60 ms: 0.12 MPa; by its command, small there: 4.05 MPa). A fade
by the leg's speed from the estimate (J E qdot) instead missed the
flickering leg 4's (its yaw rate estimate lagged: 1.54 MPa at 1 m/s^2)."""
FRESH_CYCLES = 4.0
"""The last good command is the one of the last cycle the leg's position
reading changed, if that is at most this many cycles ago (the master drops
a drive after 3 cycles without its TPDOs); older (a leg at rest, its
reading quantised), the fade starts from 0."""
HELD_PREDICT_CYCLES = 2.0
"""A healthy leg that moved and whose readings then all repeat the last
cycle's bit for bit (position, spool, p_A and p_B) has them held by the
link (a CAN master keeps a drive's last TPDOs for the cycles it misses
them: 2 before it drops the drive, at its 3rd miss; the pressures and the
spool carry the sensors' noise, so fresh ones all but never repeat
together, and an interface without a spool reading, an FMU's, still has
the pressures). For up to this many cycles in a row, the forward
kinematics take that leg's length predicted from the estimate (the pose
advanced by its rate over a period) instead of the held one (issue 22).
The held reading froze the pose along the leg: for leg 4, the only leg
with a yaw lever, the yaw estimate stood still, its rate fell and then
jumped as the fresh reading stepped by the motion missed, and the sliding
surface's torque swung the leg's force target by +-20 kN within three
cycles (command steps 0.52 per cycle, the leg between 41 and 97 mm/s on
its 4160 kg of reflected yaw inertia, whose oil column rings at ~20 Hz):
its piston chamber fell to vapour (drop p 0.375 on node 4, bursts of 3,
0.5625-1.0 s: 0.01 MPa at 0.654 s; predicted, 2.86 MPa, steps 0.04)."""
BLEND_FROM_HOLD = -1.0
BLEND_HELD = 4.0
"""H.blend_leg of a rejoin that blends every leg's force target from the force
it holds (measured): out of the safe hold (BLEND_FROM_HOLD, the feed-forwards
fade in too) and when a locked leg is back (BLEND_HELD: the locked leg
carried its share as a rigid link, so the three-leg solution without it is
no bumpless start; measured, nmt_preop_x7: the other legs' targets jumped
from 1 to 23 kN and rose to 57 kN, chambers down to 0.43 MPa)."""
RETURN_RATE_RAD_S = 0.05
RETURN_MIN_S, RETURN_MAX_S = 0.05, 1.0
"""After a locked leg is back, the reference returns from the constrained
one to the scenario's over |offset| / RETURN_RATE_RAD_S, within these bounds
(a quintic: no jump in pose, rate or acceleration of the offset at either end)."""
HOLD_RETURN_ACC_RAD_S2 = 0.5
"""Leaving the safe hold, the platform starts at rest and takes at least
|qdot_ref| / HOLD_RETURN_ACC_RAD_S2 to reach the reference's rate (0.5
rad/s^2: about the default sines' own peak acceleration, 0.43 rad/s^2)."""


@njit(cache=True)
def hold_return_s(ref: F64) -> float:
    """The shortest return from the safe hold the reference's rate allows, s."""
    fastest = 0.0
    for k in range(3):
        fastest = max(fastest, abs(ref[REF.qd + k]))
    return min(RETURN_MAX_S, fastest / HOLD_RETURN_ACC_RAD_S2)


@njit(cache=True)
def rejoin_s(locked_s: float) -> float:
    """The length of the force blend after a locked phase of ``locked_s``, s."""
    return min(REJOIN_MAX_S, max(REJOIN_S, REJOIN_PER_LOCKED * locked_s))


@njit(cache=True)
def locked_fade_s(u0: float) -> float:
    """The length of a locked leg's command fade from ``u0``, s."""
    return min(LOCKED_FADE_MAX_S, max(LOCKED_FADE_S, abs(u0) / LOCKED_FADE_RATE_PER_S))


@dataclass(frozen=True)
class ForceLoopGains:
    """Inner force loop (shared by VSC and the task-space PD baseline)."""

    gain_per_kn: float = 0.014
    """Spool command per kN of force error (0.012 before the friction
    feed-forward). 0.016 halves the 2 Hz run's error at 1 kHz but, at the
    CAN loop's 2 ms with its cycle of delay, quadruples the error (near a
    limit cycle); 0.014 keeps that loop as it was (see the README)."""
    feedforward: float = 1.0
    """Weight of the load-flow feed-forward A v / (K_v sqrt(dp))."""
    feedforward_reference: float = 0.5
    """Share of the feed-forward's leg velocity v taken from the reference
    (J E qdot_d), the rest from the estimate (J E qdot_est). The reference is
    free of the estimator's lag and noise (at 2 Hz the RMS error drops by a
    third) but open loop: with the plant's valve and oil far from the
    nominal ones, all-reference feed-forward doubles the error; 0.75 keeps
    the mismatch case's error as it was, at more valve activity there (see
    the README's study)."""
    friction_feedforward: float = 1.0
    """Weight of the friction feed-forward: each leg's force target gets
    this times the nominal friction law (the ``[nominal.cylinder]`` friction
    parameters, plant.hydraulics.friction_force) at the leg's reference
    velocity (J E qdot_d), smooth through zero. 0 turns it off."""
    preload_n: float = 5000.0
    """Target internal preload lambda along the null vector (N)."""
    force_margin: float = 0.9
    """Fraction of the achievable force range the allocation may use."""

    RANGES: ClassVar[dict[str, Range]] = {
        "gain_per_kn": Range(1e-6, 10.0, "1/kN", "spool command per kN of force error"),
        "feedforward": Range(0.0, 2.0, "", "weight of the load-flow feed-forward"),
        "feedforward_reference": Range(0.0, 1.0, "", "share of reference velocity"),
        "friction_feedforward": Range(0.0, 2.0, "", "weight of the friction feed-forward"),
        "preload_n": Range(0.0, 1e6, "N", "internal preload"),
        "force_margin": Range(0.01, 1.0, "", "fraction of the force range"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        require_positive("gain_per_kn", self.gain_per_kn)
        require_non_negative("feedforward", self.feedforward)
        if not 0.0 < self.force_margin <= 1.0:
            raise ParameterError("force_margin", "must be in (0, 1]")


@njit(cache=True)
def update_mode(state: F64, health: F64, je: F64, mode_index: int, hold_index: int) -> int:
    """Structure switching shared by the task-space controllers; returns the mode."""
    mode = int(state[mode_index])
    if mode == MODE_HOLD:
        for i in range(4):
            if health[i] <= 0.0:
                return mode
        # Every drive is back: the hold ends, structure_reference joins the
        # reference from the pose the platform holds, at rest, and the legs'
        # force targets blend in from the forces they hold (leg -1: all).
        state[mode_index] = MODE_FOUR_LEGS
        state[hold_index + H.blend], state[hold_index + H.blend_leg] = 1.0, BLEND_FROM_HOLD
        return MODE_FOUR_LEGS
    lost = -1
    n_lost = 0
    locked = False
    for i in range(4):
        if health[i] <= 0.0:
            lost = i
            n_lost += 1
            locked = health[i] < 0.0
    blend, leg = hold_index + H.blend, hold_index + H.blend_leg  # of a rejoin blend
    if n_lost == 0:
        if mode in (MODE_THREE_LEGS, MODE_LOCKED):
            state[blend] = 1.0  # the dropped leg is back: blend it in (allocate_and_drive)
            if mode == MODE_LOCKED:
                state[leg] = BLEND_HELD
        mode = MODE_FOUR_LEGS
    elif n_lost == 1 and locked:
        if mode != MODE_LOCKED:
            state[blend] = 1.0  # entering: blend in from the held forces (allocate_and_drive)
            state[hold_index + H.locked_cycles] = 0.0
        state[hold_index + H.locked_cycles] += 1.0
        mode = MODE_LOCKED
        state[leg] = lost
    elif n_lost == 1 and three_leg_rank_ok(je, lost):
        mode = MODE_THREE_LEGS
        state[blend], state[leg] = 0.0, lost
    elif n_lost == 1 and tension_rank_ok(je, lost):
        mode = MODE_TENSION  # a passive leg 4: yaw held by legs 1-3 in tension
        state[blend], state[leg] = 0.0, lost
    else:
        mode = MODE_HOLD
        for k in range(3):
            state[hold_index + H.pose + k] = state[E.q + k]
    state[mode_index] = mode
    return mode


@njit(cache=True)
def observe_into(
    state: F64, meas: F64, health: F64, model: F64, base: F64, plat: F64, period_s: float,
    filter_a: float, scratch: tuple[F64, F64, F64, F64, F64, F64, F64, F64, F64, F64],
    mode_index: int, hold_index: int,
) -> int:  # fmt: skip
    """The task-space controllers' common front: update the estimate from the
    measured piston positions (a healthy leg's held readings replaced by the
    length the estimate predicts, HELD_PREDICT_CYCLES), leave R(q), E(q), J(q) and J E(q) in
    ``scratch`` (slots 0, 1, 5, 6) and switch the structure. Returns the mode."""
    r, e, b, ln, un, jac, je = (
        scratch[0],
        scratch[1],
        scratch[2],
        scratch[3],
        scratch[4],
        scratch[5],
        scratch[6],
    )
    lengths = np.empty(4)
    qn = np.empty(3)
    weights = np.empty(4)  # a locked leg's position is still measured (and rigid)
    may_be_held = np.zeros(4)
    was_locked = -1
    if int(state[mode_index]) == MODE_LOCKED:
        was_locked = int(state[hold_index + H.blend_leg])
    positions = meas[MEAS.x : MEAS.x + 4]  # a view: copied only when a held leg's is replaced
    predict = False
    for i in range(4):
        held = hold_index + H.held + i
        repeat = (
            meas[MEAS.x + i] == state[hold_index + H.x_prev + i]
            and meas[MEAS.spool + i] == state[hold_index + H.spool_prev + i]
            and meas[MEAS.pa + i] == state[hold_index + H.pa_prev + i]
            and meas[MEAS.pb + i] == state[hold_index + H.pb_prev + i]
        )
        state[hold_index + H.spool_prev + i] = meas[MEAS.spool + i]
        state[hold_index + H.pa_prev + i] = meas[MEAS.pa + i]
        state[hold_index + H.pb_prev + i] = meas[MEAS.pb + i]
        # Held: a repeat of all its readings by a healthy leg that moved the
        # cycle before (or is held already); a leg at rest repeats its
        # quantised position anyway.
        moving = state[held] > 0.0 or state[hold_index + H.stale + i] == 0.0
        state[held] = state[held] + 1.0 if repeat and moving and health[i] > 0.0 else 0.0
        predict = predict or 0.0 < state[held] <= HELD_PREDICT_CYCLES
    if predict and state[E.init] != 0.0:
        # Held readings (HELD_PREDICT_CYCLES): the lengths of the pose the
        # estimate predicts for this cycle stand in for them.
        positions = positions.copy()  # the measurement vector keeps what was read
        rotation_into(
            state[E.q] + state[E.qdot] * period_s,
            state[E.q + 1] + state[E.qdot + 1] * period_s,
            state[E.q + 2] + state[E.qdot + 2] * period_s,
            r,
        )
        ik_into(base, plat, r, b, ln, un, jac)
        for i in range(4):
            if 0.0 < state[hold_index + H.held + i] <= HELD_PREDICT_CYCLES:
                positions[i] = ln[i] - model[M.lhome + i]
    for i in range(4):
        weights[i] = max(abs(health[i]), PASSIVE_SENSOR_WEIGHT)
        # The link may hold a locked drive's last position and give the
        # fresh one a cycle before or as the drive is taken back: that step
        # moves the pose estimate but gives the rate no kick (estimator).
        if health[i] < 0.0 or i == was_locked:
            may_be_held[i] = 1.0
    estimate_into(
        base, plat, model[M.lhome : M.lhome + 4], positions, weights, may_be_held,
        period_s, filter_a, state, lengths, qn, scratch,
    )  # fmt: skip
    rotation_into(state[E.q], state[E.q + 1], state[E.q + 2], r)
    rate_map_into(state[E.q + 1], state[E.q + 2], e)
    ik_into(base, plat, r, b, ln, un, jac)
    matmul43_33_into(jac, e, je)
    return update_mode(state, health, je, mode_index, hold_index)


@njit(cache=True)
def nominal_dynamics_into(
    q: F64, qdot: F64, model: F64, r: F64, e: F64, m_out: F64, h_out: F64
) -> None:
    """M(q) = E^T I_B E (3, 3) and h(q, qdot) (3,) of the nominal model.

    ``r`` and ``e`` must hold R(q) and E(q) (the caller has them already).
    """
    th, ph = q[1], q[2]
    thd, phd = qdot[1], qdot[2]
    cth, sth, cph, sph = math.cos(th), math.sin(th), math.cos(ph), math.sin(ph)
    # Edot qdot (only the first column of E varies with theta, phi; the second with phi)
    ed0 = (-sph * cth * phd - cph * sth * thd) * qdot[0] - cph * phd * qdot[1]
    ed1 = (cph * cth * phd - sph * sth * thd) * qdot[0] - sph * phd * qdot[1]
    ed2 = -cth * thd * qdot[0]
    ib = np.empty((3, 3))
    rotated_inertia_into(r, model[M.im : M.im + 9], ib)
    w = np.empty(3)
    for i in range(3):
        w[i] = e[i, 0] * qdot[0] + e[i, 1] * qdot[1] + e[i, 2] * qdot[2]
    iw = ib @ w
    tg = np.empty(3)
    gravity_torque_into(r, model[M.com : M.com + 3], model[M.mg], tg)
    tg0, tg1 = tg[0], tg[1]
    v0 = ib[0, 0] * ed0 + ib[0, 1] * ed1 + ib[0, 2] * ed2 + (w[1] * iw[2] - w[2] * iw[1]) - tg0
    v1 = ib[1, 0] * ed0 + ib[1, 1] * ed1 + ib[1, 2] * ed2 + (w[2] * iw[0] - w[0] * iw[2]) - tg1
    v2 = ib[2, 0] * ed0 + ib[2, 1] * ed1 + ib[2, 2] * ed2 + (w[0] * iw[1] - w[1] * iw[0])
    for i in range(3):
        h_out[i] = e[0, i] * v0 + e[1, i] * v1 + e[2, i] * v2
    ibe = ib @ e
    for i in range(3):
        for j in range(3):
            m_out[i, j] = e[0, i] * ibe[0, j] + e[1, i] * ibe[1, j] + e[2, i] * ibe[2, j]


@njit(cache=True)
def allocate_and_drive(
    state: F64, mode_index: int, hold_index: int, mode: int, je: F64, health: F64, tau: F64,
    qdot: F64, qdot_ref: F64, meas: F64, pressures: F64, model: F64, preload_n: float,
    force_gain: float, feedforward: float, ff_reference_share: float, w33: F64, w3: F64,
    u_out: F64, diag: F64, period_s: float, friction_ff: float,
) -> int:  # fmt: skip
    """The task-space controllers' common tail: allocate tau onto the healthy
    legs (falling back to the safe hold when that is impossible), run the
    inner force loops, and fill the force/command/mode part of ``diag``.
    The force loops' feed-forward velocity blends ``qdot_ref`` (share
    ``ff_reference_share``) with the estimate ``qdot``; each commanded leg's
    force target (logged as D.fd: the hydraulic force the loop tracks) adds
    ``friction_ff`` times the nominal friction at its reference velocity.
    The force loops close on ``pressures`` (8: p_A 1-4, p_B 1-4): the
    readings, or the ones predicted over a sensor latency
    (controller.pressure_prediction); the held forces of a blend and
    D.fmeas stay the readings'. Returns the (possibly changed) structure mode."""
    f_d = np.zeros(4)
    n = np.zeros(4)
    status, lam = ALLOC_RANK_DEFICIENT, 0.0
    ff_share = 1.0  # of the feed-forwards (velocity, friction): less out of a hold
    shift = hold_index + H.locked_shift
    if mode != MODE_LOCKED:
        state[shift] = 0.0  # a later lock starts its shift from none
    if mode == MODE_TENSION:
        dropped = 0
        for i in range(4):
            if health[i] <= 0.0:
                dropped = i
        status = allocate_tension_into(
            je, dropped, tau, model[M.fmin : M.fmin + 4], model[M.fmax : M.fmax + 4],
            FLOAT_TENSION_N, f_d, w33, w3,
        )  # fmt: skip
        lam = -FLOAT_TENSION_N
        if status == ALLOC_RANK_DEFICIENT:
            mode = MODE_HOLD
            state[mode_index] = MODE_HOLD
            for k in range(3):
                state[hold_index + H.pose + k] = state[E.q + k]
    elif mode != MODE_HOLD:
        # A locked leg takes part in the allocation: its share is the rigid
        # link's reaction (no command reaches it; its force is not controlled).
        weights = np.ones(4) if mode == MODE_LOCKED else health
        status, lam = allocate_into(
            je, weights, tau, model[M.fmin : M.fmin + 4], model[M.fmax : M.fmax + 4], preload_n,
            f_d, n, w33, w3,
        )  # fmt: skip
        if mode == MODE_LOCKED and status == ALLOC_OK:
            status, lam, state[shift] = load_locked_leg(
                je, health, tau, model[M.fmin : M.fmin + 4], model[M.fmax : M.fmax + 4],
                preload_n, status, lam, f_d, n, w33, w3, state[shift],
                LOCKED_SHIFT_SLEW_N_PER_S * period_s,
            )  # fmt: skip
        if status == ALLOC_RANK_DEFICIENT:
            mode = MODE_HOLD
            state[mode_index] = MODE_HOLD
            for k in range(3):
                state[hold_index + H.pose + k] = state[E.q + k]
        blend = hold_index + H.blend
        if mode == MODE_LOCKED and state[blend] > 0.0:
            # Just locked: from the forces the legs hold to the locked-leg
            # allocation's (a convex combination: the torque moves smoothly
            # from the one to the other, no force target jumps).
            r = state[blend]
            state[blend] = max(0.0, r - period_s / LOCK_ENTRY_S)
            for i in range(4):
                f_held = meas[MEAS.pa + i] * model[M.aa] - meas[MEAS.pb + i] * model[M.ab]
                f_d[i] = (1.0 - r) * f_d[i] + r * f_held
        if mode == MODE_FOUR_LEGS and state[blend] > 0.0:
            r = state[blend]
            from_held = state[hold_index + H.blend_leg]
            blend_s = REJOIN_S
            if from_held >= BLEND_HELD:  # after a locked phase: by its length
                blend_s = rejoin_s(state[hold_index + H.locked_cycles] * period_s)
            state[blend] = max(0.0, r - period_s / blend_s)
            if from_held < 0.0 or from_held >= BLEND_HELD:
                # Out of the safe hold or a locked phase: from the forces the
                # legs hold (measured) to the allocation's, so no force error
                # jumps; out of the hold the feed-forwards (of an estimate
                # just rejoined by the returning legs' fresh readings) come
                # in with them.
                if from_held < 0.0:
                    ff_share = 1.0 - r
                for i in range(4):
                    f_held = meas[MEAS.pa + i] * model[M.aa] - meas[MEAS.pb + i] * model[M.ab]
                    f_d[i] = (1.0 - r) * f_d[i] + r * f_held
            else:
                # Bumpless rejoin: a convex combination of the three-leg and the
                # four-leg solutions still gives tau exactly, and the returning
                # leg's force (its chambers near tank after floating) ramps up
                # instead of jumping, which drove its chambers to relief.
                back = int(state[hold_index + H.blend_leg])
                w3legs = np.ones(4)
                w3legs[back] = 0.0
                f3 = np.zeros(4)
                n3 = np.zeros(4)
                st3, lam3 = allocate_into(
                    je, w3legs, tau, model[M.fmin : M.fmin + 4], model[M.fmax : M.fmax + 4],
                    preload_n, f3, n3, w33, w3,
                )  # fmt: skip
                if st3 != ALLOC_RANK_DEFICIENT:
                    for i in range(4):
                        f_d[i] = (1.0 - r) * f_d[i] + r * f3[i]
                    lam = (1.0 - r) * lam + r * lam3
    # The feed-forward's velocity: the reference's and the estimate's, blended once.
    r = ff_reference_share
    v0 = r * qdot_ref[0] + (1.0 - r) * qdot[0]
    v1 = r * qdot_ref[1] + (1.0 - r) * qdot[1]
    v2 = r * qdot_ref[2] + (1.0 - r) * qdot[2]
    for i in range(4):
        pa, pb = meas[MEAS.pa + i], meas[MEAS.pb + i]
        diag[D.fmeas + i] = pa * model[M.aa] - pb * model[M.ab]
        fade = hold_index + H.fade_step + i
        last = hold_index + H.u_last + i
        fresh, stale = hold_index + H.u_fresh + i, hold_index + H.stale + i
        if meas[MEAS.x + i] != state[hold_index + H.x_prev + i]:
            state[stale] = 0.0
            state[hold_index + H.x_prev + i] = meas[MEAS.x + i]
        else:
            state[stale] += 1.0
        if mode != MODE_HOLD and health[i] < 0.0:
            # A locked leg's command fades to 0 (locked_fade_s), from its last good one.
            if state[fade] == 0.0:
                start = state[fresh] if state[stale] <= FRESH_CYCLES else 0.0
                state[last] = start
                state[fade] = max(abs(start) * period_s / locked_fade_s(start), 1e-9)
            mag = max(0.0, abs(state[last]) - state[fade])
            u_out[i] = mag if state[last] > 0.0 else -mag
        elif mode == MODE_HOLD or health[i] <= 0.0:
            u_out[i] = 0.0
            state[fade] = 0.0
        else:
            state[fade] = 0.0
            v = ff_share * (je[i, 0] * v0 + je[i, 1] * v1 + je[i, 2] * v2)
            if friction_ff != 0.0:
                v_ref = je[i, 0] * qdot_ref[0] + je[i, 1] * qdot_ref[1] + je[i, 2] * qdot_ref[2]
                f_d[i] += friction_ff * ff_share * nominal_friction_n(v_ref, model)
            u_out[i] = force_command(
                f_d[i], pressures[i], pressures[4 + i], v, force_gain, feedforward, model
            )
        state[last] = u_out[i]
        if state[stale] == 0.0:
            state[fresh] = u_out[i]
        diag[D.fd + i] = f_d[i]
        diag[D.u + i] = u_out[i]
    diag[D.lambda_] = lam
    diag[D.status] = status
    diag[D.mode] = mode
    return mode


@njit(cache=True)
def constrained_reference(
    ref: F64, health: F64, meas: F64, model: F64, base: F64, plat: F64, mode: int
) -> F64:
    """The reference the three free legs can follow when one leg is locked.

    A locked leg j keeps its length L_j (measured: l_home + x_j), a
    constraint l_j(q) = L_j on the three angles. The pose reference is
    projected onto that surface (Gauss-Newton along grad l_j, the row of
    J E), the rates and accelerations onto its tangent plane, so the
    controller never pushes against the locked cylinder. Otherwise ``ref``.
    """
    if mode != MODE_LOCKED:
        return ref
    j = 0
    for i in range(4):
        if health[i] < 0.0:
            j = i
    length = model[M.lhome + j] + meas[MEAS.x + j]
    out = ref.copy()
    r = np.empty((3, 3))
    e = np.empty((3, 3))
    b = np.empty((4, 3))
    ln = np.empty(4)
    un = np.empty((4, 3))
    jac = np.empty((4, 3))
    grad = np.zeros(3)
    for _ in range(4):
        rotation_into(out[REF.q], out[REF.q + 1], out[REF.q + 2], r)
        ik_into(base, plat, r, b, ln, un, jac)
        rate_map_into(out[REF.q + 1], out[REF.q + 2], e)
        for k in range(3):
            grad[k] = jac[j, 0] * e[0, k] + jac[j, 1] * e[1, k] + jac[j, 2] * e[2, k]
        nn = grad[0] ** 2 + grad[1] ** 2 + grad[2] ** 2
        step = (ln[j] - length) / nn
        for k in range(3):
            out[REF.q + k] -= grad[k] * step
    for block in (REF.qd, REF.qdd):
        dot = grad[0] * out[block] + grad[1] * out[block + 1] + grad[2] * out[block + 2]
        for k in range(3):
            out[block + k] -= grad[k] * dot / nn
    return out


def start_return(state: F64, return_index: int, offset: F64, period_s: float) -> None:
    """Make the reference start ``offset`` (3,) rad away from the scenario's
    and join it as after a locked phase (:func:`structure_reference`): a
    bumpless start from a pose off the reference."""
    largest = float(np.max(np.abs(offset)))
    state[return_index + RT.offset : return_index + RT.offset + 3] = offset
    t_return = min(RETURN_MAX_S, max(RETURN_MIN_S, largest / RETURN_RATE_RAD_S))
    cycles = max(1.0, math.ceil(t_return / period_s - 1e-9))
    state[return_index + RT.cycles] = cycles
    state[return_index + RT.left] = cycles + 1.0  # the first cycle's reference: the start pose


@njit(cache=True)
def structure_reference(
    ref: F64, health: F64, meas: F64, model: F64, base: F64, plat: F64, mode: int,
    state: F64, return_index: int, period_s: float,
) -> F64:  # fmt: skip
    """The reference the controller follows in this structure.

    With a leg locked it is :func:`constrained_reference`, and its offset
    from the scenario's pose reference is kept in ``state[return_index :
    return_index + 3]``. When the leg is back the platform stands where the
    constraint left it, possibly degrees away: the reference returns from
    there over a time T set by the largest offset (:data:`RETURN_RATE_RAD_S`),
    ``ref + c w(s)`` with ``s = t / T`` and ``w = 1 - 10 s^3 + 15 s^4 - 6
    s^5`` (rates and accelerations with ``w'`` and ``w''``), instead of
    jumping, which drove chambers to vapour pressure.

    In the safe hold the slots keep the held pose p (the estimate) and a
    negative cycle count. When the drives are back (the hold ends) the
    reference joins from p at rest, ``p w(s) + ref (1 - w(s))``: its pose is
    the held one and its rate zero at the join, the scenario's at the end.
    """
    off, rem, dur = return_index + RT.offset, return_index + RT.left, return_index + RT.cycles
    if mode == MODE_HOLD:
        largest = 0.0
        for k in range(3):
            state[off + k] = state[E.q + k]
            largest = max(largest, abs(state[E.q + k] - ref[REF.q + k]))
        t_return = min(RETURN_MAX_S, max(RETURN_MIN_S, largest / RETURN_RATE_RAD_S))
        t_return = max(t_return, hold_return_s(ref))
        state[dur] = -max(1.0, math.ceil(t_return / period_s - 1e-9))  # < 0: from a pose
        state[rem] = -state[dur]
        return ref
    if mode == MODE_LOCKED:
        out = constrained_reference(ref, health, meas, model, base, plat, mode)
        largest = 0.0
        for k in range(3):
            state[off + k] = out[REF.q + k] - ref[REF.q + k]
            largest = max(largest, abs(state[off + k]))
        t_return = min(RETURN_MAX_S, max(RETURN_MIN_S, largest / RETURN_RATE_RAD_S))
        state[dur] = max(1.0, math.ceil(t_return / period_s - 1e-9))  # whole cycles
        state[rem] = state[dur]
        return out
    if state[rem] <= 0.0:
        return ref
    state[rem] -= 1.0
    cycles = abs(state[dur])
    x = 1.0 - state[rem] / cycles
    t_return = cycles * period_s
    w = 1.0 - x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
    dw = -30.0 * x * x * (1.0 - x) ** 2 / t_return
    ddw = -60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / t_return**2
    out = ref.copy()
    if state[dur] < 0.0:  # from the held pose p: p w + ref (1 - w)
        for k in range(3):
            c = state[off + k] - ref[REF.q + k]
            out[REF.q + k] += c * w
            out[REF.qd + k] += c * dw - ref[REF.qd + k] * w
            out[REF.qdd + k] += c * ddw - 2.0 * ref[REF.qd + k] * dw - ref[REF.qdd + k] * w
        return out
    for k in range(3):
        c = state[off + k]
        out[REF.q + k] += c * w
        out[REF.qd + k] += c * dw
        out[REF.qdd + k] += c * ddw
    return out


@njit(cache=True)
def integrate_conditionally(
    integral: float, err: float, period_s: float, limit: float, saturated: bool
) -> float:
    """One step of int e (rad s) with conditional-integration anti-windup.

    While the actuators saturate, a step that would grow |int e| is skipped
    (the integral may only unwind); otherwise it integrates freely within the
    hard bound ``limit``.
    """
    step = err * period_s
    if saturated and step * integral > 0.0:
        return integral
    return min(limit, max(-limit, integral + step))


@njit(cache=True)
def saturated(diag: F64) -> float:
    """1.0 if this cycle's allocation clipped a force or a valve command hit +-1."""
    if diag[D.status] == ALLOC_SATURATED:
        return 1.0
    for i in range(4):
        if abs(diag[D.u + i]) >= 1.0:
            return 1.0
    return 0.0
