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
spool must follow its setpoints (SpoolFollowCheck, within a few cycles)
and the chambers must take the flow the valve law gives (ResponseCheck,
over 50 ms windows), whatever the status word says.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from hil.protocol import PRESSURE_UNIT_PA
from plant.geometry import Geometry
from plant.hydraulics import CylinderParams, valve_flows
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
class ResponseCheck:
    """What a leg's chambers must do under a valve command (flow balance).

    Over a window, chamber A takes in V_cmd = sum Q_A(u, p_A, p_B) dt from
    the valve and must show it as A_A dx + (V_A / beta) dp_A; chamber B
    gives V_cmd = sum Q_B dt and must show A_B dx - (V_B / beta) dp_B. A
    drive whose valve does not act (bypass open, spool stuck) leaves the
    commanded volume unexplained whatever its status word says."""

    kv: float
    supply_pa: float
    tank_pa: float
    laminar_pa: float
    bulk_modulus_pa: float
    area_a_m2: float
    area_b_m2: float
    volume_a0_m3: float
    volume_b0_m3: float
    leak_opening: float = 0.0
    """The valve lands' null-leakage opening (CylinderParams.null_leak_opening)."""
    window_s: float = RESPONSE_WINDOW_S
    tolerance: float = RESPONSE_TOLERANCE
    floor_m3: float = RESPONSE_FLOOR_M3

    @classmethod
    def for_cylinder(cls, cyl: CylinderParams) -> ResponseCheck:
        return cls(
            kv=cyl.valve_coefficient, supply_pa=cyl.supply_pressure_pa,
            tank_pa=cyl.tank_pressure_pa, laminar_pa=cyl.laminar_drop_pa,
            bulk_modulus_pa=cyl.bulk_modulus_pa, area_a_m2=cyl.area_a_m2,
            area_b_m2=cyl.area_b_m2, volume_a0_m3=cyl.volume_a0_m3,
            volume_b0_m3=cyl.volume_b0_m3, leak_opening=cyl.null_leak_opening,
        )  # fmt: skip

    def commanded_m3(self, u: float, p_a: float, p_b: float, dt_s: float) -> tuple[float, float]:
        """(into A, out of B) in dt_s by the valve law (plant.hydraulics.valve_flows), m^3."""
        qa, qb = valve_flows(
            u, p_a, p_b, self.supply_pa, self.tank_pa, self.kv, self.laminar_pa, self.leak_opening
        )
        return qa * dt_s, qb * dt_s

    def observed_m3(
        self, x0: float, x1: float, pa0: float, pa1: float, pb0: float, pb1: float
    ) -> tuple[float, float]:
        """(into A, out of B) that the readings show between two instants, m^3."""
        va = self.volume_a0_m3 + self.area_a_m2 * x0
        vb = self.volume_b0_m3 - self.area_b_m2 * x0
        dx = x1 - x0
        beta = self.bulk_modulus_pa
        return (self.area_a_m2 * dx + va / beta * (pa1 - pa0),
                self.area_b_m2 * dx - vb / beta * (pb1 - pb0))  # fmt: skip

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
