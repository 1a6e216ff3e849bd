"""The 4-SPS/S platform with its four valve-controlled cylinders as an FMI 2.0
co-simulation slave (built into an FMU by ``hvsc fmu export`` with pythonfmu).

This file is the FMU's model script: pythonfmu copies it into the FMU and
its binary runs it in the importing tool's Python. The FMU carries the code
it runs (hvsc's ``plant`` package, the same kernels ``hvsc run`` uses, and
pythonfmu's runtime, in ``resources/``); the importing Python needs only
numpy and numba, and says so in one fmi2Error log line when they are
missing. The plant configuration the FMU was exported with is
``resources/plant_config.json``; the parameters below override parts of it
before initialisation. A bad parameter (at fmi2ExitInitializationMode), input
(at fmi2SetReal) or step is one log line and fmi2Error (through the C wrapper
the exporter puts in front of pythonfmu's library); the instance is usable
again after fmi2Reset. Never an exception, which pythonfmu would turn into
fmi2Fatal and a double free under the importer.

Inputs: valve commands u_1..u_4 (fraction of full spool, -1..1) and the
external torque tau_x, tau_y, tau_z (N m, fixed frame), held over a step.
Outputs: angles psi, theta, phi (rad), angular velocity omega_x..z (rad/s,
fixed frame), piston positions x_1..x_4 (m from mid-stroke) and chamber
pressures p_A_1..4, p_B_1..4 (Pa): the drive sensors' quantities, noise-free.
A communication step must be a whole number of the internal RK4 step
(parameter step_s), of at most MAX_INTERNAL_STEPS; another is fmi2Error.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real


def _balance_find_class() -> None:
    """Give this module's namespace the reference pythonfmu's findClass takes from it.

    pythonfmu's native library (0.6.4 to 0.7.0 at least) runs this file once more
    on every fmi2Instantiate, with this module's dict as globals and a fresh dict as
    locals, and then calls Py_DECREF on the dict it got from PyModule_GetDict, a
    borrowed reference: one reference too few per instance. At interpreter exit the
    dict is then freed while functions still point at it, and the importer aborts
    ("corrupted double-linked list", found in libgfortran's exit handler or
    elsewhere). The reference is taken in C (Py_IncRef): a Python container holding
    the dict would be emptied by the module teardown and give it back. Should
    pythonfmu stop the extra Py_DECREF, this leaks one dict reference per instance,
    which is harmless."""
    import ctypes

    incref = ctypes.PYFUNCTYPE(None, ctypes.py_object)(("Py_IncRef", ctypes.pythonapi))
    incref(globals())


if globals() is not locals():  # run by pythonfmu's findClass, not imported
    _balance_find_class()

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
STATUS_VARIABLE = "hvsc_fmi2_status"
"""Hidden Integer (registered first: value reference 0): 0, or 3 (fmi2Error) once a call
failed. The FMU's C wrapper (fmi2_error_wrapper.c) reads it after each call and returns
fmi2Error; pythonfmu itself can only answer fmi2Discard or fmi2Fatal."""
FMI2_ERROR = 3
MAX_INTERNAL_STEPS = 1_000_000
"""RK4 steps one doStep may take (1000 s at 1 ms; seconds of computing): a longer
communication step is refused, not computed for hours."""
UNITS = {**{a: "rad" for a in AXES}, **{f"omega_{a}": "rad/s" for a in "xyz"},
         **{f"x_{i}": "m" for i in range(1, 5)}, **{f"p_{c}_{i}": "Pa" for c in "AB"
                                                    for i in range(1, 5)},
         "tau_x": "N.m", "tau_y": "N.m", "tau_z": "N.m", **{f"{a}_0": "rad" for a in AXES},
         **{p[0]: p[3] for p in PARAMETERS}}  # fmt: skip


#: Input ranges: valve commands are a fraction of full spool; torques as DisturbanceConfig.
INPUT_RANGES = {**{f"u_{i}": (-1.0, 1.0) for i in range(1, 5)},
                **{f"tau_{a}": (-1e6, 1e6) for a in "xyz"}}  # fmt: skip
DESCRIPTIONS = {
    **{f"u_{i}": f"valve command of leg {i} (fraction of full spool, held over the step)"
       for i in range(1, 5)},
    **{f"tau_{a}": f"external torque about {a} (fixed frame, N m, held over the step)"
       for a in "xyz"},
    **{a: f"platform angle {a} (rad)" for a in AXES},
    **{f"omega_{a}": f"angular velocity about {a} (fixed frame, rad/s)" for a in "xyz"},
    **{f"x_{i}": f"piston {i} position from mid-stroke (m)" for i in range(1, 5)},
    **{f"p_{c}_{i}": f"{'cap' if c == 'A' else 'rod'}-side chamber pressure of leg {i} (Pa)"
       for c in "AB" for i in range(1, 5)},
}  # fmt: skip
NEEDS = "numpy and numba"
"""What the importing Python must have besides this FMU's own resources (plant code, pythonfmu)."""


def _default_config() -> dict:
    from plant.params import PlantConfig

    return dataclasses.asdict(PlantConfig())


class PlatformPlant(Fmi2Slave):
    """Every callback catches its own errors: pythonfmu turns a Python exception into
    fmi2Fatal and releases the instance's Python objects, which the importer's
    fmi2FreeInstance then releases again (a double free). A failure is logged at
    fmi2Error status and recorded in STATUS_VARIABLE, which the FMU's C wrapper turns
    into fmi2Error; the instance refuses every further step until fmi2Reset."""

    author = "hvsc"
    description = "4-SPS/S hydraulic platform: rigid body, four valve-controlled cylinders"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._error = ""
        self._status = 0
        self.register_variable(
            Integer(STATUS_VARIABLE, start=0, causality=Fmi2Causality.local,
                    variability=Fmi2Variability.discrete, initial=Fmi2Initial.exact,
                    getter=lambda: self._status,
                    description="internal: 3 (fmi2Error) once a call failed, else 0"),
            nested=False,
        )  # fmt: skip
        self._config = self._read_config()
        self.values = {name: 0.0 for name in INPUTS + OUTPUTS + INITIAL}
        for name, keys, index, _unit, _why in PARAMETERS:
            v = self._config.get(keys[0], {}).get(keys[1], 0.0)
            self.values[name] = float(v[index] if index is not None else v)
        self._plant: Any = None
        self._x: Any = None
        for name, _keys, _index, _unit, why in PARAMETERS:
            self._register(name, Fmi2Causality.parameter, Fmi2Variability.fixed, why)
        for name in INITIAL:
            self._register(name, Fmi2Causality.parameter, Fmi2Variability.fixed,
                           f"initial {name[:-2]} (rad), at rest holding the payload")  # fmt: skip
        for name in INPUTS:
            self._register(name, Fmi2Causality.input, Fmi2Variability.continuous,
                           DESCRIPTIONS[name])  # fmt: skip
        for name in OUTPUTS:
            self._register(name, Fmi2Causality.output, Fmi2Variability.continuous,
                           DESCRIPTIONS[name])  # fmt: skip

    def _fail(self, message: str) -> bool:
        """Log ``message`` at fmi2Error status (one line) and refuse to step from now on."""
        from pythonfmu.enums import Fmi2Status

        self._error = self._error or message
        self._status = FMI2_ERROR
        self.log(f"hvsc plant FMU: {message}", Fmi2Status.error)
        return False

    def _read_config(self) -> dict:
        # In the FMU: resources/plant_config.json. While pythonfmu builds the
        # model description (no resources yet): the file the exporter names.
        import os

        where = Path(self.resources) if self.resources else None
        path = where / "plant_config.json" if where else os.environ.get(CONFIG_ENV)
        try:
            if path and Path(path).is_file():
                return json.loads(Path(path).read_text())
            return _default_config()
        except Exception as exc:  # noqa: BLE001 - an exception here is fmi2Fatal
            self._fail(f"cannot read the plant configuration {path}: {exc}")
            return {}

    def _register(self, name, causality, variability, description):
        def get(n=name):
            return self.values[n]

        def put(v, n=name):
            self.values[n] = float(v)
            lo_hi = INPUT_RANGES.get(n)
            if lo_hi and not (math.isfinite(self.values[n]) and lo_hi[0] <= v <= lo_hi[1]):
                self._fail(f"input {n} = {v!r} is outside [{lo_hi[0]:g}, {lo_hi[1]:g}]")

        start = None if causality == Fmi2Causality.output else self.values[name]
        self.register_variable(
            Real(name, start=start, causality=causality, variability=variability,
                 description=description or None, getter=get, setter=put),
            nested=False,
        )  # fmt: skip

    def exit_initialization_mode(self):
        try:
            self._initialise()
        except ImportError as exc:
            self._fail(f"needs {NEEDS} in the importing Python (pip install numpy numba): "
                       f"{exc}")  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - an exception here is fmi2Fatal
            self._fail(f"initialisation failed: {' '.join(str(exc).split())}")

    def _initialise(self):
        if self._error:
            return
        import numpy as np

        from plant.config import ConfigError, build
        from plant.model import N_INPUTS, Plant
        from plant.params import PlantConfig

        data = json.loads(json.dumps(self._config))
        for name, keys, index, _unit, _why in PARAMETERS:
            if index is None:
                data[keys[0]][keys[1]] = self.values[name]
            else:
                data[keys[0]][keys[1]][index] = self.values[name]
        try:
            config = build(PlantConfig, data, "FMU parameters")
        except ConfigError as exc:
            names = {".".join(k) + ("" if i is None else f"[{i}]"): n
                     for n, k, i, _u, _w in PARAMETERS}  # fmt: skip
            if exc.field in names:
                self._fail(f"parameter {names[exc.field]}: {exc.message}")
            else:  # a consistency check between fields: name the ones the importer set
                changed = [
                    n
                    for n, k, i, _u, _w in PARAMETERS
                    if self.values[n]
                    != (self._config[k[0]][k[1]] if i is None else self._config[k[0]][k[1]][i])
                ]
                self._fail(f"parameters {', '.join(changed) or '(as exported)'}: "
                           f"{exc.field}: {exc.message}")  # fmt: skip
            return
        q0 = np.array([self.values[n] for n in INITIAL])
        ws = config.workspace
        for name, axis, q in zip(INITIAL, AXES, q0, strict=True):
            lo, hi = ws.bounds_deg(axis)
            if not (math.isfinite(q) and lo <= math.degrees(q) <= hi):
                self._fail(f"parameter {name} = {q!r} rad is outside the workspace "
                           f"[{lo:g}, {hi:g}] deg")  # fmt: skip
                return
        plant = Plant(config)
        x = plant.equilibrium(q0)
        if not np.all(np.isfinite(x)):
            self._fail("no equilibrium holds the payload at the initial pose")
            return
        self._plant, self._x = plant, x
        self._pvap = plant.config.cylinder.vapour_pressure_pa  # a void reads p_vap
        self._u = np.zeros(N_INPUTS)
        self._legs = np.empty(8)
        self._publish()

    def do_step(self, current_time, step_size):
        try:
            return self._step(current_time, step_size)
        except Exception as exc:  # noqa: BLE001 - an exception here is fmi2Fatal
            return self._fail(f"step at t = {current_time!r} s failed: {exc}")

    def _step(self, current_time, step_size):
        from plant.model import SimulationError

        if self._error or self._plant is None:
            return self._fail(self._error or "not initialised (call exitInitializationMode)")
        plant = self._plant
        if not math.isfinite(step_size) or step_size <= 0.0:
            return self._fail(f"communication step {step_size!r} s: must be a positive number")
        if step_size > MAX_INTERNAL_STEPS * plant.step_s:
            return self._fail(
                f"communication step {step_size:g} s is more than {MAX_INTERNAL_STEPS} "
                f"internal steps of {plant.step_s:g} s"
            )
        n = round(step_size / plant.step_s)
        if n < 1 or abs(n * plant.step_s - step_size) > 1e-9 * max(step_size, 1e-12):
            return self._fail(f"communication step {step_size} s is not a multiple of the "
                              f"internal step {plant.step_s} s (parameter step_s)")  # fmt: skip
        for i, name in enumerate(INPUTS):  # each was checked by its setter
            self._u[i] = self.values[name]
        try:
            plant.advance_in_place(self._x, self._u, n, current_time)
        except SimulationError as exc:
            return self._fail(str(exc))
        self._publish()
        return True

    def _publish(self):
        x, legs = self._x, self._legs
        self._plant.leg_motion_into(x, legs)
        from plant.state import S

        for k, a in enumerate(AXES):
            self.values[a] = float(x[S.q + k])
        for k, a in enumerate("xyz"):
            self.values[f"omega_{a}"] = float(x[S.w + k])
        for i in range(4):
            self.values[f"x_{i + 1}"] = float(legs[i])
            self.values[f"p_A_{i + 1}"] = float(max(x[S.pa + i], self._pvap))
            self.values[f"p_B_{i + 1}"] = float(max(x[S.pb + i], self._pvap))
