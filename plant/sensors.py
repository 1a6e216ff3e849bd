"""Sensors at each drive: piston position, chamber pressures, spool position."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from plant.config import require_finite, require_non_negative
from plant.hydraulics import chamber_pressure
from plant.kinematics import ik_into, rotation_into
from plant.ranges import Range, check_ranges

Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True)
class SensorParams:
    """Sensor resolution, noise and offsets; noise is Gaussian and seeded."""

    position_resolution_m: float = 1e-6
    """Quantisation step of the piston position transducer."""
    position_noise_m: float = 0.0
    pressure_noise_pa: float = 1e4
    """Standard deviation of each pressure reading."""
    pressure_a_offset_pa: Vec4 = (0.0, 0.0, 0.0, 0.0)
    pressure_b_offset_pa: Vec4 = (0.0, 0.0, 0.0, 0.0)
    spool_noise: float = 1e-3
    """Standard deviation of the normalised spool position reading."""
    latency_s: float = 0.0
    """Sensor latency: the controller reads positions, pressures and spools
    sampled this long before (a whole number of control periods; the
    closed loop, engine.closed_loop / engine.compiled_loop, holds them)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "position_resolution_m": Range(
            0.0, 1e-3, "m", "position transducers resolve 0.1 um to 1 mm"
        ),
        "position_noise_m": Range(0.0, 1e-3, "m", "position transducer noise"),
        "pressure_noise_pa": Range(
            0.0, 1e6, "Pa", "pressure transducer noise (1 MPa is already 5 % of supply)"
        ),
        "pressure_a_offset_pa": Range(-5e6, 5e6, "Pa", "transducer offsets"),
        "pressure_b_offset_pa": Range(-5e6, 5e6, "Pa", "transducer offsets"),
        "spool_noise": Range(0.0, 0.1, "", "normalised spool position noise"),
        "latency_s": Range(0.0, 0.1, "s", "sensor-to-controller latency of a servo loop"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        require_non_negative("position_resolution_m", self.position_resolution_m)
        require_non_negative("position_noise_m", self.position_noise_m)
        require_non_negative("pressure_noise_pa", self.pressure_noise_pa)
        require_non_negative("spool_noise", self.spool_noise)
        require_non_negative("latency_s", self.latency_s)
        for name in ("pressure_a_offset_pa", "pressure_b_offset_pa"):
            for i, v in enumerate(getattr(self, name)):
                require_finite(f"{name}[{i}]", v)


# Packed sensor parameters for the compiled measurement kernel.
SP_RES, SP_POS_NOISE, SP_P_NOISE, SP_SPOOL_NOISE, SP_OFFSET_A, SP_OFFSET_B = 0, 1, 2, 3, 4, 8
SP_PVAP = 12  # vapour pressure: a chamber with a void reads it
N_SENSOR_PARAMS = 13
#: Standard-normal variates one measurement consumes.
N_NOISE = 16
#: Measurement vector layout: piston positions (4), p_A (4), p_B (4), spool (4).
N_MEASUREMENTS = 16


def pack_sensor_params(s: SensorParams, vapour_pressure_pa: float = 0.0) -> np.ndarray:
    """The sensor kernel's constants; ``vapour_pressure_pa`` that of the oil (Pa)."""
    v = np.zeros(N_SENSOR_PARAMS)
    v[SP_PVAP] = vapour_pressure_pa
    v[SP_RES], v[SP_POS_NOISE] = s.position_resolution_m, s.position_noise_m
    v[SP_P_NOISE], v[SP_SPOOL_NOISE] = s.pressure_noise_pa, s.spool_noise
    v[SP_OFFSET_A : SP_OFFSET_A + 4] = s.pressure_a_offset_pa
    v[SP_OFFSET_B : SP_OFFSET_B + 4] = s.pressure_b_offset_pa
    return v


@njit(cache=True)
def measure_into(
    x: np.ndarray,
    base: np.ndarray,
    plat: np.ndarray,
    home_lengths: np.ndarray,
    sp: np.ndarray,
    noise: np.ndarray,
    scratch: tuple,  # type: ignore[type-arg,unused-ignore]
    out: np.ndarray,
) -> None:
    """Drive sensor readings (16,) at plant state ``x`` from N_NOISE normal variates."""
    r, _, b, ln, un, jac = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    rotation_into(x[0], x[1], x[2], r)
    ik_into(base, plat, r, b, ln, un, jac)
    res = sp[SP_RES]
    for i in range(4):
        pos = ln[i] - home_lengths[i] + sp[SP_POS_NOISE] * noise[i]
        if res > 0.0:
            pos = np.round(pos / res) * res
        out[i] = pos
        pa = chamber_pressure(x[14 + i], sp[SP_PVAP])
        pb = chamber_pressure(x[18 + i], sp[SP_PVAP])
        out[4 + i] = pa + sp[SP_OFFSET_A + i] + sp[SP_P_NOISE] * noise[4 + i]
        out[8 + i] = pb + sp[SP_OFFSET_B + i] + sp[SP_P_NOISE] * noise[8 + i]
        out[12 + i] = x[6 + i] + sp[SP_SPOOL_NOISE] * noise[12 + i]
