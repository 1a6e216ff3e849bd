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
    u = np.zeros((n, 11))
    for i in range(4):
        u[:, i] = 0.03 * np.sin(2 * np.pi * (0.9 + 0.5 * i) * t + i) + 0.003 * rng.standard_normal(
            n
        )
    u[:, 4:7] = [200.0, -100.0, 50.0]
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
            fmu.setReal([vr[n] for n in INPUTS], list(u[k, :7]))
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
    units = {v.get("name"): v.find("Real").get("unit") for v in root.iter("ScalarVariable")}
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
    np.testing.assert_allclose(outs[:, 0:3], xs[1:, 0:3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(outs[:, 6:10], legs, rtol=0, atol=1e-14)
    np.testing.assert_allclose(outs[:, 10:18], xs[1:, 14:22], rtol=1e-14)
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
    with pytest.raises(FMICallException):
        f.doStep(currentCommunicationPoint=0.0, communicationStepSize=1.5e-4)
    f.freeInstance()


def test_export_options_are_checked(tmp_path, capsys):
    assert main(["fmu", "export", "--out", str(tmp_path / "x.zip")]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant.payload]\nmass_kg = -1.0\n")
    assert main(["fmu", "export", "--config", str(bad), "--out", str(tmp_path / "x.fmu")]) == 2
    err = capsys.readouterr().err
    assert "ends in .fmu" in err and "mass_kg" in err
