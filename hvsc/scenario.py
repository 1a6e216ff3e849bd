"""Scenario files: what one closed-loop run does (strict TOML, like all parameters).

Top-level keys and tables (all optional; defaults in brackets):

    duration_s = 10.0            run length
    seed = 0                     sensor-noise seed of the run
    controller = "vsc"           "vsc" | "pid" | "pd" (``hvsc run --controller`` overrides)
    period_s = 1e-3              controller period (a multiple of the plant step)
    computation_delay = false    apply each command one cycle late
    [reference]                  controller.reference.ReferenceConfig
    [plant.*]                    the true machine (plant.params.PlantConfig tables)
    [nominal.*]                  the controller's model of it (same tables)
    [vsc], [vsc.force_loop]      controller.vsc.VscGains
    [pid]                        controller.baselines.PidGains
    [pd], [pd.force_loop]        controller.baselines.PdGains
    [disturbance]                external torque step
    [fault]                      a drive fault or loss
    [log]                        logging options
    [hil], [[hil.faults]]        CAN link for hvsc hil (hil.params)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

from controller.baselines import PdGains, PidGains
from controller.reference import ReferenceConfig
from controller.vsc import VscGains
from hil.params import HilParams
from plant.config import ParameterError, build, read_toml, require_non_negative, require_positive
from plant.params import PlantConfig

Vec3 = tuple[float, float, float]
ControllerKind = Literal["vsc", "pid", "pd"]


@dataclass(frozen=True)
class DisturbanceConfig:
    """External torque about O (fixed frame) switched on at ``torque_step_time_s``."""

    torque_step_time_s: float = 6.0
    torque_step_nm: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        require_non_negative("torque_step_time_s", self.torque_step_time_s)


@dataclass(frozen=True)
class FaultConfig:
    """A drive that faults (or falls silent) at ``time_s``.

    ``leg`` 0 means no fault. The faulted drive stops following commands;
    ``valve`` is its fail-safe: "float" opens its bypass (the cylinder goes
    passive), "block" centres its spool (the cylinder locks).
    """

    leg: int = 0
    time_s: float = 5.0
    valve: Literal["float", "block"] = "float"

    def __post_init__(self) -> None:
        if self.leg not in (0, 1, 2, 3, 4):
            raise ParameterError("leg", f"must be 1-4 (or 0 for none), got {self.leg}")
        require_non_negative("time_s", self.time_s)


@dataclass(frozen=True)
class LogConfig:
    chunk_size_bytes: int = 32768
    """MCAP chunk size: a killed run loses at most the chunk being written."""
    flush_every_cycles: int = 100
    """Write buffered log rows to the file every this many control cycles."""

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise ParameterError("chunk_size_bytes", "must be at least 1024")
        if self.flush_every_cycles < 1:
            raise ParameterError("flush_every_cycles", "must be at least 1")


@dataclass(frozen=True)
class Scenario:
    duration_s: float = 10.0
    seed: int = 0
    controller: ControllerKind = "vsc"
    period_s: float = 1e-3
    computation_delay: bool = False
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    nominal: PlantConfig = field(default_factory=PlantConfig)
    vsc: VscGains = field(default_factory=VscGains)
    pid: PidGains = field(default_factory=PidGains)
    pd: PdGains = field(default_factory=PdGains)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    fault: FaultConfig = field(default_factory=FaultConfig)
    log: LogConfig = field(default_factory=LogConfig)
    hil: HilParams = field(default_factory=HilParams)

    def __post_init__(self) -> None:
        require_positive("duration_s", self.duration_s)
        if self.duration_s > 3600:
            raise ParameterError("duration_s", "at most 3600 s per run")
        require_positive("period_s", self.period_s)
        if self.seed < 0:
            raise ParameterError("seed", "must be non-negative")
        step = self.plant.simulation.step_s
        ratio = self.period_s / step
        if ratio < 1 - 1e-9 or not math.isclose(ratio, round(ratio), rel_tol=0, abs_tol=1e-6):
            raise ParameterError(
                "period_s",
                f"{self.period_s} s must be a whole multiple of the plant step {step} s",
            )

    @property
    def n_cycles(self) -> int:
        return int(round(self.duration_s / self.period_s))

    @property
    def steps_per_cycle(self) -> int:
        return int(round(self.period_s / self.plant.simulation.step_s))


DEFAULT_SCENARIO = "default_scenario.toml"


def default_scenario_path() -> Path:
    """The embedded default scenario file (also a commented example)."""
    return Path(str(resources.files("hvsc") / "data" / DEFAULT_SCENARIO))


def load_scenario(path: str | Path | None) -> tuple[Scenario, Path]:
    """Load a scenario file (None: the embedded default); returns it and its folder
    (CSV trajectory paths are relative to it)."""
    p = default_scenario_path() if path is None else Path(path)
    return build(Scenario, read_toml(p), str(p)), p.resolve().parent
