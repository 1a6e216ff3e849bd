"""The simulated machine behind the drives: the plant, its sensors, and the
valve inputs the drives set. One per bus segment; the drive emulators of
hil.drive read its sensors and set its valves.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant.model import N_INPUTS, C, Plant
from plant.sensors import MEAS, N_MEASUREMENTS
from plant.state import U
from plant.types import F64


class Machine:
    """Plant state, per-cycle sensor sampling and valve inputs.

    ``sample(k)`` samples every drive's sensors at the current state (the
    noise of cycle k is drawn up front from the seeded generator, exactly
    as the direct link does); ``advance(n_steps)`` integrates with the
    valve inputs the drives last applied and the external torque held.
    """

    def __init__(self, plant: Plant, x0: F64, seed: int, n_cycles: int) -> None:
        self.plant = plant
        self.x = np.array(x0, dtype=np.float64)
        self.noise = plant.sensor_noise(seed, n_cycles + 1)
        self.inputs = np.zeros(N_INPUTS)
        self.meas = np.zeros(N_MEASUREMENTS)
        self._readings = [(0.0, 0.0, 0.0, 0.0)] * 4
        self.t = 0.0

    @classmethod
    def for_scenario(
        cls, scenario: Any, base_dir: str | None = None, kind: str | None = None, spare: int = 0
    ) -> Machine:
        """The scenario's machine at rest at its start pose (``initial_pose_deg``
        or the first reference pose), holding the forces its controller
        (``kind``) allocates there (as a direct run starts); noise for
        n_cycles + ``spare`` samples."""
        from engine.closed_loop import (
            initial_state,
            make_controller,
            reference_samples,
            start_pose,
        )

        plant = Plant(scenario.plant)
        _, ref = reference_samples(scenario, base_dir)
        x0 = initial_state(plant, make_controller(scenario, kind), start_pose(scenario, ref))
        return cls(plant, x0, scenario.seed, scenario.n_cycles + spare)

    def sample(self, k: int) -> None:
        self.plant.measure_into(self.x, self.noise[min(k, len(self.noise) - 1)], self.meas)
        # Each drive reads its leg once per SYNC: as Python floats, taken once.
        m = self.meas.tolist()
        self._readings = [
            (m[MEAS.x + leg], m[MEAS.pa + leg], m[MEAS.pb + leg], m[MEAS.spool + leg])
            for leg in range(4)
        ]

    def reading(self, leg: int) -> tuple[float, float, float, float]:
        """(piston position m, p_A Pa, p_B Pa, spool) of leg 0..3 at the last sample."""
        return self._readings[leg]

    def set_valve(self, leg: int, command: float, bypass: float, hold: float = 0.0) -> None:
        """Leg 0..3's valve command, bypass opening and load-holding valves (1: closed)."""
        self.inputs[U.valve + leg] = command
        self.inputs[U.bypass + leg] = bypass
        self.inputs[U.hold + leg] = hold

    def set_torque(self, tau: F64) -> None:
        self.inputs[U.tau : U.tau + 3] = tau

    def set_supply(self, pressure_pa: float) -> None:
        """The supply pressure (Pa) the valves see until the next call (a [supply] change)."""
        self.plant.constants[C.ps] = pressure_pa

    def advance(self, n_steps: int) -> None:
        self.plant.advance_in_place(self.x, self.inputs, n_steps, self.t)
        self.t += n_steps * self.plant.step_s
