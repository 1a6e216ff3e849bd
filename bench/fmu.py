"""Benchmark: FMI 2.0 co-simulation both ways, side by side with the native paths.

1. The plant FMU (hvsc fmu export) stepped by fmpy under the held valve
   commands of bench/plant.py (1 ms each, 2 s) against the native plant:
   cost per 1 ms communication step and the largest output differences.
2. Controller FMUs in the closed loop (2 s of the default scenario): the
   median controller cycle of the native PD and PID against the PD exported
   with pythonfmu and the PID written in C (tests/controller/fmu_c), and the
   largest difference of their runs from the native ones.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
_REPO = os.path.dirname(_HERE)
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import io  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from engine.closed_loop import make_controller, run_closed_loop  # noqa: E402
from engine.scenario import load_scenario  # noqa: E402
from hvsc.fmu.export import export_plant_fmu  # noqa: E402
from hvsc.fmu.platform_plant import INPUTS, OUTPUTS  # noqa: E402
from plant.model import Plant  # noqa: E402
from plant.params import PlantConfig  # noqa: E402
from plant.state import INPUTS as PLANT_INPUTS  # noqa: E402
from plant.state import LEGS, STATE  # noqa: E402


def _load(path: str, name: str):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def plant_fmu(tmp: Path) -> None:
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    bench_plant = _load(os.path.join(_HERE, "plant.py"), "bench_plant")
    fmu_path = tmp / "plant.fmu"
    export_plant_fmu(PlantConfig(), fmu_path)
    plant = Plant()
    x0 = plant.equilibrium()
    u = bench_plant.command_pattern(2.0)
    u[:, PLANT_INPUTS.slice("valve")] += plant.holding_command(x0)[PLANT_INPUTS.slice("valve")]
    plant.simulate(x0, u[:5], 1e-3)
    t0 = time.perf_counter()
    _, xs = plant.simulate(x0, u, 1e-3)
    native = (time.perf_counter() - t0) / len(u)

    md = read_model_description(str(fmu_path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(
        guid=md.guid, unzipDirectory=extract(str(fmu_path), str(tmp / "x")),
        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant",
    )  # fmt: skip
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    in_vrs = [vr[n] for n in INPUTS]
    out_vrs = [vr[n] for n in OUTPUTS]
    outs = np.empty((len(u), len(OUTPUTS)))
    t0 = time.perf_counter()
    for k in range(len(u)):
        fmu.setReal(in_vrs, list(u[k, PLANT_INPUTS.slice("valve", "tau")]))
        fmu.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
        outs[k] = fmu.getReal(out_vrs)
    via_fmu = (time.perf_counter() - t0) / len(u)
    fmu.terminate()
    fmu.freeInstance()
    ref = xs[1:]
    legs = np.empty((len(ref), LEGS.size))
    for k in range(len(ref)):
        plant.leg_motion_into(ref[k], legs[k])
    d_angle = np.degrees(np.abs(outs[:, 0:3] - ref[:, STATE.slice("q")]).max())
    d_rate = np.abs(outs[:, 3:6] - ref[:, STATE.slice("w")]).max()
    d_pos = np.abs(outs[:, 6:10] - legs[:, LEGS.slice("position")]).max()
    d_p = np.abs(outs[:, 10:18] - ref[:, STATE.slice("pa", "pb")]).max() / 1e6
    print(f"plant_fmu_max_diff_angle: {d_angle:.3g} deg")
    print(f"plant_fmu_max_diff_rate: {d_rate:.3g} rad/s")
    print(f"plant_fmu_max_diff_position: {d_pos:.3g} m")
    print(f"plant_fmu_max_diff_pressure: {d_p:.3g} MPa")
    print(f"plant_native_step_cost: {native * 1e6:.1f} us")
    print(f"plant_fmu_step_cost: {via_fmu * 1e6:.1f} us")
    print(f"plant_fmu_real_time_factor: {1e-3 / via_fmu:.1f} x")
    print(f"plant_fmu_to_native_step_cost: {via_fmu / native:.2f} x")


def controller_fmus(tmp: Path) -> None:
    builders = _load(os.path.join(_REPO, "tests", "controller", "fmu_builders.py"), "builders")
    with contextlib.redirect_stdout(io.StringIO()):
        paths = {"pd": builders.build_pd_fmu(tmp), "pid": builders.build_c_pid_fmu(tmp)}
    sc, _ = load_scenario(None)
    sc = dataclasses.replace(sc, duration_s=2.0)
    for kind, label in (("pd", "pythonfmu_pd"), ("pid", "c_pid")):
        s = dataclasses.replace(sc, controller=kind)
        fmu_run = run_closed_loop(s, make_controller(s, f"fmu:{paths[kind]}"), show_progress=False)
        native = run_closed_loop(s, show_progress=False, x0=fmu_run.rows.x[0], compiled=False)
        diff = np.degrees(
            np.abs(fmu_run.rows.x[:, STATE.slice("q")] - native.rows.x[:, STATE.slice("q")]).max()
        )
        print(f"native_{kind}_cycle_median: {np.median(native.cycle_time_us):.1f} us")
        print(f"{label}_fmu_cycle_median: {np.median(fmu_run.cycle_time_us):.1f} us")
        print(f"{label}_fmu_max_diff_angle_vs_native: {diff:.3g} deg")


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        controller_fmus(Path(tmp))
        plant_fmu(Path(tmp))


if __name__ == "__main__":
    main()
