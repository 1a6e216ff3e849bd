"""Platform-plus-payload rigid body rotating about O (docs/model.md §3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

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


def gravity_torque(payload: Payload, r: np.ndarray) -> np.ndarray:
    """(R c) x (m g) about O in the fixed frame, for rotation matrix r (..., 3, 3)."""
    c = np.einsum("...ij,j->...i", r, np.asarray(payload.com_m))
    g = np.array([0.0, 0.0, -payload.mass_kg * GRAVITY_M_PER_S2])
    return np.cross(c, g)
