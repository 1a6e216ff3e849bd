"""The 4-SPS/S platform with its four valve-controlled cylinders as an FMI 2.0
co-simulation slave (built into an FMU by ``hvsc fmu export`` with pythonfmu).

This file is the FMU's model script: pythonfmu copies it into the FMU and
its binary runs it in the importing tool's Python, which must have hvsc
installed (``pip install hvsc``: it imports hvsc's plant, the same compiled
kernels ``hvsc run`` uses). The plant configuration the FMU was exported
with is ``resources/plant_config.json``; the parameters below override
parts of it before initialisation.

Inputs: valve commands u_1..u_4 (fraction of full spool, -1..1) and the
external torque tau_x, tau_y, tau_z (N m, fixed frame), held over a step.
Outputs: angles psi, theta, phi (rad), angular velocity omega_x..z (rad/s,
fixed frame), piston positions x_1..x_4 (m from mid-stroke) and chamber
pressures p_A_1..4, p_B_1..4 (Pa): the drive sensors' quantities, noise-free.
A communication step must be a whole number of the internal RK4 step
(parameter step_s); another step size is refused (fmi2Error).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

AXES = ("psi", "theta", "phi")

#: (FMU name, config path, component, unit, description) of each parameter.
PARAMETERS = (
    ("payload_mass_kg", ("payload", "mass_kg"), None, "kg", "payload mass"),
    ("payload_com_x_m", ("payload", "com_m"), 0, "m", "centre of mass x (moving frame)"),
    ("payload_com_y_m", ("payload", "com_m"), 1, "m", "centre of mass y (moving frame)"),
    ("payload_com_z_m", ("payload", "com_m"), 2, "m", "centre of mass z (moving frame)"),
    ("bulk_modulus_pa", ("cylinder", "bulk_modulus_pa"), None, "Pa", "oil bulk modulus"),
    ("supply_pressure_pa", ("cylinder", "supply_pressure_pa"), None, "Pa", "supply pressure"),
    ("rated_flow_l_per_min", ("cylinder", "rated_flow_l_per_min"), None, "l/min",
     "valve rated flow at the rated drop"),
    ("spool_frequency_hz", ("cylinder", "spool_frequency_hz"), None, "Hz", "spool bandwidth"),
    ("viscous_n_s_per_m", ("cylinder", "viscous_n_s_per_m"), None, "N.s/m", "viscous friction"),
    ("coulomb_n", ("cylinder", "coulomb_n"), None, "N", "Coulomb friction"),
    ("step_s", ("simulation", "step_s"), None, "s", "internal RK4 step"),
)  # fmt: skip
INPUTS = tuple(f"u_{i}" for i in range(1, 5)) + ("tau_x", "tau_y", "tau_z")
OUTPUTS = (
    AXES
    + tuple(f"omega_{a}" for a in "xyz")
    + tuple(f"x_{i}" for i in range(1, 5))
    + tuple(f"p_A_{i}" for i in range(1, 5))
    + tuple(f"p_B_{i}" for i in range(1, 5))
)
INITIAL = tuple(f"{a}_0" for a in AXES)
CONFIG_ENV = "HVSC_FMU_PLANT_CONFIG"
MAX_INTERNAL_STEPS = 1_000_000
"""RK4 steps one doStep may take (1000 s at 1 ms; seconds of computing): a longer
communication step is refused, not computed for hours."""
UNITS = {**{a: "rad" for a in AXES}, **{f"omega_{a}": "rad/s" for a in "xyz"},
         **{f"x_{i}": "m" for i in range(1, 5)}, **{f"p_{c}_{i}": "Pa" for c in "AB"
                                                    for i in range(1, 5)},
         "tau_x": "N.m", "tau_y": "N.m", "tau_z": "N.m", **{f"{a}_0": "rad" for a in AXES},
         **{p[0]: p[3] for p in PARAMETERS}}  # fmt: skip


def _default_config() -> dict:
    from plant.params import PlantConfig

    return dataclasses.asdict(PlantConfig())


class PlatformPlant(Fmi2Slave):
    author = "hvsc"
    description = "4-SPS/S hydraulic platform: rigid body, four valve-controlled cylinders"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._config = self._read_config()
        self.values = {name: 0.0 for name in INPUTS + OUTPUTS + INITIAL}
        for name, keys, index, _unit, _why in PARAMETERS:
            v = self._config[keys[0]][keys[1]]
            self.values[name] = float(v[index] if index is not None else v)
        self._plant: Any = None
        self._x: Any = None
        for name, _keys, _index, _unit, why in PARAMETERS:
            self._register(name, Fmi2Causality.parameter, Fmi2Variability.fixed, why)
        for name in INITIAL:
            self._register(name, Fmi2Causality.parameter, Fmi2Variability.fixed,
                           f"initial {name[:-2]} (rad), at rest holding the payload")  # fmt: skip
        for name in INPUTS:
            self._register(name, Fmi2Causality.input, Fmi2Variability.continuous, "")
        for name in OUTPUTS:
            self._register(name, Fmi2Causality.output, Fmi2Variability.continuous, "")

    def _read_config(self) -> dict:
        # In the FMU: resources/plant_config.json. While pythonfmu builds the
        # model description (no resources yet): the file the exporter names.
        import os

        where = Path(self.resources) if self.resources else None
        path = where / "plant_config.json" if where else os.environ.get(CONFIG_ENV)
        if path and Path(path).is_file():
            return json.loads(Path(path).read_text())
        return _default_config()

    def _register(self, name, causality, variability, description):
        def get(n=name):
            return self.values[n]

        def put(v, n=name):
            self.values[n] = float(v)

        start = None if causality == Fmi2Causality.output else self.values[name]
        self.register_variable(
            Real(name, start=start, causality=causality, variability=variability,
                 description=description or None, getter=get, setter=put),
            nested=False,
        )  # fmt: skip

    def exit_initialization_mode(self):
        import numpy as np

        from plant.config import build
        from plant.model import Plant
        from plant.params import PlantConfig

        data = json.loads(json.dumps(self._config))
        for name, keys, index, _unit, _why in PARAMETERS:
            if index is None:
                data[keys[0]][keys[1]] = self.values[name]
            else:
                data[keys[0]][keys[1]][index] = self.values[name]
        config = build(PlantConfig, data, "FMU parameters")
        self._plant = Plant(config)
        self._pvap = self._plant.config.cylinder.vapour_pressure_pa  # a void reads p_vap
        q0 = np.array([self.values[n] for n in INITIAL])
        self._x = self._plant.equilibrium(q0)
        self._u = np.zeros(11)
        self._legs = np.empty(8)
        self._publish()

    def do_step(self, current_time, step_size):
        from plant.model import SimulationError

        plant = self._plant
        if not math.isfinite(step_size) or step_size <= 0.0:
            self.log(f"communication step {step_size} s: must be a positive number")
            return False
        if step_size > MAX_INTERNAL_STEPS * plant.step_s:
            self.log(f"communication step {step_size:g} s is more than {MAX_INTERNAL_STEPS} "
                     f"internal steps of {plant.step_s:g} s")  # fmt: skip
            return False
        n = round(step_size / plant.step_s)
        if n < 1 or abs(n * plant.step_s - step_size) > 1e-9 * max(step_size, 1e-12):
            self.log(f"step {step_size} s is not a multiple of the internal step {plant.step_s} s")
            return False
        for i, name in enumerate(INPUTS):
            self._u[i] = self.values[name]
        try:
            plant.advance_in_place(self._x, self._u, n, current_time)
        except SimulationError as exc:
            self.log(str(exc))
            return False
        self._publish()
        return True

    def _publish(self):
        x, legs = self._x, self._legs
        self._plant.leg_motion_into(x, legs)
        for k, a in enumerate(AXES):
            self.values[a] = float(x[k])
        for k, a in enumerate("xyz"):
            self.values[f"omega_{a}"] = float(x[3 + k])
        for i in range(4):
            self.values[f"x_{i + 1}"] = float(legs[i])
            self.values[f"p_A_{i + 1}"] = float(max(x[14 + i], self._pvap))
            self.values[f"p_B_{i + 1}"] = float(max(x[18 + i], self._pvap))
