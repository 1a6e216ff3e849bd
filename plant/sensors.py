"""Sensors at each drive: piston position, chamber pressures, spool position."""

from __future__ import annotations

from dataclasses import dataclass

from plant.config import require_finite, require_non_negative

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

    def __post_init__(self) -> None:
        require_non_negative("position_resolution_m", self.position_resolution_m)
        require_non_negative("position_noise_m", self.position_noise_m)
        require_non_negative("pressure_noise_pa", self.pressure_noise_pa)
        require_non_negative("spool_noise", self.spool_noise)
        for name in ("pressure_a_offset_pa", "pressure_b_offset_pa"):
            for i, v in enumerate(getattr(self, name)):
                require_finite(f"{name}[{i}]", v)

    @classmethod
    def ideal(cls) -> SensorParams:
        """Noise-free, unquantised sensors (for checks against the true state)."""
        return cls(position_resolution_m=0.0, pressure_noise_pa=0.0, spool_noise=0.0)
