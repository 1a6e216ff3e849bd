"""A locked leg's command fade and the force blend after the lock, on the
VSC's own cycle (issue 22): the platform at rest at home, constant chamber
pressures, a leg reported locked (health -1) for a while and then back.

The fade's length follows the command it fades from (the leg's flow and so
its speed fall with the command: a fast leg is not stopped on its own oil
column within 30 ms), bounded so a leg that moves unseen does not move far;
the blend after the lock follows the lock's length (a long lock leaves the
platform behind the reference, and the force loops' gain must come back
slowly, or the catch-up drives the rejoining leg's chamber low)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from controller.base import N_DIAG, D
from controller.nominal import NominalModel
from controller.structure import (
    LOCKED_FADE_MAX_S,
    LOCKED_FADE_RATE_PER_S,
    LOCKED_FADE_S,
    REJOIN_MAX_S,
    REJOIN_PER_LOCKED,
    REJOIN_S,
)
from controller.vsc import VariableStructureController, VscGains
from plant.params import PlantConfig
from plant.sensors import MEASUREMENTS

PERIOD_S = 2e-3
MODEL = NominalModel.from_config(PlantConfig())


def run(leg: int, pa_leg_pa: float, free_cycles: int, locked_cycles: int, after: int,
        creep: bool):  # type: ignore[no-untyped-def]  # fmt: skip
    """Each cycle's diagnostics (commands, force targets): ``free_cycles``
    with every leg healthy (with ``creep``, leg ``leg``'s position creeping
    by 0.1 um a cycle: a fresh reading), then ``locked_cycles`` with it
    locked (its reading held), then ``after`` with it back."""
    ctl = VariableStructureController(MODEL, VscGains(), PERIOD_S)
    state = ctl.initial_state(np.zeros(3))
    meas = np.zeros(12)
    meas[MEASUREMENTS.slice("pa")], meas[MEASUREMENTS.slice("pb")] = 8e6, 10e6
    meas[MEASUREMENTS.slice("pa").start + leg] = pa_leg_pa
    ref = np.zeros(9)
    u, diag = np.zeros(4), np.zeros(N_DIAG)
    out = []
    x = MEASUREMENTS.slice("x").start + leg
    for k in range(free_cycles + locked_cycles + after):
        health = np.ones(4)
        if free_cycles <= k < free_cycles + locked_cycles:
            health[leg] = -1.0
        elif creep and k < free_cycles:
            meas[x] += 1e-7
        ctl.step(state, meas, ref, health, u, diag)
        out.append(diag.copy())
    return np.array(out)


@settings(max_examples=25, deadline=None)
@given(leg=st.integers(0, 3), pa_mpa=st.floats(1.0, 20.0))
@example(leg=0, pa_mpa=3.125)  # |u0| / rate just under LOCKED_FADE_MAX_S
@example(leg=0, pa_mpa=1.0)  # beyond it: the longest fade
def test_a_locked_legs_command_fades_at_a_bounded_rate(leg, pa_mpa):
    """From the last good command u0 the locked leg's command falls by equal
    steps to 0: within LOCKED_FADE_S when that is slow enough, else at
    LOCKED_FADE_RATE_PER_S, but never longer than LOCKED_FADE_MAX_S."""
    free = 20
    rows = run(leg, pa_mpa * 1e6, free, 80, 0, creep=True)
    u0 = rows[free - 1, D.u + leg]
    fade = np.abs(rows[free:, D.u + leg])
    assume(abs(u0) > 1e-3)  # a command to fade
    steps = -np.diff(np.concatenate([[abs(u0)], fade]))
    moving = steps[fade > 0.0]
    assert np.all(moving >= 0.0)
    np.testing.assert_allclose(moving, moving[0], rtol=1e-9)  # a linear fade
    n = int(np.count_nonzero(fade)) + 1  # cycles until it is 0
    t_fade = n * PERIOD_S
    assert t_fade <= LOCKED_FADE_MAX_S + PERIOD_S + 1e-12
    if abs(u0) <= LOCKED_FADE_RATE_PER_S * LOCKED_FADE_S:
        assert t_fade <= LOCKED_FADE_S + PERIOD_S + 1e-12  # small commands as before
    elif abs(u0) <= LOCKED_FADE_RATE_PER_S * LOCKED_FADE_MAX_S:
        assert moving[0] <= LOCKED_FADE_RATE_PER_S * PERIOD_S * (1 + 1e-9)
        assert t_fade >= abs(u0) / LOCKED_FADE_RATE_PER_S - 1e-12
    else:  # the longest fade
        assert moving[0] <= abs(u0) * PERIOD_S / LOCKED_FADE_MAX_S * (1 + 1e-9)
        assert t_fade >= LOCKED_FADE_MAX_S - 1e-12


@settings(max_examples=25, deadline=None)
@given(leg=st.integers(0, 3), locked=st.integers(1, 150))
def test_the_force_blend_after_a_lock_lasts_by_the_locks_length(leg, locked):
    """After ``locked`` cycles locked, every leg's force target moves from
    the force it holds to the allocation's over clip(REJOIN_PER_LOCKED T_l,
    REJOIN_S, REJOIN_MAX_S) (T_l the lock's length): the last cycle a target
    changes is that many periods after the leg is back."""
    free, after = 10, int(REJOIN_MAX_S / PERIOD_S) + 20
    rows = run(leg, 8e6, free, locked, after, creep=False)
    fd = rows[free + locked :, D.fd : D.fd + 4]
    changing = np.flatnonzero(np.abs(np.diff(fd, axis=0)).max(axis=1) > 1e-6)
    last = int(changing.max()) + 1  # cycles after the rejoin
    blend_s = min(REJOIN_MAX_S, max(REJOIN_S, REJOIN_PER_LOCKED * locked * PERIOD_S))
    assert abs(last - math.ceil(blend_s / PERIOD_S)) <= 1
    assert np.abs(fd[0] - fd[-1]).max() > 100.0  # held and allocated forces differ
