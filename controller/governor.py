"""Reference governor: the reference slowed down while the valves cannot follow it.

A valve-controlled cylinder fills its driven chamber through one land:
extending, Q_A = K_v y sqrt(p_S - p_A) <= K_v sqrt(p_S - p_A) at a fully
open spool (retracting: A_B and p_B). A reference whose leg velocity asks
for more flow than that pulls the piston away from its oil: the valve
saturates and the chamber falls towards vapour pressure. The governor runs
each control cycle, before the controller, and gives it the reference
played on a governed time tau with d tau / dt = s in [s_min, 1]:

    q_g = q_d(tau),  qdot_g = s q_d'(tau),  qddot_g = s^2 q_d''(tau) + sdot q_d'(tau).

The scale s follows a target, the largest s <= 1 for which every leg in
service has ``flow_headroom`` times the flow it needs over the next
``preview_s`` of the reference at its present (measured) chamber pressures:

    s* = min_i K_v sqrt(p_S - p_driven,i) / (H A_driven v_i,max),

v_i,max the largest leg velocity of the original reference ahead (per
unit of reference time, J E(q_d) q_d'). s moves towards s* with |sdot| and
|sddot| bounded (``max_rate_per_s``, ``max_accel_per_s2``): tau, the
governed pose and its velocity are continuous and the acceleration has no
step larger than the bounded sdot q_d'. It returns to 1 with the time
constant ``release_s``. While s* = 1 the governor is an identity: s stays
exactly 1 and each cycle's reference row is the original one, bit for bit.

Kernel arrays by named layout (plant.layout): the state GOVERNOR_STATE (GS:
tau as a whole sample index and a fraction, s, sdot, target) and the
constants GOVERNOR_PARAMS (GP, see :func:`pack_params`); the row it logs each
cycle GOVERNOR_ROW (GR: s and tau).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from controller.base import REF
from plant.config import ParameterError
from plant.geometry import Geometry
from plant.hydraulics import CylinderParams
from plant.kinematics import jacobian_rates
from plant.layout import Layout, entries
from plant.ranges import Range, check_ranges
from plant.sensors import MEAS
from plant.types import F64


class GovernorStateFields(NamedTuple):
    """The governor's state (see governor_cycle)."""

    sample: int = entries(1, "", "tau as a whole sample index j")
    fraction: int = entries(1, "1", "tau's fraction u of a sample")
    scale: int = entries(1, "1", "time scale s = dt_ref/dt")
    rate: int = entries(1, "1/s", "its rate sdot")
    target: int = entries(1, "1", "the flow target s*")


GOVERNOR_STATE = Layout(GovernorStateFields)
GS = GOVERNOR_STATE.at
N_GSTATE = GOVERNOR_STATE.size


class GovernorRowFields(NamedTuple):
    """What the governor logs each cycle (the log's governor rows; ungoverned: 1, t)."""

    scale: int = entries(1, "1", "time scale s = dt_ref/dt")
    t_ref: int = entries(1, "s", "the original reference's time tau the row is taken at")


GOVERNOR_ROW = Layout(GovernorRowFields)
GR = GOVERNOR_ROW.at


class GovernorParamFields(NamedTuple):
    """The governor's constants (see pack_params)."""

    on: int = entries(1, "", "1.0 when the governor is enabled")
    headroom: int = entries(1, "1", "flow headroom H")
    min: int = entries(1, "1", "smallest time scale")
    rate: int = entries(1, "1/s", "largest |sdot|")
    accel: int = entries(1, "1/s^2", "largest |sddot|")
    release: int = entries(1, "s", "time constant of the return to s = 1")
    kv: int = entries(1, "m^3/(s sqrt(Pa))", "nominal valve coefficient K_v")
    aa: int = entries(1, "m^2", "piston area A_A")
    ab: int = entries(1, "m^2", "annulus area A_B")
    ps: int = entries(1, "Pa", "supply pressure p_S")
    period: int = entries(1, "s", "control period T")


GOVERNOR_PARAMS = Layout(GovernorParamFields)
GP = GOVERNOR_PARAMS.at
N_GPARAMS = GOVERNOR_PARAMS.size
BLOCK_ROWS = 50_000
SNAP = 1e-4
"""A scale this close to 1 with a target of 1 is set to 1 (its rate to 0):
the return ends in finite time and the reference is the original again."""


@dataclass(frozen=True)
class GovernorConfig:
    """Scenario table ``[governor]``: the reference governor (controller.governor)."""

    enabled: bool = True
    """On by default: it acts only where the valves would not follow (the
    default run never engages it and stays the same to the bit)."""
    flow_headroom: float = 1.35
    """H: flow the open valve must have over what the reference's leg
    velocity needs (the force loop's corrections and the oil's compliance
    need flow beyond the reference's)."""
    preview_s: float = 0.1
    """How far ahead (in reference time) the leg velocities are looked at:
    long enough for s to come down before the peak."""
    min_scale: float = 0.2
    """Lowest time scale s (the reference at a fifth of its speed)."""
    max_rate_per_s: float = 4.0
    """Bound on |ds/dt|, 1/s."""
    max_accel_per_s2: float = 400.0
    """Bound on |d^2 s/dt^2|, 1/s^2."""
    release_s: float = 1.0
    """Time constant of the return towards 1 once the valves can follow again, s."""

    RANGES: ClassVar[dict[str, Range]] = {
        "flow_headroom": Range(1.0, 10.0, "", "1: the open valve's flow exactly"),
        "preview_s": Range(0.0, 2.0, "s", "a few cycles of the fastest reference"),
        "min_scale": Range(0.01, 1.0, "", "a reference slowed at most 100 times"),
        "max_rate_per_s": Range(0.01, 100.0, "1/s", "from 1 to 0.2 in 8 ms to 80 s"),
        "max_accel_per_s2": Range(0.1, 1e5, "1/s^2", "bounded time-scale acceleration"),
        "release_s": Range(1e-3, 100.0, "s", "the return to full speed"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        if not isinstance(self.enabled, bool):
            raise ParameterError("enabled", "must be true or false")


def pack_params(cfg: GovernorConfig, cylinder: CylinderParams, period_s: float) -> F64:
    """The kernel's constants (N_GPARAMS,), on the controller's nominal cylinder."""
    return GOVERNOR_PARAMS.pack(
        on=1.0 if cfg.enabled else 0.0,
        headroom=cfg.flow_headroom,
        min=cfg.min_scale,
        rate=cfg.max_rate_per_s,
        accel=cfg.max_accel_per_s2,
        release=cfg.release_s,
        kv=cylinder.valve_coefficient,
        aa=cylinder.area_a_m2,
        ab=cylinder.area_b_m2,
        ps=cylinder.supply_pressure_pa,
        period=period_s,
    )


def initial_state() -> F64:
    """tau = 0, s = 1, sdot = 0, target 1."""
    g = np.zeros(N_GSTATE)
    g[GS.scale] = g[GS.target] = 1.0
    return g


def leg_velocities(geometry: Geometry, ref: F64) -> F64:
    """Leg velocities (N, 4), m/s, of reference rows ``ref`` (N, 9): J E(q_d) qdot_d
    (in blocks: the kinematics' temporaries of an hour's run would take 0.5 GB)."""
    out = np.empty((len(ref), 4))
    for a in range(0, len(ref), BLOCK_ROWS):
        b = min(a + BLOCK_ROWS, len(ref))
        je = jacobian_rates(geometry, ref[a:b, REF.q : REF.q + 3])
        out[a:b] = np.einsum("nij,nj->ni", je, ref[a:b, REF.qd : REF.qd + 3])
    return out


def preview_tables(geometry: Geometry, ref: F64, preview_cycles: int) -> tuple[F64, F64]:
    """Largest extending and retracting leg speeds (each (N, 4), m/s, >= 0) of
    the reference over samples k .. k + preview_cycles (clipped at the end)."""
    v = leg_velocities(geometry, ref)
    size = preview_cycles + 1
    return (_forward_max(np.ascontiguousarray(np.maximum(v, 0.0)), size),
            _forward_max(np.ascontiguousarray(np.maximum(-v, 0.0)), size))  # fmt: skip


@njit(cache=True)
def _forward_max(a: F64, size: int) -> F64:
    """out[k] = max(a[k : k + size]) per column (a monotone queue: O(N))."""
    n, m = a.shape
    out = np.empty((n, m))
    idx = np.empty(n, np.int64)
    for c in range(m):
        head, tail = 0, 0
        for k in range(n - 1, -1, -1):
            while tail > head and a[idx[tail - 1], c] <= a[k, c]:
                tail -= 1
            idx[tail] = k
            tail += 1
            while idx[head] >= k + size:
                head += 1
            out[k, c] = a[idx[head], c]
    return out


@njit(cache=True, inline="always")
def _hermite5(ref: F64, j: int, u: float, h: float, out: F64) -> None:
    """Quintic Hermite interpolation of the rows (q, q', q'') at j and j + 1, a
    fraction u in (0, 1) of the spacing h between them: q, q', q'' into out (9,)."""
    u2, u3 = u * u, u * u * u
    u4, u5 = u3 * u, u3 * u2
    h0 = 1.0 - 10 * u3 + 15 * u4 - 6 * u5
    h1 = u - 6 * u3 + 8 * u4 - 3 * u5
    h2 = 0.5 * u2 - 1.5 * u3 + 1.5 * u4 - 0.5 * u5
    h3 = 0.5 * u3 - u4 + 0.5 * u5
    h4 = -4 * u3 + 7 * u4 - 3 * u5
    h5 = 10 * u3 - 15 * u4 + 6 * u5
    d0 = -30 * u2 + 60 * u3 - 30 * u4
    d1 = 1.0 - 18 * u2 + 32 * u3 - 15 * u4
    d2 = u - 4.5 * u2 + 6 * u3 - 2.5 * u4
    d3 = 1.5 * u2 - 4 * u3 + 2.5 * u4
    d4 = -12 * u2 + 28 * u3 - 15 * u4
    d5 = 30 * u2 - 60 * u3 + 30 * u4
    e0 = -60 * u + 180 * u2 - 120 * u3
    e1 = -36 * u + 96 * u2 - 60 * u3
    e2 = 1.0 - 9 * u + 18 * u2 - 10 * u3
    e3 = 3 * u - 12 * u2 + 10 * u3
    e4 = -24 * u + 84 * u2 - 60 * u3
    e5 = 60 * u - 180 * u2 + 120 * u3
    for i in range(3):
        p0, v0, a0 = ref[j, REF.q + i], ref[j, REF.qd + i] * h, ref[j, REF.qdd + i] * h * h
        nxt = j + 1
        p1, v1, a1 = ref[nxt, REF.q + i], ref[nxt, REF.qd + i] * h, ref[nxt, REF.qdd + i] * h * h
        out[REF.q + i] = h0 * p0 + h1 * v0 + h2 * a0 + h3 * a1 + h4 * v1 + h5 * p1
        out[REF.qd + i] = (d0 * p0 + d1 * v0 + d2 * a0 + d3 * a1 + d4 * v1 + d5 * p1) / h
        out[REF.qdd + i] = (e0 * p0 + e1 * v0 + e2 * a0 + e3 * a1 + e4 * v1 + e5 * p1) / (h * h)


@njit(cache=True)
def reference_at(ref: F64, j: int, u: float, h: float, out: F64) -> None:
    """The original reference at tau = (j + u) h: row j itself when u = 0."""
    if u == 0.0 or j + 1 >= ref.shape[0]:
        for i in range(9):
            out[i] = ref[j, i]
    else:
        _hermite5(ref, j, u, h, out)


@njit(cache=True)
def flow_target(g: F64, p: F64, vplus: F64, vminus: F64, j: int, meas: F64, health: F64) -> float:
    """s*: the largest scale <= 1 at which every leg in service keeps its flow headroom."""
    target = 1.0
    kv, ps, hr = p[GP.kv], p[GP.ps], p[GP.headroom]
    for i in range(4):
        if health[i] != 1.0:  # a failed or locked drive: its valve is not the controller's
            continue
        if vplus[j, i] > 0.0:
            avail = kv * math.sqrt(max(ps - meas[MEAS.pa + i], 0.0)) / p[GP.aa]
            target = min(target, avail / (hr * vplus[j, i]))
        if vminus[j, i] > 0.0:
            avail = kv * math.sqrt(max(ps - meas[MEAS.pb + i], 0.0)) / p[GP.ab]
            target = min(target, avail / (hr * vminus[j, i]))
    return max(target, p[GP.min])


@njit(cache=True)
def governor_cycle(  # type: ignore[no-untyped-def,unused-ignore]
    g, p, ref, vplus, vminus, meas, health, out, logged
):
    """One cycle: the governed reference row into ``out`` (9,), s and tau (s) into
    ``logged`` (GOVERNOR_ROW); then s, sdot and tau advance by one period from the
    measured pressures ``meas`` (16,: p_A at 4:8, p_B at 8:12, Pa) and
    ``health`` (4,: 1 in service)."""
    j, u, s, sd = int(g[GS.sample]), g[GS.fraction], g[GS.scale], g[GS.rate]
    h = p[GP.period]
    reference_at(ref, j, u, h, out)
    if s != 1.0 or sd != 0.0:
        for i in range(3):
            d1 = out[REF.qd + i]
            out[REF.qd + i] = s * d1
            out[REF.qdd + i] = s * s * out[REF.qdd + i] + sd * d1
    logged[GR.scale], logged[GR.t_ref] = s, (j + u) * h
    target = flow_target(g, p, vplus, vminus, j, meas, health)
    g[GS.target] = target
    if target < s:  # down, braking in time to stop at the target
        want = -min(p[GP.rate], math.sqrt(2.0 * p[GP.accel] * (s - target)))
    else:
        want = min(p[GP.rate], (target - s) / p[GP.release])
    acc = min(max((want - sd) / h, -p[GP.accel]), p[GP.accel])
    sd_new = sd + acc * h
    s_new = s + 0.5 * (sd + sd_new) * h
    if s_new >= 1.0 or (target >= 1.0 and s_new > 1.0 - SNAP):
        s_new, sd_new = 1.0, 0.0
    elif s_new < p[GP.min]:
        s_new, sd_new = p[GP.min], 0.0
    u += 0.5 * (s + s_new)
    while u >= 1.0:
        u -= 1.0
        j += 1
    if j >= ref.shape[0] - 1:
        j, u = ref.shape[0] - 1, 0.0
    g[GS.sample], g[GS.fraction], g[GS.scale], g[GS.rate] = j, u, s_new, sd_new
