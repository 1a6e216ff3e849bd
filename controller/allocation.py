"""Redundant force allocation (docs/model.md §5).

Find leg forces f (4) with (J E)^T f = tau*: f = pinv((J E)^T) tau* + lambda n
with n spanning the one-dimensional null space. lambda is the internal
preload; every f_i must stay in [f_min_i, f_max_i], which in one dimension
is an intersection of intervals, in closed form. If it is empty the
allocation saturates deterministically (lambda where the largest bound
violation is smallest, then each force clipped) and raises the flag. With
one leg dropped (weight 0) the remaining 3x3 system is solved directly,
without preload.

Orientation of n: its components sum to a positive number, so at home
lambda > 0 means legs 1-3 pushing together against the central joint.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.kinematics import solve3_into
from plant.types import F64

#: Allocation status codes.
ALLOC_OK, ALLOC_SATURATED, ALLOC_RANK_DEFICIENT = 0, 1, 2
#: Smallest usable |det| / (product of row norms) of a 3-leg system (1 for
#: orthogonal legs; legs 2-4 at home: 0.87; legs 1-3 near home: < 0.05, as
#: they cannot yaw). Below it three legs count as rank-deficient.
MIN_THREE_LEG_CONDITION = 0.2


@njit(cache=True)
def _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22):  # type: ignore[no-untyped-def,unused-ignore]
    return (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )


@njit(cache=True)
def three_leg_condition(je: F64, a: int, b: int, c: int) -> float:
    """|det| of legs a, b, c's rows of J E over the product of their norms."""
    d = _det3(
        je[a, 0], je[a, 1], je[a, 2], je[b, 0], je[b, 1], je[b, 2], je[c, 0], je[c, 1], je[c, 2]
    )
    na = math.sqrt(je[a, 0] ** 2 + je[a, 1] ** 2 + je[a, 2] ** 2)
    nb = math.sqrt(je[b, 0] ** 2 + je[b, 1] ** 2 + je[b, 2] ** 2)
    nc = math.sqrt(je[c, 0] ** 2 + je[c, 1] ** 2 + je[c, 2] ** 2)
    if na * nb * nc == 0.0:
        return 0.0
    return abs(d) / (na * nb * nc)


@njit(cache=True)
def null_vector_into(je: F64, n: F64) -> float:
    """Unit null vector of (J E)^T (3x4) by cofactors into ``n``; returns its
    norm before normalising (0 means rank < 3)."""
    # n_j = (-1)^j det of the 3x3 minor of A = je.T without column j.
    for j in range(4):
        rows = [k for k in range(4) if k != j]
        a, b, c = rows[0], rows[1], rows[2]
        d = _det3(
            je[a, 0], je[b, 0], je[c, 0],
            je[a, 1], je[b, 1], je[c, 1],
            je[a, 2], je[b, 2], je[c, 2],
        )  # fmt: skip
        n[j] = d if j % 2 == 0 else -d
    norm = math.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2 + n[3] ** 2)
    if norm == 0.0:
        return 0.0
    sign = 1.0 if n[0] + n[1] + n[2] + n[3] >= 0.0 else -1.0
    for j in range(4):
        n[j] *= sign / norm
    return norm


@njit(cache=True)
def allocate_into(
    je: F64,
    weights: F64,
    tau: F64,
    f_min: F64,
    f_max: F64,
    preload_n: float,
    f_out: F64,
    n_out: F64,
    work33: F64,
    work3: F64,
) -> tuple[int, float]:
    """Allocate generalised force ``tau`` (3,) onto the legs with weight 1.

    ``je`` is J E (4, 3); legs with weight 0 get zero force. Returns
    (status, lambda). ``n_out`` receives the null vector (zeros with
    three legs). ``work33``/``work3`` are scratch.
    """
    active = 0
    for i in range(4):
        if weights[i] > 0.0:
            active += 1
    scale = 0.0
    for i in range(4):
        for k in range(3):
            scale = max(scale, abs(je[i, k]))
    if active == 4:
        # f0 = A^T (A A^T)^-1 tau with A = je^T.
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for i in range(4):
                    acc += je[i, r] * je[i, c]
                work33[r, c] = acc
        if not solve3_into(work33, tau, work3):
            for i in range(4):
                f_out[i] = 0.0
            return ALLOC_RANK_DEFICIENT, 0.0
        for i in range(4):
            f_out[i] = je[i, 0] * work3[0] + je[i, 1] * work3[1] + je[i, 2] * work3[2]
        null_vector_into(je, n_out)
        lo, hi = -math.inf, math.inf
        infeasible = False
        for i in range(4):
            if abs(n_out[i]) < 1e-12:
                if f_out[i] < f_min[i] or f_out[i] > f_max[i]:
                    infeasible = True
                continue
            a = (f_min[i] - f_out[i]) / n_out[i]
            b = (f_max[i] - f_out[i]) / n_out[i]
            if a > b:
                a, b = b, a
            lo = max(lo, a)
            hi = min(hi, b)
        if lo <= hi and not infeasible:
            lam = min(hi, max(lo, preload_n))
            for i in range(4):
                f_out[i] += lam * n_out[i]
            return ALLOC_OK, lam
        lam = minimax_preload(f_out, n_out, f_min, f_max)
        for i in range(4):
            f_out[i] = min(f_max[i], max(f_min[i], f_out[i] + lam * n_out[i]))
        return ALLOC_SATURATED, lam
    for i in range(4):
        n_out[i] = 0.0
        f_out[i] = 0.0
    if active != 3:
        return ALLOC_RANK_DEFICIENT, 0.0
    # Square system A_r f_r = tau on the three active legs.
    cols = np.empty(3, dtype=np.int64)
    k = 0
    for i in range(4):
        if weights[i] > 0.0:
            cols[k] = i
            k += 1
    if three_leg_condition(je, cols[0], cols[1], cols[2]) < MIN_THREE_LEG_CONDITION:
        return ALLOC_RANK_DEFICIENT, 0.0
    for r in range(3):
        for c in range(3):
            work33[r, c] = je[cols[c], r] / scale
    solve3_into(work33, tau, work3)
    status = ALLOC_OK
    for c in range(3):
        i = cols[c]
        f = work3[c] / scale
        if f < f_min[i] or f > f_max[i]:
            status = ALLOC_SATURATED
        f_out[i] = min(f_max[i], max(f_min[i], f))
    return status, 0.0


@njit(cache=True)
def _worst_violation(f0: F64, n: F64, f_min: F64, f_max: F64, lam: float) -> float:
    worst = -math.inf
    for i in range(4):
        g = f0[i] + lam * n[i]
        worst = max(worst, g - f_max[i], f_min[i] - g)
    return worst


@njit(cache=True)
def minimax_preload(f0: F64, n: F64, f_min: F64, f_max: F64) -> float:
    """The preload lambda that minimises the largest bound violation (N) of
    f0 + lambda n when no lambda keeps every leg in range. Each leg's
    violation is the larger of two lines in lambda, so the worst one is a
    convex broken line; its minimum lies where a rising line meets a falling
    one, and there are at most 4 x 4 such crossings to try."""
    best_lam, best = 0.0, math.inf
    for i in range(4):  # lines rising in lambda: +n_i (upper bound) or -n_i (lower)
        for j in range(4):
            for si in (1.0, -1.0):
                for sj in (1.0, -1.0):
                    ri, rj = si * n[i], sj * n[j]
                    if ri <= 1e-12 or rj >= -1e-12:
                        continue
                    # rising:  si*(f0_i - bound_i) + ri*lam ; falling likewise
                    ci = f0[i] - f_max[i] if si > 0 else f_min[i] - f0[i]
                    cj = f0[j] - f_max[j] if sj > 0 else f_min[j] - f0[j]
                    lam = (cj - ci) / (ri - rj)
                    v = _worst_violation(f0, n, f_min, f_max, lam)
                    if v < best:
                        best, best_lam = v, lam
    return best_lam


@njit(cache=True)
def three_leg_rank_ok(je: F64, dropped: int) -> bool:
    """Whether the three legs other than ``dropped`` still control all three axes."""
    rows = [i for i in range(4) if i != dropped]
    return three_leg_condition(je, rows[0], rows[1], rows[2]) >= MIN_THREE_LEG_CONDITION


FLOAT_TENSION_N = 10000.0
"""Tension (N) each of the three remaining legs carries when a passive leg
leaves an axis without a moment arm (leg 4: legs 1-3 are radial and cannot
yaw the platform). Legs in common tension gain a restoring yaw moment as the
platform yaws, about +436 N m/rad per kN (a compression preload's moment
destabilises yaw by as much): 10 kN holds yaw near 0 with about +4.4 kN m/rad
while roll and pitch go on being tracked (20 kN drew a chamber to vapour)."""
MIN_TENSION_CONDITION = 0.05
"""Smallest |det| / (product of row norms) of the tension system below which
the remaining three legs cannot share roll, pitch and a common tension."""


@njit(cache=True)
def tension_rank_ok(je: F64, dropped: int) -> bool:
    """Whether the legs other than ``dropped`` can carry roll and pitch and a
    common tension independently (rows: their roll, pitch columns and ones)."""
    rows = [i for i in range(4) if i != dropped]
    a, b, c = rows[0], rows[1], rows[2]
    d = _det3(je[a, 0], je[b, 0], je[c, 0], je[a, 1], je[b, 1], je[c, 1], 1.0, 1.0, 1.0)
    n0 = math.sqrt(je[a, 0] ** 2 + je[b, 0] ** 2 + je[c, 0] ** 2)
    n1 = math.sqrt(je[a, 1] ** 2 + je[b, 1] ** 2 + je[c, 1] ** 2)
    if n0 * n1 == 0.0:
        return False
    return abs(d) / (n0 * n1 * math.sqrt(3.0)) >= MIN_TENSION_CONDITION


@njit(cache=True)
def allocate_tension_into(
    je: F64, dropped: int, tau: F64, f_min: F64, f_max: F64, tension_n: float, f_out: F64,
    work33: F64, work3: F64,
) -> int:  # fmt: skip
    """Forces on the three legs other than ``dropped``: the roll and pitch
    components of ``tau`` (generalised, N m) and a mean force of -``tension_n``
    (N, tension); the yaw component is left to the tension's restoring
    moment. The dropped leg gets 0. Returns the allocation status."""
    cols = np.empty(3, dtype=np.int64)
    k = 0
    for i in range(4):
        f_out[i] = 0.0
        if i != dropped:
            cols[k] = i
            k += 1
    if not tension_rank_ok(je, dropped):
        return ALLOC_RANK_DEFICIENT
    scale = 0.0
    for c in range(3):
        scale = max(scale, abs(je[cols[c], 0]), abs(je[cols[c], 1]))
    for c in range(3):
        work33[0, c] = je[cols[c], 0] / scale
        work33[1, c] = je[cols[c], 1] / scale
        work33[2, c] = 1.0
    rhs = np.empty(3)
    rhs[0], rhs[1], rhs[2] = tau[0] / scale, tau[1] / scale, -3.0 * tension_n
    if not solve3_into(work33, rhs, work3):
        return ALLOC_RANK_DEFICIENT
    status = ALLOC_OK
    for c in range(3):
        i = cols[c]
        if work3[c] < f_min[i] or work3[c] > f_max[i]:
            status = ALLOC_SATURATED
        f_out[i] = min(f_max[i], max(f_min[i], work3[c]))
    return status


LOCKED_MIN_FORCE_N = 1000.0
"""Compression (N) a locked leg is kept at when the internal force can load
it: its cross-piston leakage equalises its chambers at p = f / (A_A - A_B),
so a locked leg without load drains towards vapour (1 kN: about 1 MPa)."""
LOCKED_SHIFT_SLEW_N_PER_S = 250e3
"""Fastest change of that shift: 500 N a cycle at 500 Hz (its 15 kN in 60 ms).
The free legs' force targets move by about 0.58 of it (the null vector's
share on legs 1-3)."""
LOCKED_PRELOAD_SHIFT_N = 15000.0
"""Largest shift of the internal preload from its target that loading a
locked leg may ask for (a locked leg 4 has a lever only as the platform yaws)."""


@njit(cache=True)
def load_locked_leg(
    je: F64, health: F64, tau: F64, f_min: F64, f_max: F64, preload_n: float, status: int,
    lam: float, f_out: F64, n_out: F64, work33: F64, work3: F64, shift_n: float,
    max_step_n: float,
) -> tuple[int, float, float]:  # fmt: skip
    """Re-allocate with the preload that keeps the locked leg (health < 0) in
    LOCKED_MIN_FORCE_N of compression, if its share f_out is below that and
    the null vector reaches it; the preload moves by at most
    LOCKED_PRELOAD_SHIFT_N and stays in the feasible interval. The shift
    (N, from the allocation's lambda) moves from the last cycle's ``shift_n``
    towards that by at most ``max_step_n``: where the null vector barely
    reaches the leg (a locked leg 4 near zero yaw: n_4 ~ 0.03) the shift
    needed goes from none to the full 15 kN while the leg's share moves by
    0.5 kN, which it crosses within a cycle as the yaw torque changes sign,
    and the free legs' force targets jumped by 9 kN with it. Returns the
    (status, lambda) of the allocation in ``f_out`` and the shift."""
    j = -1
    for i in range(4):
        if health[i] < 0.0:
            j = i
    wanted = 0.0
    if j >= 0 and f_out[j] < LOCKED_MIN_FORCE_N and abs(n_out[j]) >= 1e-6:
        wanted = (LOCKED_MIN_FORCE_N - f_out[j]) / n_out[j]
    wanted = min(LOCKED_PRELOAD_SHIFT_N, max(-LOCKED_PRELOAD_SHIFT_N, wanted))
    shift = shift_n + min(max_step_n, max(-max_step_n, wanted - shift_n))
    if shift == 0.0:
        return status, lam, 0.0
    target = min(preload_n + LOCKED_PRELOAD_SHIFT_N,
                 max(preload_n - LOCKED_PRELOAD_SHIFT_N, lam + shift))  # fmt: skip
    ones = np.ones(4)
    status, lam = allocate_into(je, ones, tau, f_min, f_max, target, f_out, n_out, work33, work3)
    return status, lam, shift


def allocate(
    je: F64, tau: F64, f_min: F64, f_max: F64, preload_n: float = 0.0, weights: F64 | None = None
) -> tuple[F64, F64, int, float]:
    """Python convenience wrapper: returns (f, n, status, lambda)."""
    f = np.zeros(4)
    n = np.zeros(4)
    w = np.ones(4) if weights is None else np.asarray(weights, dtype=np.float64)
    status, lam = allocate_into(
        np.ascontiguousarray(je, dtype=np.float64), w, np.asarray(tau, dtype=np.float64),
        np.asarray(f_min, dtype=np.float64), np.asarray(f_max, dtype=np.float64),
        float(preload_n), f, n, np.empty((3, 3)), np.empty(3),
    )  # fmt: skip
    return f, n, int(status), float(lam)
