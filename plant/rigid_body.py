"""Platform-plus-payload rigid body rotating about O (docs/model.md §3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from plant.config import ParameterError, require_finite, require_positive
from plant.ranges import Range, check_ranges

Vec3 = tuple[float, float, float]
GRAVITY_M_PER_S2 = 9.81


@dataclass(frozen=True)
class Payload:
    """Mass properties of the moving platform with its payload.

    ``com_m`` and ``inertia_kg_m2`` are in the moving frame; the inertia is
    about O (not about the centre of mass) and given by its six independent
    entries (Ixx, Iyy, Izz, Ixy, Ixz, Iyz).
    """

    mass_kg: float = 1500.0
    com_m: Vec3 = (0.0, 0.0, 0.30)
    inertia_kg_m2: tuple[float, float, float, float, float, float] = (
        300.0, 300.0, 200.0, 0.0, 0.0, 0.0,
    )  # fmt: skip

    RANGES: ClassVar[dict[str, Range]] = {
        "mass_kg": Range(1.0, 1e5, "kg", "a desk rig to a flight-simulator cabin"),
        "com_m": Range(-5.0, 5.0, "m", "centre of mass near the platform"),
        "inertia_kg_m2": Range(-1e6, 1e6, "kg m^2", "moments of such payloads"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        require_positive("mass_kg", self.mass_kg)
        for i, c in enumerate(self.com_m):
            require_finite(f"com_m[{i}]", c)
        eig = np.linalg.eigvalsh(self.inertia_matrix)
        if eig[0] <= 0.0:
            raise ParameterError("inertia_kg_m2", "inertia matrix must be positive definite")
        # Triangle inequality of principal moments (a physical rigid body).
        if 2.0 * eig.max() > eig.sum() * (1.0 + 1e-9):
            raise ParameterError("inertia_kg_m2", "principal moments violate I1 + I2 >= I3")

    @property
    def inertia_matrix(self) -> np.ndarray:
        """I^m about O in the moving frame, (3, 3), kg m^2."""
        ixx, iyy, izz, ixy, ixz, iyz = self.inertia_kg_m2
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


@njit(cache=True)
def gravity_torque_into(r: np.ndarray, com_m: np.ndarray, mg: float, out: np.ndarray) -> None:
    """(R c) x (0, 0, -m g), the gravity torque about O in the fixed frame, N m.

    ``r`` (3, 3) the rotation, ``com_m`` (3,) the centre of mass in the moving
    frame (m), ``mg`` the weight (N); writes ``out`` (3,).
    """
    gravity_torque_at_into(r, com_m, 0, mg, out)


@njit(cache=True, inline="always")
def gravity_torque_at_into(
    r: np.ndarray, v: np.ndarray, i: int, mg: float, out: np.ndarray
) -> None:
    """:func:`gravity_torque_into` with the centre of mass at ``v[i : i + 3]``
    (a slice would cost an array view in the plant's hot path)."""
    cx = r[0, 0] * v[i] + r[0, 1] * v[i + 1] + r[0, 2] * v[i + 2]
    cy = r[1, 0] * v[i] + r[1, 1] * v[i + 1] + r[1, 2] * v[i + 2]
    out[0] = -cy * mg
    out[1] = cx * mg
    out[2] = 0.0


@njit(cache=True)
def rotated_inertia_into(r: np.ndarray, inertia_m: np.ndarray, out: np.ndarray) -> None:
    """I_B = R I^m R^T (3, 3), kg m^2; ``inertia_m`` is I^m flattened row-major (9,)."""
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                rik = r[i, k]
                for m in range(3):
                    acc += rik * inertia_m[3 * k + m] * r[j, m]
            out[i, j] = acc


def gravity_torque(payload: Payload, r: np.ndarray) -> np.ndarray:
    """(R c) x (m g) about O in the fixed frame for rotation matrices r (..., 3, 3)."""
    rr = np.asarray(r, dtype=np.float64)
    flat = rr.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 3))
    com = np.asarray(payload.com_m, dtype=np.float64)
    mg = payload.mass_kg * GRAVITY_M_PER_S2
    for k in range(flat.shape[0]):
        gravity_torque_into(np.ascontiguousarray(flat[k]), com, mg, out[k])
    return out.reshape(rr.shape[:-1])
