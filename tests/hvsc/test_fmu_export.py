"""hvsc fmu export: the plant FMU validates, and fmpy stepping it is the native plant."""

from __future__ import annotations

import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from hvsc.cli import main
from hvsc.fmu.platform_plant import INPUTS, OUTPUTS
from plant.model import Plant
from plant.params import PlantConfig
from plant.state import INPUTS as PLANT_INPUTS
from plant.state import STATE

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    path = tmp_path_factory.mktemp("plant") / "plant.fmu"
    assert main(["fmu", "export", "--out", str(path)]) == 0
    return path


def commands(n, seed=2):
    """Held valve commands around the holding opening, like a controller's."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    from plant.model import N_INPUTS

    u = np.zeros((n, N_INPUTS))
    for i in range(4):
        u[:, i] = 0.03 * np.sin(2 * np.pi * (0.9 + 0.5 * i) * t + i) + 0.003 * rng.standard_normal(
            n
        )
    u[:, PLANT_INPUTS.slice("tau")] = [200.0, -100.0, 50.0]
    return u


def step_fmu(path, u, start_values=None):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")  # fmt: skip
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    for name, value in (start_values or {}).items():
        fmu.setReal([vr[name]], [value])
    fmu.exitInitializationMode()
    outs = []
    try:
        for k in range(len(u)):
            fmu.setReal([vr[n] for n in INPUTS], list(u[k, PLANT_INPUTS.slice("valve", "tau")]))
            fmu.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
            outs.append(fmu.getReal([vr[n] for n in OUTPUTS]))
    finally:
        fmu.terminate()
        fmu.freeInstance()
    return np.array(outs)


def test_the_fmu_passes_fmpy_validation_and_declares_units(fmu):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    with zipfile.ZipFile(fmu) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    units = {
        v.get("name"): v.find("Real").get("unit")
        for v in root.iter("ScalarVariable")
        if v.find("Real") is not None
    }
    assert units["psi"] == "rad" and units["p_A_1"] == "Pa" and units["payload_mass_kg"] == "kg"
    declared = {u.get("name") for u in root.iter("Unit")}
    assert set(filter(None, units.values())) <= declared


@pytest.mark.parametrize("mass", [None, 2100.0])
def test_stepping_the_fmu_is_the_native_plant(fmu, mass):
    u = commands(800)
    cfg = PlantConfig()
    if mass is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, payload=dataclasses.replace(cfg.payload, mass_kg=mass))
    plant = Plant(cfg)
    x0 = plant.equilibrium()
    _, xs = plant.simulate(x0, u, 1e-3)
    outs = step_fmu(fmu, u, {"payload_mass_kg": mass} if mass else None)
    legs = np.array([plant.outputs(x).piston_position for x in xs[1:]])
    np.testing.assert_allclose(outs[:, 0:3], xs[1:, STATE.slice("q")], rtol=0, atol=1e-14)
    np.testing.assert_allclose(outs[:, 6:10], legs, rtol=0, atol=1e-14)
    np.testing.assert_allclose(outs[:, 10:18], xs[1:, STATE.slice("pa", "pb")], rtol=1e-14)
    assert np.degrees(np.ptp(xs[:, 0])) > 0.01  # the commands did move it


def test_a_step_that_is_not_a_multiple_of_the_internal_step_is_refused(fmu):
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu)),
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")  # fmt: skip
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    with pytest.raises(FMICallException, match="status 3"):  # fmi2Error
        f.doStep(currentCommunicationPoint=0.0, communicationStepSize=1.5e-4)
    f.freeInstance()


def test_export_options_are_checked(tmp_path, capsys):
    assert main(["fmu", "export", "--out", str(tmp_path / "x.zip")]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant.payload]\nmass_kg = -1.0\n")
    assert main(["fmu", "export", "--config", str(bad), "--out", str(tmp_path / "x.fmu")]) == 2
    err = capsys.readouterr().err
    assert "ends in .fmu" in err and "mass_kg" in err


def _natively_valid(settings: dict[str, float]) -> bool:
    """Whether hvsc's own loader and plant accept these FMU parameters (the oracle)."""
    import dataclasses
    import json
    import math

    from hvsc.fmu.platform_plant import INITIAL, PARAMETERS
    from plant.config import ConfigError, build

    data = json.loads(json.dumps(dataclasses.asdict(PlantConfig())))  # vectors as lists
    q0 = np.zeros(3)
    for name, v in settings.items():
        if name in INITIAL:
            q0[INITIAL.index(name)] = v
            continue
        _, keys, index, _, _ = next(p for p in PARAMETERS if p[0] == name)
        if index is None:
            data[keys[0]][keys[1]] = v
        else:
            data[keys[0]][keys[1]][index] = v
    try:
        cfg = build(PlantConfig, data, "oracle")
    except ConfigError:
        return False
    for k, axis in enumerate(("psi", "theta", "phi")):
        lo, hi = cfg.workspace.bounds_deg(axis)
        if not (math.isfinite(q0[k]) and lo <= math.degrees(q0[k]) <= hi):
            return False
    step_s = cfg.simulation.step_s  # the test steps 1 ms: a whole number of RK4 steps?
    n = round(1e-3 / step_s)
    if n < 1 or abs(n * step_s - 1e-3) > 1e-12:
        return False
    return bool(np.all(np.isfinite(Plant(cfg).equilibrium(q0))))


def test_the_fmu_survives_hostile_parameters_in_one_process(fmu, tmp_path):
    """56 parameter cases (NaN, -1, 0, 1e308 for each of 14), 100 hypothesis draws
    and hostile steps (1e9 s, NaN) and inputs in one importing process, which exits
    normally with status 0. A value hvsc's own loader and
    plant reject (the oracle) is fmi2Error, never fmi2Discard or fmi2Fatal, at the
    call that brings it (fmi2ExitInitializationMode for a parameter, fmi2SetReal for
    an input, fmi2DoStep for a step), with one log line naming it; every later call
    but fmi2Reset is fmi2Error too (the FMI 2.0 error state), and after fmi2Reset the
    same instance initialises and steps. A valid value steps without a word."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    child = Path(__file__).with_name("fmu_hostile_child.py")
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, str(child), str(fmu)], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=None)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    cases = json.loads(proc.stdout)
    assert len(cases) == 56 + 100 + 5
    first_error = {"parameter": 3, "input": 4, "step": 5}  # index in the child's 7 calls
    good = ["ok"] * 4 + ["none"] + ["ok"] * 2  # "none": no inputs to set
    for c in cases:
        valid = _natively_valid(c["settings"]) and c["step"] == 1e-3 and not c["inputs"]
        if valid:
            assert c["statuses"] == good and not c["logs"], c
            continue
        kind = "input" if c["inputs"] else "step" if c["step"] != 1e-3 else "parameter"
        k = first_error[kind]
        expected = ["ok"] * k + ["error"] * (7 - k)
        if not c["inputs"]:
            expected[4] = "none"
        assert c["statuses"] == expected, c
        errors = [m for s, m in c["logs"] if s == "error"]
        assert errors and all("\n" not in m for m in errors), c
        named = list(c["settings"]) + list(c["inputs"]) + ["communication step"]
        assert any(n in errors[0] for n in named), c
        assert all("error state" in m for m in errors[1:]), c
        assert c["after_reset"] == ["ok"] * 5, c
    big = next(c for c in cases if c["step"] == 1e9)
    assert "more than 1000000 internal steps" in big["logs"][0][1]
    assert cases[-1]["statuses"] == good  # and the process still steps a good one


IMPORTERS = 8


def test_importing_processes_exit_normally(fmu, tmp_path):
    """IMPORTERS fresh fmpy processes, each holding four instances at once, stepping
    and freeing them, all exit normally with status 0 (no os._exit). Two causes made
    them abort at exit ("corrupted double-linked list"): pythonfmu's findClass
    released one reference to the model module's namespace too many per instance
    (1 to 2 of 8 aborted), and, with that fixed, its library destructor reset its
    static Python state after the exit handlers had freed it (7 of 24 single
    processes aborted, so 8 of 8 passing had a chance of about (17/24)**8 = 6 %;
    0 of 96 with the wrapper's exit handler). Each child also shows the count
    balanced: the references the garbage collector finds to the namespace, less its
    reference count, stay constant per instance (they grew by one per instance
    before)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    child = Path(__file__).with_name("fmu_exit_child.py")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    procs = [subprocess.Popen([sys.executable, str(child), str(fmu)], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(IMPORTERS)]  # fmt: skip
    results = []
    for p in procs:
        out, err = p.communicate()
        results.append((p.returncode, out, err))
    assert [status for status, _, _ in results] == [0] * IMPORTERS, [e[-500:] for *_, e in results]
    for _, out, _ in results:
        report = json.loads(out)
        assert report["steps"] == 4 * 20
        assert len(set(report["unaccounted"])) == 1, report  # no reference lost per instance


def test_the_fmu_carries_its_code_and_names_what_it_needs(fmu, tmp_path):
    """Unpacked where no hvsc is importable, it runs from its own resources; the
    model description declares base units, input limits and descriptions, and
    initial unknowns with their dependencies (fmpy validation passes)."""
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
        root = ET.fromstring(z.read("modelDescription.xml"))
    assert "resources/plant/model.py" in names and "resources/plant_config.json" in names
    for unit in root.iter("Unit"):
        assert unit.find("BaseUnit") is not None, unit.get("name")
    inputs = [v for v in root.iter("ScalarVariable") if v.get("causality") == "input"]
    assert len(inputs) == 7
    for v in inputs:
        real = v.find("Real")
        assert v.get("description") and real.get("min") and real.get("max"), v.get("name")
    variables = list(root.iter("ScalarVariable"))
    index = {v.get("name"): i + 1 for i, v in enumerate(variables)}
    initial = root.find("ModelStructure/InitialUnknowns")
    deps = {
        variables[int(u.get("index")) - 1].get("name"): u.get("dependencies").split()
        for u in initial.iter("Unknown")
    }
    assert deps["psi"] == [str(index["psi_0"])] and deps["omega_x"] == []
    assert str(index["payload_mass_kg"]) in deps["p_A_1"]


def test_without_a_c_compiler_the_export_refuses_unless_told_and_the_fmu_still_runs(
    fmu, tmp_path, capsys, monkeypatch
):
    """No compiler: the export fails in one line naming the missing compiler
    and the flag, exit 1, no file (an FMU answering fmi2Fatal is not written
    unasked). With --without-wrapper: pythonfmu's library alone (as on other
    platforms), said in one warning line; it steps exactly like the FMU with
    the fmi2Error wrapper."""
    import zipfile

    from hvsc.fmu.export import INNER_NAME

    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    bare = tmp_path / "bare.fmu"
    assert main(["fmu", "export", "--out", str(bare)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no-such-cc not found" in err
    assert "--without-wrapper" in err and "fmi2Fatal" in err
    assert not bare.exists() and list(tmp_path.iterdir()) == []
    assert main(["fmu", "export", "--out", str(bare), "--without-wrapper"]) == 0
    err = capsys.readouterr().err
    assert "no C compiler" in err and "fmi2Error wrapper" in err and len(err.splitlines()) == 1
    with zipfile.ZipFile(bare) as z:
        assert f"binaries/linux64/{INNER_NAME}" not in z.namelist()
    with zipfile.ZipFile(fmu) as z:
        assert f"binaries/linux64/{INNER_NAME}" in z.namelist()
    u = commands(50)
    np.testing.assert_array_equal(step_fmu(bare, u), step_fmu(fmu, u))
