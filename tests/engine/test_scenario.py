"""Scenario files: the embedded default, and bad files rejected with the field named."""

from __future__ import annotations

import pytest

from engine.closed_loop import reference_samples
from engine.scenario import default_scenario_path, load_scenario
from plant.config import ConfigError


def test_default_scenario_matches_the_issue():
    sc, _ = load_scenario(None)
    assert sc.duration_s == 10.0 and sc.controller == "vsc"
    assert sc.reference.kind == "sine" and sc.reference.ramp_s == 1.0
    assert sc.reference.amplitude_deg == (2.5, 2.5, 4.0)
    assert sc.reference.frequency_hz == (0.5, 0.4, 0.3)
    assert sc.plant.payload.mass_kg == pytest.approx(1.3 * sc.nominal.payload.mass_kg)
    assert sc.plant.payload.inertia_kg_m2[0] == pytest.approx(
        1.3 * sc.nominal.payload.inertia_kg_m2[0]
    )
    assert sc.disturbance.torque_step_time_s == 6.0
    assert sc.disturbance.torque_step_nm == (500.0, 0.0, 0.0)
    assert default_scenario_path().is_file()


def write(tmp_path, text):
    p = tmp_path / "scenario.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "field", "message"),
    [
        ("duration = 3\n", "duration", "unknown key"),
        ("duration_s = -1\n", "duration_s", "outside [0.001, 3600] s"),
        ("controller = 'lqr'\n", "controller", "must be one of"),
        ("period_s = 1.5e-4\n", "period_s", "whole multiple"),
        ("[fault]\nleg = 5\n", "fault.leg", "1-4"),
        ("[reference]\nkind = 'csv'\n", "reference.path", "needs the trajectory"),
        ("[reference]\nkind = 'multisine'\n", "reference.components", "needs"),
        ("[reference]\namplitude_deg = [1, 1]\n", "reference.amplitude_deg", "3 elements"),
        ("[vsc]\nlambda_per_s = [0, 1, 1]\n", "vsc.lambda_per_s[0]", "outside"),
        ("[vsc.force_loop]\nforce_margin = 1.5\n", "vsc.force_loop.force_margin", "outside"),
        ("[plant.payload]\nmass_kg = 0\n", "plant.payload.mass_kg", "outside [1, 100000] kg"),
        ("[nominal.cylinder]\nbore_m = 0.01\n", "nominal.cylinder.rod_m", "thinner"),
        ("[[reference.steps]]\ntime_s = 1\ntarget = [1, 1, 1]\n", "reference.steps[0].target",
         "unknown key"),
    ],
)  # fmt: skip
def test_bad_scenarios_name_the_field_and_file(tmp_path, text, field, message):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    assert info.value.field == field, info.value
    assert message in info.value.message
    assert str(p) in str(info.value)


def test_reference_outside_the_workspace_is_rejected(tmp_path):
    p = write(tmp_path, "[reference]\namplitude_deg = [4.0, 1.0, 1.0]\n")
    with pytest.raises(ConfigError, match="psi reaches .* outside the workspace") as info:
        load_scenario(p)  # at load time, before anything runs
    assert info.value.field == "reference.amplitude_deg[0]"


def test_csv_reference_relative_to_the_scenario(tmp_path):
    (tmp_path / "traj.csv").write_text("0,0,0,0\n1,1,1,1\n2,0,0,0\n")
    p = write(tmp_path, "duration_s = 2\n[reference]\nkind = 'csv'\npath = 'traj.csv'\n")
    sc, base = load_scenario(p)
    t, ref = reference_samples(sc, str(base))
    assert ref.shape == (2000, 9)
    assert abs(ref[1000, 0] - 0.017453292519943295) < 1e-12
