"""State estimate from the drives' sensors only (docs/model.md §5).

q by forward kinematics of the measured piston positions (Gauss-Newton
from the last solution, with the four-sensor consistency residual), qdot
by a first-order filtered ("dirty") derivative of q:

    qdot_k = a qdot_{k-1} + (1 - a) (q_k - q_{k-1}) / T,  a = exp(-2 pi f_c T).

A reading the drive link held (a CAN master keeps a faulted drive's last
position while it is down and gives the fresh one when the drive comes
back) stands still for cycles and then steps by all the motion it missed,
a fraction of a millimetre that the difference above turns into a rate
spike (K_d times it in the VSC's torque). For a leg the caller says the
link may hold (a locked drive's, ``may_be_held``), a change that follows an
exact repeat is such a step: as a bumpless transfer re-seeds a derivative's
memory at a known step in its input, the step in q it makes (to first
order G dl, G = (J^T W J)^-1 J^T W the forward kinematics' sensitivity to
the lengths, J = J E) is left out of the difference. The pose takes the
step (the proportional part), the rate does not. A live reading carries
noise and never repeats to the bit, so nothing else changes; a quantised
one at rest may, and then loses one cycle's change of one leg to the rate.

Estimator state (E_SIZE,): q (3), qdot (3), initialised flag, residual,
the last cycle's piston positions (4), whether each repeated the one
before (4).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from numba import njit

from plant.kinematics import fk_into, solve3_into
from plant.layout import Layout, entries
from plant.types import F64


class EstimateFields(NamedTuple):
    """The estimator's state (the head of every compiled controller's state)."""

    q: int = entries(3, "rad", "pose from forward kinematics")
    qdot: int = entries(3, "rad/s", "filtered derivative of q")
    init: int = entries(1, "", "1.0 once the first sample is in")
    residual: int = entries(1, "m", "forward-kinematics residual")
    x_prev: int = entries(4, "m", "the last cycle's piston positions")
    repeated: int = entries(4, "", "1.0 where the last position repeated the one before exactly")


ESTIMATE = Layout(EstimateFields)
E = ESTIMATE.at
E_SIZE = ESTIMATE.size
FK_TOL_RAD = 1e-12
FK_MAX_ITER = 8


@njit(cache=True)
def estimate_into(
    base: F64,
    plat: F64,
    home_lengths: F64,
    piston_positions: F64,
    weights: F64,
    may_be_held: F64,
    period_s: float,
    filter_a: float,
    est: F64,
    lengths: F64,
    q_new: F64,
    scratch: tuple[F64, F64, F64, F64, F64, F64, F64, F64, F64, F64],
) -> bool:
    """Update ``est`` in place from one set of piston positions; returns FK convergence.

    ``weights`` (4,) weigh each leg in the forward kinematics; ``may_be_held``
    (4,) is 1.0 for a leg whose reading the link may hold (a step after an
    exact repeat moves q, not qdot; see the module docstring), 0.0 otherwise.
    ``lengths`` (4,) and ``q_new`` (3,) are scratch.
    """
    for i in range(4):
        lengths[i] = home_lengths[i] + piston_positions[i]
    for k in range(3):
        q_new[k] = est[E.q + k]
    ok, res, _ = fk_into(base, plat, lengths, weights, q_new, FK_TOL_RAD, FK_MAX_ITER, scratch)
    finite = math.isfinite(q_new[0]) and math.isfinite(q_new[1]) and math.isfinite(q_new[2])
    if not finite:
        return False
    first = est[E.init] == 0.0
    if first:
        for k in range(3):
            est[E.qdot + k] = 0.0
        est[E.init] = 1.0
    else:
        # The held readings' steps: J^T W dl solved with the J^T W J the last
        # Gauss-Newton iteration left (scratch 6: J E, 7: J^T W J; 8 and 9
        # are free), the first-order step in q they make.
        je, jtj, rhs, step = scratch[6], scratch[7], scratch[8], scratch[9]
        any_step = False
        for k in range(3):
            rhs[k] = 0.0
        for i in range(4):
            dl = piston_positions[i] - est[E.x_prev + i]
            if may_be_held[i] != 0.0 and est[E.repeated + i] != 0.0 and dl != 0.0:
                any_step = True
                for k in range(3):
                    rhs[k] += weights[i] * je[i, k] * dl
        if not (any_step and solve3_into(jtj, rhs, step)):
            for k in range(3):
                step[k] = 0.0
        for k in range(3):
            raw = (q_new[k] - est[E.q + k] - step[k]) / period_s
            est[E.qdot + k] = filter_a * est[E.qdot + k] + (1.0 - filter_a) * raw
    for k in range(3):
        est[E.q + k] = q_new[k]
    for i in range(4):
        same = not first and piston_positions[i] == est[E.x_prev + i]
        est[E.repeated + i] = 1.0 if same else 0.0
        est[E.x_prev + i] = piston_positions[i]
    est[E.residual] = res
    return ok


def derivative_filter_coefficient(cutoff_hz: float, period_s: float) -> float:
    """a = exp(-2 pi f_c T) of the filtered derivative."""
    return math.exp(-2.0 * math.pi * cutoff_hz * period_s)
