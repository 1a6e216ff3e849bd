"""State estimate from the drives' sensors only (docs/model.md §5).

q by forward kinematics of the measured piston positions (Gauss-Newton
from the last solution, with the four-sensor consistency residual), qdot
by a first-order filtered ("dirty") derivative of q:

    qdot_k = a qdot_{k-1} + (1 - a) (q_k - q_{k-1}) / T,  a = exp(-2 pi f_c T).

Estimator state (E_SIZE,): q (3), qdot (3), initialised flag, residual.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from plant.kinematics import fk_into

F64 = NDArray[np.float64]

E_Q, E_QDOT, E_INIT, E_RESIDUAL = 0, 3, 6, 7
E_SIZE = 8
FK_TOL_RAD = 1e-12
FK_MAX_ITER = 8


@njit(cache=True)
def estimate_into(
    base: F64,
    plat: F64,
    home_lengths: F64,
    piston_positions: F64,
    weights: F64,
    period_s: float,
    filter_a: float,
    est: F64,
    lengths: F64,
    q_new: F64,
    scratch: tuple[F64, F64, F64, F64, F64, F64, F64, F64, F64, F64],
) -> bool:
    """Update ``est`` in place from one set of piston positions; returns FK convergence.

    ``lengths`` (4,) and ``q_new`` (3,) are scratch.
    """
    for i in range(4):
        lengths[i] = home_lengths[i] + piston_positions[i]
    for k in range(3):
        q_new[k] = est[E_Q + k]
    ok, res, _ = fk_into(base, plat, lengths, weights, q_new, FK_TOL_RAD, FK_MAX_ITER, scratch)
    finite = math.isfinite(q_new[0]) and math.isfinite(q_new[1]) and math.isfinite(q_new[2])
    if not finite:
        return False
    if est[E_INIT] == 0.0:
        for k in range(3):
            est[E_QDOT + k] = 0.0
        est[E_INIT] = 1.0
    else:
        for k in range(3):
            raw = (q_new[k] - est[E_Q + k]) / period_s
            est[E_QDOT + k] = filter_a * est[E_QDOT + k] + (1.0 - filter_a) * raw
    for k in range(3):
        est[E_Q + k] = q_new[k]
    est[E_RESIDUAL] = res
    return ok


def derivative_filter_coefficient(cutoff_hz: float, period_s: float) -> float:
    """a = exp(-2 pi f_c T) of the filtered derivative."""
    return math.exp(-2.0 * math.pi * cutoff_hz * period_s)
