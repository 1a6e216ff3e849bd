"""Top-level plant configuration file: one TOML with one table per part.

    [geometry]    hinge points               (plant.geometry.Geometry)
    [workspace]   task workspace, degrees    (plant.workspace.Workspace)
    [payload]     mass properties            (plant.rigid_body.Payload)
    [cylinder]    cylinder and servo valve   (plant.hydraulics.CylinderParams)
    [sensors]     drive sensors              (plant.sensors.SensorParams)
    [simulation]  integration step, seed     (SimulationParams)

Omitted tables and keys keep the documented defaults (docs/model.md); anything unknown is an
error naming the key and the file (see plant.config).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from plant.config import ParameterError, build, read_toml, require_positive
from plant.geometry import Geometry
from plant.hydraulics import CylinderParams
from plant.ranges import Range, check_ranges
from plant.rigid_body import Payload
from plant.sensors import SensorParams
from plant.workspace import Workspace


@dataclass(frozen=True)
class SimulationParams:
    """Fixed-step integration settings."""

    step_s: float = 1e-4
    """RK4 step; must resolve the 120 Hz spool and the hydraulic modes."""
    seed: int = 0
    """Seed of the sensor noise."""

    RANGES: ClassVar[dict[str, Range]] = {
        "step_s": Range(
            1e-6,
            2e-3,
            "s",
            "the RK4 step must resolve the spool and the hydraulic modes; "
            "below 1 us a run takes hours",
        ),
        "seed": Range(0, 2**63 - 1, "", "a non-negative 64-bit seed"),
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        require_positive("step_s", self.step_s)
        if self.step_s > 2e-3:
            raise ParameterError("step_s", f"{self.step_s} s cannot resolve the 120 Hz spool")
        if self.seed < 0:
            raise ParameterError("seed", "must be non-negative")


@dataclass(frozen=True)
class PlantConfig:
    """Everything that describes the simulated machine."""

    geometry: Geometry = field(default_factory=Geometry)
    workspace: Workspace = field(default_factory=Workspace)
    payload: Payload = field(default_factory=Payload)
    cylinder: CylinderParams = field(default_factory=CylinderParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    simulation: SimulationParams = field(default_factory=SimulationParams)


def load_plant_config(path: str | Path | None) -> PlantConfig:
    """Load a plant configuration file; ``None`` gives the embedded defaults."""
    if path is None:
        return PlantConfig()
    return build(PlantConfig, read_toml(path), str(path))
