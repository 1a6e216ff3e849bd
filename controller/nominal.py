"""The controller's own nominal model of the machine.

The controller never reads the plant's parameters: it is built from a
``PlantConfig`` of its own (the nominal payload may differ from the true
one, as on the real machine). Its numbers are packed once into a flat
vector for the compiled cycle kernels (layout below).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from plant.kinematics import leg_lengths
from plant.params import PlantConfig
from plant.rigid_body import GRAVITY_M_PER_S2

F64 = NDArray[np.float64]

M_AA, M_AB, M_PS, M_PT, M_KV, M_MG = 0, 1, 2, 3, 4, 5
M_COM = 6  # 3
M_IM = 9  # 9
M_FMIN = 18  # 4
M_FMAX = 22  # 4
M_LHOME = 26  # 4
# Nominal friction law (plant.hydraulics.friction_force): viscous, Coulomb,
# Stribeck peak, Stribeck velocity, smoothing velocity.
M_VISC, M_COUL, M_STRIB, M_VS, M_VEPS = 30, 31, 32, 33, 34
N_MODEL = 35


@dataclass(frozen=True)
class NominalModel:
    """Packed nominal model: constants plus hinge points (4, 3) for the kernels."""

    config: PlantConfig
    constants: F64
    base: F64
    plat: F64

    @classmethod
    def from_config(cls, cfg: PlantConfig, force_margin: float = 0.9) -> NominalModel:
        """``force_margin`` shrinks the achievable force range about its centre
        (0.9: allocate within 90 % of [f_min, f_max], away from p_S and p_T)."""
        c = cfg.cylinder
        v = np.zeros(N_MODEL)
        v[M_AA], v[M_AB] = c.area_a_m2, c.area_b_m2
        v[M_PS], v[M_PT] = c.supply_pressure_pa, c.tank_pressure_pa
        v[M_KV] = c.valve_coefficient
        v[M_MG] = cfg.payload.mass_kg * GRAVITY_M_PER_S2
        v[M_COM : M_COM + 3] = cfg.payload.com_m
        v[M_IM : M_IM + 9] = cfg.payload.inertia_matrix.ravel()
        fmin, fmax = c.force_limits_n()
        mid, half = 0.5 * (fmin + fmax), 0.5 * (fmax - fmin) * force_margin
        v[M_FMIN : M_FMIN + 4] = mid - half
        v[M_FMAX : M_FMAX + 4] = mid + half
        v[M_LHOME : M_LHOME + 4] = leg_lengths(cfg.geometry, np.zeros(3))
        v[M_VISC], v[M_COUL], v[M_STRIB] = c.viscous_n_s_per_m, c.coulomb_n, c.stribeck_peak_n
        v[M_VS], v[M_VEPS] = c.stribeck_velocity_m_per_s, c.friction_smoothing_m_per_s
        return cls(
            config=cfg,
            constants=v,
            base=np.ascontiguousarray(cfg.geometry.base_points),
            plat=np.ascontiguousarray(cfg.geometry.platform_points),
        )
