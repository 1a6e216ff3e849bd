"""The estimator and a reading the link held (controller.estimator): a CAN
master keeps a faulted drive's last position and gives the fresh one when
the drive is back. The refresh steps the pose (the round trip through the
legs' lengths gives the true pose back) but not the rate, which stays the
one of the readings had the position stayed held; a reading that never
repeats is differenced as before, to the bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.estimator import E_SIZE, E, derivative_filter_coefficient, estimate_into
from plant.kinematics import leg_lengths, make_scratch
from plant.params import PlantConfig

GEOMETRY = PlantConfig().geometry
HOME = leg_lengths(GEOMETRY, np.zeros(3))
PERIOD_S = 2e-3
FILTER_A = derivative_filter_coefficient(60.0, PERIOD_S)
LIVE_CYCLES = 20
LINEAR_SHARE = 0.05
"""What the first-order step G dl may leave of the rate kick: the rest is
second order in the step (at most 1.9 % in 300 random draws of these
strategies, steps up to 14 mm; 0.9 % under 5 mm, 0.16 % under 1 mm)."""

poses = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-5.0, 5.0)).map(
    lambda d: np.radians(np.array(d))
)
rates = st.tuples(*[st.floats(-0.3, 0.3)] * 3).map(np.array)


def estimate(q0, rate, leg, held_cycles, refresh, may_be_held):  # type: ignore[no-untyped-def]
    """The estimator over the pose ramp q0 + rate t from the legs' exact
    lengths, leg ``leg``'s position held for ``held_cycles`` and, if
    ``refresh``, fresh again in the last cycle; its state and the true pose."""
    est = np.zeros(E_SIZE)
    est[E.q : E.q + 3] = q0
    lengths, q_new, scratch = np.zeros(4), np.zeros(3), make_scratch()
    flags = np.zeros(4)
    flags[leg] = 1.0 if may_be_held else 0.0
    held = None
    for k in range(LIVE_CYCLES + held_cycles + 1):
        q = q0 + rate * k * PERIOD_S
        x = leg_lengths(GEOMETRY, q) - HOME
        if k >= LIVE_CYCLES:
            held = x[leg] if held is None else held
            if k < LIVE_CYCLES + held_cycles or not refresh:
                x[leg] = held
        estimate_into(GEOMETRY.base_points, GEOMETRY.platform_points, HOME, x, np.ones(4), flags,
                      PERIOD_S, FILTER_A, est, lengths, q_new, scratch)  # fmt: skip
    return est, q


@settings(max_examples=60, deadline=None)
@given(q0=poses, rate=rates, leg=st.integers(0, 3), held_cycles=st.integers(2, 100))
def test_a_held_reading_refreshed_steps_the_pose_not_the_rate(q0, rate, leg, held_cycles):
    fresh, q_true = estimate(q0, rate, leg, held_cycles, refresh=True, may_be_held=True)
    still_held, _ = estimate(q0, rate, leg, held_cycles, refresh=False, may_be_held=True)
    unflagged, _ = estimate(q0, rate, leg, held_cycles, refresh=True, may_be_held=False)
    qd = slice(E.qdot, E.qdot + 3)
    # All four readings fresh again: the pose is the true one (IK -> FK).
    np.testing.assert_allclose(fresh[E.q : E.q + 3], q_true, rtol=0, atol=1e-9)
    # The kick the refresh gives a plain difference, and what is left of it.
    kick = np.abs(unflagged[qd] - still_held[qd]).max()
    left = np.abs(fresh[qd] - still_held[qd]).max()
    assert left <= LINEAR_SHARE * kick + 1e-12


@settings(max_examples=30, deadline=None)
@given(q0=poses, rate=rates.filter(lambda w: np.abs(w).min() > 0.01), leg=st.integers(0, 3))
def test_a_reading_that_never_repeats_is_differenced_as_before(q0, rate, leg):
    """Every leg moving (no reading repeats): the flag changes nothing."""
    flagged, _ = estimate(q0, rate, leg, 0, refresh=False, may_be_held=True)
    plain, _ = estimate(q0, rate, leg, 0, refresh=False, may_be_held=False)
    np.testing.assert_array_equal(flagged, plain)
