"""hvsc's task-space PD baseline as an FMI 2.0 co-simulation FMU (pythonfmu).

An example of a controller FMU for ``hvsc run --controller fmu:PATH``, and
the suite's check that a controller behind FMI gives the native result.
Build it with

    pythonfmu build -f examples/fmu/pd_controller.py --dest out/fmu

(the FMU runs this script in the importing tool's Python, which needs hvsc
installed). Its variables are the names controller/fmu.py documents:
inputs x_1..4, p_A_1..4, p_B_1..4, health_1..4 and the reference
(psi_d, psi_dot_d, psi_ddot_d, ...), outputs u_1..u_4; parameter period_s.
The gains and the nominal model are hvsc's defaults.
"""

from __future__ import annotations

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

AXES = ("psi", "theta", "phi")
MEAS = (
    [f"x_{i}" for i in range(1, 5)]
    + [f"p_A_{i}" for i in range(1, 5)]
    + [f"p_B_{i}" for i in range(1, 5)]
)
HEALTH = [f"health_{i}" for i in range(1, 5)]
REF = [f"{a}_d" for a in AXES] + [f"{a}_dot_d" for a in AXES] + [f"{a}_ddot_d" for a in AXES]
OUTPUTS = [f"u_{i}" for i in range(1, 5)]


class PdController(Fmi2Slave):
    author = "hvsc"
    description = "hvsc task-space PD with gravity compensation and force loops"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.values = {n: 0.0 for n in MEAS + HEALTH + REF + OUTPUTS}
        self.values.update({n: 1.0 for n in HEALTH})
        self.values["period_s"] = 1e-3
        self._ctl = None
        for n in MEAS + HEALTH + REF:
            self._register(n, Fmi2Causality.input, Fmi2Variability.continuous, self.values[n])
        for n in OUTPUTS:
            self._register(n, Fmi2Causality.output, Fmi2Variability.continuous, None)
        self._register("period_s", Fmi2Causality.parameter, Fmi2Variability.fixed, 1e-3)

    def _register(self, name, causality, variability, start):
        def get(n=name):
            return self.values[n]

        def put(v, n=name):
            self.values[n] = float(v)

        self.register_variable(
            Real(name, start=start, causality=causality, variability=variability,
                 getter=get, setter=put),
            nested=False,
        )  # fmt: skip

    def exit_initialization_mode(self):
        import numpy as np

        from controller.base import N_DIAG
        from controller.baselines import PdGains, TaskPdController
        from controller.nominal import NominalModel
        from plant.params import PlantConfig

        gains = PdGains()
        model = NominalModel.from_config(PlantConfig(), gains.force_loop.force_margin)
        self._ctl = TaskPdController(model, gains, self.values["period_s"])
        self._state = None
        self._u = np.zeros(4)
        self._diag = np.zeros(N_DIAG)

    def do_step(self, current_time, step_size):
        import numpy as np

        v = self.values
        meas = np.array([v[n] for n in MEAS])
        health = np.array([v[n] for n in HEALTH])
        ref = np.array([v[n] for n in REF])
        if self._state is None:  # like the native loop: the estimate starts at q_d(0)
            self._state = self._ctl.initial_state(ref[0:3])
        self._ctl.step(self._state, meas, ref, health, self._u, self._diag)
        for i, n in enumerate(OUTPUTS):
            v[n] = float(self._u[i])
        return True
