"""Top-level plant configuration file: one TOML with one table per part.

    [geometry]   hinge points            (plant.geometry.Geometry)
    [workspace]  task workspace, degrees (plant.workspace.Workspace)

Omitted tables and keys keep the SPEC defaults; anything unknown is an
error naming the key and the file (see plant.config).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from plant.config import build, read_toml
from plant.geometry import Geometry
from plant.workspace import Workspace


@dataclass(frozen=True)
class PlantConfig:
    """Everything that describes the simulated machine."""

    geometry: Geometry = field(default_factory=Geometry)
    workspace: Workspace = field(default_factory=Workspace)


def load_plant_config(path: str | Path | None) -> PlantConfig:
    """Load a plant configuration file; ``None`` gives the embedded defaults."""
    if path is None:
        return PlantConfig()
    return build(PlantConfig, read_toml(path), str(path))
