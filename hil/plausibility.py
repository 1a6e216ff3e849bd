"""Master-side plausibility of the drives' actual values.

Each reading is checked on its own (position within the stroke, pressures
within [0, relief + margin], spool within what its setpoints can produce,
position change within what the valve's flow can move the piston in the
time since the last accepted reading), and the four positions together:
the platform has three degrees of freedom and four leg sensors, so the leg
lengths must agree with one pose. The least-squares residual of forward
kinematics is the parity of that redundancy: r = |n^T dl| for a sensor
error dl, with n the unit vector of the left null space of J E. One
redundant sensor detects a fault but cannot say which leg it is in
(the residual points along n whatever the leg), so an inconsistency the
per-leg checks did not isolate leads to a safe hold.

Each leg's readings are also judged against what the master commands: the
spool must follow its setpoints (SpoolFollowCheck, within a few cycles),
position and pressures must obey the valve's flow under the reported
spool (FlowCheck, 10 ms windows, three in a row), and the chambers must
take the flow the valve law gives on the setpoints (ResponseCheck, over
50 ms windows), whatever the status word says.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from hil.protocol import POSITION_UNIT_M, PRESSURE_UNIT_PA, SPOOL_FULL_SCALE
from plant.geometry import Geometry
from plant.hydraulics import CylinderParams, effective_bulk_modulus, valve_flows
from plant.kinematics import fk_into, jacobian_rates, leg_lengths, make_scratch
from plant.sensors import SensorParams
from plant.types import F64

FROZEN_CYCLES = 3
FROZEN_NOISE_FLOOR_PA = 3 * PRESSURE_UNIT_PA
"""Readings bit-identical for FROZEN_CYCLES cycles are a frozen (stuck or
replayed) stream. It is judged only where the pressure sensors' noise is at
least three TPDO counts: with quieter sensors a steady drive's quantised
readings can repeat by themselves."""


RESPONSE_WINDOW_S = 0.05
RESPONSE_TOLERANCE = 0.5
RESPONSE_FLOOR_M3 = 2e-6
"""A leg's response to its valve command, judged over windows of
RESPONSE_WINDOW_S: each chamber's commanded volume (the valve law on the
setpoint and the measured pressures) must be found in the piston's motion
and the chamber's compression to within RESPONSE_TOLERANCE of it plus
RESPONSE_FLOOR_M3. Measured in lockstep at 500 Hz (one window: 25 cycles):
the largest residual beyond half the commanded volume is 0.3 cm^3 in the
default and 2 Hz runs, 1.1 cm^3 in the mismatch run (its 60 Hz spool lags
the model); a floating drive reported ACTIVE leaves 17 cm^3 unexplained."""
RESPONSE_WINDOWS = 2
"""Windows in a row that must fail before the leg counts as failed."""
RESPONSE_COMMAND_LAG = 3
"""Cycles from the master's setpoint to the reading it shows in: the
drive applies it at the next SYNC, the reading of the SYNC after shows
the flow of that period, and the spool's lag adds about one more."""


@dataclass(frozen=True)
class LegValve:
    """What the master knows of one leg's valve and chambers: the nominal
    constants both flow checks (:class:`ResponseCheck`, :class:`FlowCheck`)
    judge readings with, taken from the cylinder's parameters in one place."""

    kv: float
    """Valve coefficient (CylinderParams.valve_coefficient), m^3/(s sqrt(Pa))."""
    supply_pa: float
    tank_pa: float
    laminar_pa: float
    """The orifice law's laminar transition drop (CylinderParams.laminar_drop_pa)."""
    leak_opening: float
    """The valve lands' null-leakage opening (CylinderParams.null_leak_opening)."""
    bulk_modulus_pa: float
    area_a_m2: float
    area_b_m2: float
    volume_a0_m3: float
    volume_b0_m3: float

    @classmethod
    def of(cls, cyl: CylinderParams) -> LegValve:
        return cls(
            kv=cyl.valve_coefficient, supply_pa=cyl.supply_pressure_pa,
            tank_pa=cyl.tank_pressure_pa, laminar_pa=cyl.laminar_drop_pa,
            leak_opening=cyl.null_leak_opening, bulk_modulus_pa=cyl.bulk_modulus_pa,
            area_a_m2=cyl.area_a_m2, area_b_m2=cyl.area_b_m2,
            volume_a0_m3=cyl.volume_a0_m3, volume_b0_m3=cyl.volume_b0_m3,
        )  # fmt: skip

    def flows(self, u: float, p_a: float, p_b: float) -> tuple[float, float]:
        """(into A, out of B) at spool u by the valve law (plant.hydraulics.valve_flows), m^3/s."""
        return valve_flows(u, p_a, p_b, self.supply_pa, self.tank_pa, self.kv, self.laminar_pa,
                           self.leak_opening)  # fmt: skip

    def volumes_m3(self, x_m: float) -> tuple[float, float]:
        """(V_A, V_B) of the chambers at piston position x_m."""
        return self.volume_a0_m3 + self.area_a_m2 * x_m, self.volume_b0_m3 - self.area_b_m2 * x_m


@dataclass(frozen=True)
class ResponseCheck:
    """What a leg's chambers must do under a valve command (flow balance).

    Over a window, chamber A takes in V_cmd = sum Q_A(u, p_A, p_B) dt from
    the valve and must show it as A_A dx + (V_A / beta) dp_A; chamber B
    gives V_cmd = sum Q_B dt and must show A_B dx - (V_B / beta) dp_B. A
    drive whose valve does not act (bypass open, spool stuck) leaves the
    commanded volume unexplained whatever its status word says."""

    leg: LegValve
    window_s: float = RESPONSE_WINDOW_S
    tolerance: float = RESPONSE_TOLERANCE
    floor_m3: float = RESPONSE_FLOOR_M3

    @classmethod
    def for_cylinder(cls, cyl: CylinderParams) -> ResponseCheck:
        return cls(LegValve.of(cyl))

    def commanded_m3(self, u: float, p_a: float, p_b: float, dt_s: float) -> tuple[float, float]:
        """(into A, out of B) in dt_s by the valve law (plant.hydraulics.valve_flows), m^3."""
        qa, qb = self.leg.flows(u, p_a, p_b)
        return qa * dt_s, qb * dt_s

    def observed_m3(
        self, x0: float, x1: float, pa0: float, pa1: float, pb0: float, pb1: float
    ) -> tuple[float, float]:
        """(into A, out of B) that the readings show between two instants, m^3."""
        leg = self.leg
        va, vb = leg.volumes_m3(x0)
        dx = x1 - x0
        beta = leg.bulk_modulus_pa
        return (leg.area_a_m2 * dx + va / beta * (pa1 - pa0),
                leg.area_b_m2 * dx - vb / beta * (pb1 - pb0))  # fmt: skip

    def fails(self, cmd: tuple[float, float], seen: tuple[float, float]) -> bool:
        """Whether either chamber's response misses its command."""
        return any(
            abs(c - o) > self.tolerance * abs(c) + self.floor_m3
            for c, o in zip(cmd, seen, strict=True)
        )


@dataclass
class ResponseWindow:
    """One leg's running window of :class:`ResponseCheck` (the master's state)."""

    start: tuple[float, float, float] | None = None
    """(x m, p_A Pa, p_B Pa) at the window's start."""
    elapsed_s: float = 0.0
    cmd_a: float = 0.0
    cmd_b: float = 0.0
    failed: int = 0
    """Windows in a row that failed."""
    last_p: tuple[float, float] = (0.0, 0.0)
    """The previous reading's (p_A, p_B): the valve law's pressures over the step."""

    def restart(self) -> None:
        self.start, self.elapsed_s, self.cmd_a, self.cmd_b = None, 0.0, 0.0, 0.0

    def step(
        self, check: ResponseCheck, u: float, x: float, p_a: float, p_b: float, dt_s: float
    ) -> bool:
        """Fold in one accepted reading and the setpoint it answers; True once
        RESPONSE_WINDOWS windows in a row failed."""
        last, self.last_p = self.last_p, (p_a, p_b)
        if self.start is None:
            self.start = (x, p_a, p_b)
            return False
        ca, cb = check.commanded_m3(u, last[0], last[1], dt_s)
        self.cmd_a += ca
        self.cmd_b += cb
        self.elapsed_s += dt_s
        if self.elapsed_s < check.window_s - 1e-9:
            return False
        seen = check.observed_m3(self.start[0], x, self.start[1], p_a, self.start[2], p_b)
        bad = check.fails((self.cmd_a, self.cmd_b), seen)
        self.failed = self.failed + 1 if bad else 0
        self.start, self.elapsed_s, self.cmd_a, self.cmd_b = (x, p_a, p_b), 0.0, 0.0, 0.0
        return self.failed >= RESPONSE_WINDOWS


SPOOL_FOLLOW_TOLERANCE = 0.03
"""How far (normalised spool, beyond six standard deviations of its noise)
an ACTIVE drive's spool reading may lie outside what its recent setpoints
can produce (:class:`SpoolFollowCheck`). A third of it covers the inputs
older than the window (at most a full-scale step of 2, settled to
SPOOL_FOLLOW_SETTLED of it); the rest is margin: measured in lockstep at
500 Hz, the largest excess of a healthy drive over the window's span (and
the valve's excursion beyond it) is 0.004 in the 23 runs of the bench's
attacks, the default, 2 Hz, mismatch (60 Hz spool), steps, multi-sine, CSV,
drive-fault and bus-fault scenarios; a replayed drive 4 whose valve the
master drives reaches 0.5."""
SPOOL_FOLLOW_SETTLED = 0.005
"""What a unit step before the check's window may still move the spool
within it (SpoolFollowCheck.settle_s: the step response's variation still
to come)."""
SPOOL_FOLLOW_FAILS = 3
"""Readings in a row beyond the tolerance before the leg counts as failed."""
SPOOL_HISTORY = 1024
"""Setpoints a drive's :class:`SpoolFollowWindow` keeps; a window longer
than that (a valve slower than about 5 Hz at 500 Hz) is not judged."""


def valve_step_response(frequency_hz: float, damping: float, t_s: F64) -> F64:
    """Unit step response of the spool, y'' = w^2 (u - y) - 2 zeta w y'
    from rest (plant.model's valve), at times ``t_s``: the closed forms of
    the under-, critically and over-damped second-order system."""
    w, z = 2 * math.pi * frequency_hz, damping
    t = np.asarray(t_s, dtype=float)
    if z < 1.0:
        wd = w * math.sqrt(1 - z * z)
        return 1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))
    if z == 1.0:
        return 1 - (1 + w * t) * np.exp(-w * t)
    r = math.sqrt(z * z - 1)
    p1, p2 = w * (z - r), w * (z + r)
    return 1 - (p2 * np.exp(-p1 * t) - p1 * np.exp(-p2 * t)) / (p2 - p1)


@functools.lru_cache(maxsize=64)
def spool_settling(frequency_hz: float, damping: float) -> tuple[float, float]:
    """(SpoolFollowCheck.settle_s, .excursion) of a spool of this natural
    frequency and damping, from its step response on 400 001 points (30-50
    ms of numpy: kept per valve, every HIL run builds the check anew)."""
    f, z = frequency_hz, damping
    w = 2 * math.pi * f
    slowest = z * w if z < 1 else w * (z - math.sqrt(z * z - 1))
    t = np.linspace(0.0, 40.0 / slowest, 400_001)
    moves = np.abs(np.diff(valve_step_response(f, z, t)))
    # The variation still to come after each instant (the impulse
    # response's L1 norm from there on) bounds what earlier inputs add.
    to_come = np.cumsum(moves[::-1])[::-1]
    settled = int(np.argmax(to_come <= SPOOL_FOLLOW_SETTLED))
    return float(t[settled]), max(float(moves.sum()) - 1, 0.0) / 2


@dataclass(frozen=True)
class SpoolFollowCheck:
    """Whether an ACTIVE drive's spool reading follows its setpoints.

    The spool is a linear second-order lag of its setpoints (the drive
    applies each at the next SYNC and samples at the one after). Over any
    window its position lies within the span [lo, hi] of the setpoints it
    received in the window, beyond it by at most ``excursion`` (hi - lo)
    (the impulse response's L1 norm: a step's overshoots and undershoots
    summed), and off by what the inputs before the window still contribute,
    below SPOOL_FOLLOW_SETTLED of a step once the window is ``settle_s``
    plus the command lag long. A reading further out than ``tolerance``
    for SPOOL_FOLLOW_FAILS cycles comes from a spool that does not follow:
    stuck, or readings replayed or forged by another node, whatever the
    status word and however quiet the sensors (docs/threat_model.md)."""

    settle_s: float
    excursion: float
    tolerance: float
    supply_pa: float
    """For the verdict: chambers below a tenth of it are taken as floating."""
    lag_cycles: int = RESPONSE_COMMAND_LAG
    fails: int = SPOOL_FOLLOW_FAILS

    @classmethod
    def for_valve(cls, cyl: CylinderParams, sensors: SensorParams) -> SpoolFollowCheck:
        settle_s, excursion = spool_settling(cyl.spool_frequency_hz, cyl.spool_damping)
        return cls(
            settle_s=settle_s,
            excursion=excursion,
            tolerance=SPOOL_FOLLOW_TOLERANCE + 6 * sensors.spool_noise,
            supply_pa=cyl.supply_pressure_pa,
        )

    def window_cycles(self, period_s: float) -> int:
        """Setpoints (the last ones sent) a reading is judged against."""
        return math.ceil(self.settle_s / period_s - 1e-9) + self.lag_cycles + 1

    def excess(self, spool: float, setpoints: Sequence[float]) -> float:
        """How far the reading lies beyond what ``setpoints`` (the window's)
        can produce; <= 0 inside."""
        lo, hi = min(setpoints), max(setpoints)
        return max(lo - spool, spool - hi) - self.excursion * (hi - lo)


@dataclass
class SpoolFollowWindow:
    """One drive's :class:`SpoolFollowCheck` (the master's state)."""

    setpoints: deque[float] = field(default_factory=lambda: deque(maxlen=SPOOL_HISTORY))
    """The setpoints sent, the last one last (as the drive clamps them)."""
    judged: int = 0
    """Readings in a row taken from the drive while ACTIVE and followed."""
    failed: int = 0
    """Readings in a row beyond the tolerance."""
    _window_of: tuple[SpoolFollowCheck, float] | None = field(
        default=None, repr=False, compare=False
    )
    _window: int = field(default=0, repr=False, compare=False)
    """SpoolFollowCheck.window_cycles of the (check, period) last judged with."""

    def push(self, setpoint: float) -> None:
        self.setpoints.append(max(-1.0, min(1.0, setpoint)))

    def restart(self) -> None:
        """A reading not taken, or the drive not ACTIVE (its spool centred):
        judge again once the window holds only setpoints it followed."""
        self.judged = self.failed = 0

    def step(self, check: SpoolFollowCheck, spool: float, period_s: float) -> bool:
        """Fold in one accepted reading; True once SpoolFollowCheck.fails in
        a row lay beyond the tolerance."""
        if self._window_of != (check, period_s):  # (every cycle, four drives)
            self._window_of, self._window = (check, period_s), check.window_cycles(period_s)
        n = self._window
        self.judged += 1
        if self.judged <= n or len(self.setpoints) < n:
            return False  # (a window beyond SPOOL_HISTORY never fills)
        recent = list(islice(reversed(self.setpoints), n))  # the last n, the last first
        bad = check.excess(spool, recent) > check.tolerance
        self.failed = self.failed + 1 if bad else 0
        return self.failed >= check.fails


FLOW_WINDOW_CYCLES = 5
"""Intervals between readings (cycles) one :class:`FlowCheck` verdict sums:
10 ms at 500 Hz, a few times the spool's time constant."""
FLOW_FAILS = 3
"""Windows in a row (a window ends at every reading) beyond the tolerance
before the leg counts as failed: a single forged reading is an endpoint of
two windows FLOW_WINDOW_CYCLES apart, never of consecutive ones."""
FLOW_TOLERANCE = 0.5
"""Of the window's gross commanded volume (the sum of |flow| dt): what the
valve law on sampled readings may miss of the flow (the spool moves
within a cycle, the trapezoid sees its ends). A replay that shows nothing
of an open valve's flow misses all of it (1). Measured in lockstep at
500 Hz, a healthy leg's largest window residual is 0.40 of its allowance
(tolerance x gross + floor) in the 24 runs of the bench's attacks, the
default, 2 Hz, mismatch, steps, multi-sine, CSV, drive-fault and bus-fault
scenarios; the replay whose spool copies the setpoints reaches 1.8 of it
(hidden_locked_leg4_copied_setpoints), accepted forged readings of the
2e5-frame fuzz 17 of it in single windows."""
FLOW_SIGMAS = 6.0
"""Standard deviations of the readings' noise and quanta in the floor."""
FLOW_MARGIN_PA = 2e5
"""A chamber within this of the vapour or the relief pressure is not judged:
there the oil does not follow the pressure equation (a void opens, the
relief valve vents)."""


@dataclass(frozen=True)
class FlowCheck:
    """Whether a leg's readings obey its valve's flow (the continuity of
    each chamber's oil under the reported spool).

    Between two readings chamber A takes Q_A(y, p_A, p_B) - Q_L from the
    valve and the cross-piston leak (plant.hydraulics.valve_flows, Q_L =
    C_in (p_A - p_B); trapezoid over the interval's two readings) and must
    show it as A_A dx + V_A / beta_e dp_A; chamber B gives Q_B - Q_L and
    must show A_B dx - V_B / beta_e dp_B. Summed over FLOW_WINDOW_CYCLES
    intervals, each chamber's residual must stay within FLOW_TOLERANCE of
    the gross commanded volume plus ``floor_m3`` (FLOW_SIGMAS standard
    deviations of what the noise and quanta of position, pressures and
    spool put into the sum). Only a chamber draining to tank is judged (over
    an interval where its supply land is shut at both readings): the supply
    pressure is the machine's, which the master does not measure, and
    judged with the nominal one a supply drop (21 -> 14 MPa) dropped
    healthy legs. The spool is the drive's reading: the spool
    check (:class:`SpoolFollowCheck`) holds it to its setpoints, this one
    holds position and pressures to it. A replay that copies the master's
    setpoints into its spool (they are on the bus) while its position and
    pressures stay put, or loop, shows an open valve between supply and a
    chamber that moves neither piston nor pressure: impossible. What it
    cannot see: a replay that also forges position and pressures as the
    flow law moves them (a model of the leg in the attacker), and chambers
    at the vapour or relief pressure (not judged)."""

    leg: LegValve
    leakage_m3_per_s_pa: float
    """The cross-piston leak C_in (CylinderParams.leakage_m3_per_s_pa)."""
    air_fraction: float
    low_pa: float
    """Chambers below it are not judged (vapour pressure + FLOW_MARGIN_PA)."""
    high_pa: float
    """Nor above it (relief - FLOW_MARGIN_PA)."""
    floor_end_m3: float
    """Per chamber: the noise of a window's two end readings (position and
    pressure), one standard deviation, m^3."""
    floor_flow_m3_per_s: float
    """The commanded flow's noise per reading (spool noise and quantum at
    full supply-to-tank drop), one standard deviation, m^3/s."""
    window: int = FLOW_WINDOW_CYCLES
    tolerance: float = FLOW_TOLERANCE
    sigmas: float = FLOW_SIGMAS
    fails: int = FLOW_FAILS

    @classmethod
    def for_leg(
        cls,
        cyl: CylinderParams,
        sensors: SensorParams,
        position_quantum_m: float = POSITION_UNIT_M,
        pressure_quantum_pa: float = PRESSURE_UNIT_PA,
        spool_quantum: float = 1.0 / SPOOL_FULL_SCALE,
    ) -> FlowCheck:
        """The check for this cylinder and valve behind these sensors, read
        through TPDOs of these quanta (a quantum q adds q^2 / 12 of variance)."""
        v_max = cyl.dead_volume_m3 + max(cyl.area_a_m2, cyl.area_b_m2) * cyl.stroke_m
        beta_min = effective_bulk_modulus(cyl.vapour_pressure_pa + FLOW_MARGIN_PA,
                                          cyl.bulk_modulus_pa, cyl.air_fraction)  # fmt: skip
        var_x = (sensors.position_noise_m**2 + sensors.position_resolution_m**2 / 12
                 + position_quantum_m**2 / 12)  # fmt: skip
        var_p = sensors.pressure_noise_pa**2 + pressure_quantum_pa**2 / 12
        var_y = sensors.spool_noise**2 + spool_quantum**2 / 12
        end = math.sqrt(2 * (cyl.area_a_m2**2 * var_x + (v_max / beta_min) ** 2 * var_p))
        q_full = cyl.valve_coefficient * math.sqrt(cyl.supply_pressure_pa - cyl.tank_pressure_pa)
        return cls(
            leg=LegValve.of(cyl), leakage_m3_per_s_pa=cyl.leakage_m3_per_s_pa,
            air_fraction=cyl.air_fraction,
            low_pa=cyl.vapour_pressure_pa + FLOW_MARGIN_PA,
            high_pa=cyl.relief_pressure_pa - FLOW_MARGIN_PA,
            floor_end_m3=end, floor_flow_m3_per_s=q_full * math.sqrt(var_y),
        )  # fmt: skip

    def floor_m3(self, period_s: float) -> float:
        """The window's floor: FLOW_SIGMAS standard deviations of its noise
        (two end readings; ``window`` trapezoid flows, each reading dt)."""
        flow = self.floor_flow_m3_per_s * period_s * math.sqrt(self.window)
        return self.sigmas * math.hypot(self.floor_end_m3, flow)

    def judged(self, p_a: float, p_b: float) -> bool:
        """Whether a reading's chambers obey the pressure equation."""
        return self.low_pa <= p_a <= self.high_pa and self.low_pa <= p_b <= self.high_pa

    def flows(self, r: tuple[float, float, float, float]) -> tuple[float, float]:
        """(into A, out of B) at reading r = (x m, p_A Pa, p_B Pa, spool),
        m^3/s: the valve law (plant.hydraulics.valve_flows) less the
        cross-piston leak C_in (p_A - p_B)."""
        qa, qb = self.leg.flows(r[3], r[1], r[2])
        ql = self.leakage_m3_per_s_pa * (r[1] - r[2])
        return qa - ql, qb - ql

    def interval(
        self, r0: tuple[float, float, float, float], r1: tuple[float, float, float, float],
        dt_s: float, f0: tuple[float, float] | None = None, f1: tuple[float, float] | None = None,
    ) -> tuple[float, float, float, float]:  # fmt: skip
        """(residual A, residual B, gross A, gross B) of one interval between
        readings r = (x m, p_A Pa, p_B Pa, spool), m^3: commanded minus
        observed, and the commanded volume's |flow| dt (``f0``, ``f1``: the
        readings' :meth:`flows`, when known)."""
        qa0, qb0 = self.flows(r0) if f0 is None else f0
        qa1, qb1 = self.flows(r1) if f1 is None else f1
        h = 0.5 * dt_s
        ca, cb = h * (qa0 + qa1), h * (qb0 + qb1)
        ga, gb = h * (abs(qa0) + abs(qa1)), h * (abs(qb0) + abs(qb1))
        leg = self.leg
        beta, air = leg.bulk_modulus_pa, self.air_fraction
        if air > 0.0:
            ka = 1.0 / effective_bulk_modulus(0.5 * (r0[1] + r1[1]), beta, air)
            kb = 1.0 / effective_bulk_modulus(0.5 * (r0[2] + r1[2]), beta, air)
        else:
            ka = kb = 1.0 / beta
        va, vb = leg.volumes_m3(0.5 * (r0[0] + r1[0]))
        va, vb = va * ka, vb * kb
        dx = r1[0] - r0[0]
        oa = leg.area_a_m2 * dx + va * (r1[1] - r0[1])
        ob = leg.area_b_m2 * dx - vb * (r1[2] - r0[2])
        ra, rb = ca - oa, cb - ob
        # The supply pressure is the machine's, not the master's (a supply
        # drop): a chamber whose supply land is open at either reading is
        # not judged over the interval. The other one drains to tank.
        if r0[3] > 0.0 or r1[3] > 0.0:
            ra = ga = 0.0
        if r0[3] < 0.0 or r1[3] < 0.0:
            rb = gb = 0.0
        return ra, rb, ga, gb

    def excess(self, sums: Sequence[float], floor_m3: float) -> float:
        """How far a window's larger chamber residual lies beyond its
        allowance (tolerance x gross volume + ``floor_m3``), as a fraction of
        the allowance: > 0 fails. ``sums``: the window's intervals summed
        (residual A, residual B, gross A, gross B; :meth:`interval`)."""
        ra, rb, ga, gb = sums
        tol = self.tolerance
        return max(abs(ra) / (tol * ga + floor_m3), abs(rb) / (tol * gb + floor_m3)) - 1.0


@dataclass
class FlowWindow:
    """One drive's :class:`FlowCheck` (the master's state)."""

    last: tuple[float, float, float, float] | None = None
    """The previous accepted reading (x, p_A, p_B, spool)."""
    last_flows: tuple[float, float] = (0.0, 0.0)
    """Its FlowCheck.flows."""
    intervals: deque[tuple[float, float, float, float] | None] = field(default_factory=deque)
    """The last intervals' FlowCheck.interval (None: a chamber not judged)."""
    sums: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    """The judged intervals' sum (every cycle: no re-summing of the window)."""
    unjudged: int = 0
    """Intervals in the window with a chamber not judged."""
    failed: int = 0
    """Windows in a row beyond the allowance."""
    worst: float = -math.inf
    """The largest excess judged so far (FlowCheck.excess; for the bench)."""
    _floor_of: tuple[FlowCheck, float] | None = field(default=None, repr=False, compare=False)
    _floor: float = field(default=0.0, repr=False, compare=False)
    """FlowCheck.floor_m3 of the (check, period) last judged with."""

    def restart(self) -> None:
        """A reading not taken, or the drive not ACTIVE and followed: sum
        again from the next reading on."""
        self.last = None
        self.intervals.clear()
        self.sums[:] = (0.0, 0.0, 0.0, 0.0)
        self.unjudged = self.failed = 0

    def _push(self, iv: tuple[float, float, float, float] | None, window: int) -> None:
        ivs, sums = self.intervals, self.sums
        ivs.append(iv)
        if iv is None:
            self.unjudged += 1
        else:
            sums[0] += iv[0]
            sums[1] += iv[1]
            sums[2] += iv[2]
            sums[3] += iv[3]
        while len(ivs) > window:
            old = ivs.popleft()
            if old is None:
                self.unjudged -= 1
            else:
                sums[0] -= old[0]
                sums[1] -= old[1]
                sums[2] -= old[2]
                sums[3] -= old[3]

    def step(
        self, check: FlowCheck, x: float, p_a: float, p_b: float, spool: float, period_s: float
    ) -> bool:
        """Fold in one accepted reading; True once FlowCheck.fails windows
        in a row lay beyond the allowance."""
        r = (x, p_a, p_b, spool)
        f = check.flows(r)
        last, self.last = self.last, r
        last_f, self.last_flows = self.last_flows, f
        if last is None:
            return False
        ok = check.judged(p_a, p_b) and check.judged(last[1], last[2])
        self._push(check.interval(last, r, period_s, last_f, f) if ok else None, check.window)
        if len(self.intervals) < check.window or self.unjudged:
            return False  # (a window with a chamber at vapour or relief: no verdict)
        if self._floor_of != (check, period_s):
            self._floor_of, self._floor = (check, period_s), check.floor_m3(period_s)
        e = check.excess(self.sums, self._floor)
        if e > self.worst:
            self.worst = e
        self.failed = self.failed + 1 if e > 0.0 else 0
        return self.failed >= check.fails


@dataclass(frozen=True)
class PlausibilityLimits:
    """What a drive's actual values can physically be (SI units)."""

    half_stroke_m: float
    position_margin_m: float
    """End-stop compliance and sensor error beyond the stroke."""
    pressure_min_pa: float
    """Absolute pressure cannot be negative; the sensor's noise band below 0 is allowed."""
    pressure_max_pa: float
    """Relief pressure plus the relief valve's override and noise."""
    velocity_max_m_per_s: float
    """Fastest the valve moves the piston (full opening and supply drop, annulus), x1.5."""
    step_margin_m: float
    spool_tolerance: float
    """How far the spool may overshoot the span of its recent setpoints."""
    frozen_cycles: int = 0
    """Cycles in a row with bit-identical readings after which a drive's
    readings are taken as stuck or replayed (0: not checked). With pressure
    noise of ten 1 kPa counts, two pressures and the spool repeat exactly in
    one cycle about once in 10^5 cycles, three cycles in a row practically
    never; without noise above the TPDO quantum a drive at rest repeats."""
    response: ResponseCheck | None = None
    """The legs' response to their valve commands (None: not checked)."""
    spool_follow: SpoolFollowCheck | None = None
    """The spools' following of their setpoints (None: not checked)."""
    flow: FlowCheck | None = None
    """The readings' obeying their valve's flow (None: not checked)."""

    @classmethod
    def for_cylinder(cls, cyl: CylinderParams, sensors: SensorParams) -> PlausibilityLimits:
        q_max = (
            cyl.rated_flow_l_per_min
            / 60e3
            * math.sqrt(cyl.supply_pressure_pa / (cyl.rated_drop_pa / 2))
        )
        noise_band = 6 * sensors.pressure_noise_pa + 2e3
        return cls(
            half_stroke_m=cyl.stroke_m / 2,
            position_margin_m=1e-3,
            pressure_min_pa=-noise_band,
            pressure_max_pa=cyl.relief_pressure_pa + 1e6 + noise_band,
            velocity_max_m_per_s=1.5 * q_max / cyl.area_b_m2,
            step_margin_m=20 * sensors.position_resolution_m + 6 * sensors.position_noise_m + 1e-4,
            spool_tolerance=0.2 + 6 * sensors.spool_noise,
            frozen_cycles=(
                FROZEN_CYCLES if sensors.pressure_noise_pa >= FROZEN_NOISE_FLOOR_PA else 0
            ),
            response=ResponseCheck.for_cylinder(cyl),
            spool_follow=SpoolFollowCheck.for_valve(cyl, sensors),
            flow=FlowCheck.for_leg(cyl, sensors),
        )

    def position_ok(self, x_m: float) -> bool:
        return abs(x_m) <= self.half_stroke_m + self.position_margin_m

    def pressures_ok(self, p_a: float, p_b: float) -> bool:
        lo, hi = self.pressure_min_pa, self.pressure_max_pa
        return lo <= p_a <= hi and lo <= p_b <= hi

    def step_ok(self, x_m: float, x_last_m: float, dt_s: float) -> bool:
        return abs(x_m - x_last_m) <= self.velocity_max_m_per_s * dt_s + self.step_margin_m

    def spool_ok(self, spool: float, setpoints: list[float]) -> bool:
        """Within the span of the recent setpoints (and centre, where a drive
        that is not following goes) widened by the tolerance."""
        lo, hi = min(0.0, *setpoints), max(0.0, *setpoints)
        tol = self.spool_tolerance
        return lo - tol <= spool <= hi + tol


class ParityCheck:
    """The four leg sensors' consistency residual (m)."""

    def __init__(self, geometry: Geometry, threshold_m: float) -> None:
        self.geometry = geometry
        self.base = geometry.base_points
        self.plat = geometry.platform_points
        self.home = leg_lengths(geometry, np.zeros(3))
        self.threshold_m = threshold_m
        self._q = np.zeros(3)
        self._ln = np.zeros(4)
        self._w = np.ones(4)
        self._scratch = make_scratch()

    def residual(self, positions_m: F64) -> float:
        """Least-squares residual of the four lengths; the pose found seeds the next call."""
        # Every cycle: no temporaries, and the finiteness of three numbers
        # in Python (numpy's all/isfinite on them cost 7 us of 16).
        np.add(self.home, positions_m, out=self._ln)
        q = self._q.copy()
        _, res, _ = fk_into(self.base, self.plat, self._ln, self._w, q, 1e-12, 8, self._scratch)
        if not math.isfinite(res) or not all(map(math.isfinite, q.tolist())):
            self._q[:] = 0.0
            return math.inf
        self._q = q
        return float(res)

    def detectable_offset_m(self, leg: int, q: F64 | None = None) -> float:
        """Smallest offset on ``leg``'s sensor that crosses the threshold at pose q
        (home by default): threshold / |n_leg| with n the unit left null vector of J E."""
        je = jacobian_rates(self.geometry, np.zeros(3) if q is None else q)
        n = np.linalg.svd(je)[0][:, 3]
        return self.threshold_m / max(abs(float(n[leg])), 1e-12)
