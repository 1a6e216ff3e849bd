"""Controller FMUs in the loop: hvsc's PD through pythonfmu, a PID written in C,
and FMUs that are wrong in every way an importer meets."""

from __future__ import annotations

import dataclasses
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.fmu import ControllerStepError, FmuController
from engine.closed_loop import make_controller, run_closed_loop
from engine.mcap_log import read_run
from engine.scenario import load_scenario
from hvsc.cli import main
from plant.config import ConfigError

from .fmu_builders import build_c_pid_fmu, build_pd_fmu, rewrite_model_description

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmus")
    return {"pd": build_pd_fmu(d), "pid": build_c_pid_fmu(d), "dir": d}


@pytest.fixture(scope="module")
def scenario():
    sc, _ = load_scenario(None)
    return dataclasses.replace(sc, duration_s=2.0)


@pytest.mark.parametrize("native", ["pd", "pid"])
def test_an_fmu_controller_in_the_loop_is_the_native_controller(fmus, scenario, native):
    """From the same initial plant state, the FMU runs give the native runs'
    rows; the tolerance stated is 1e-12 (observed: bit for bit)."""
    sc = dataclasses.replace(scenario, controller=native)
    if native == "pid":  # the C PID FMU (fmu_c) is the PID without the internal-force loop
        plain = dataclasses.replace(sc.pid, internal_force_gain_per_kn=0.0)
        sc = dataclasses.replace(sc, pid=plain)
    via_fmu = run_closed_loop(sc, make_controller(sc, f"fmu:{fmus[native]}"), show_progress=False)
    ours = run_closed_loop(sc, show_progress=False, x0=via_fmu.rows.x[0])
    np.testing.assert_allclose(via_fmu.rows.x, ours.rows.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(via_fmu.rows.u, ours.rows.u, rtol=0, atol=1e-12)


def test_a_fault_reaches_the_fmu_through_health(fmus, scenario):
    from engine.scenario import FaultConfig

    sc = dataclasses.replace(scenario, controller="pid", fault=FaultConfig(2, 0.5, "block"))
    r = run_closed_loop(sc, make_controller(sc, f"fmu:{fmus['pid']}"), show_progress=False)
    after = r.rows.t >= 0.5 - 1e-9  # the valve is centred from the fault on
    known = r.rows.t >= 0.5 + sc.fault.diagnosis_delay_s - 1e-9  # the health once diagnosed
    assert np.all(r.rows.health[known, 1] == -1) and np.all(r.rows.health[~known, 1] == 1)
    assert np.all(r.rows.u[after, 1] == 0)  # blocked
    assert np.any(r.rows.u[~after, 1] != 0)


def edited(fmus, name, edit):
    return rewrite_model_description(fmus["pid"], fmus["dir"] / name, edit)


BROKEN = {
    "fmi 1.0": (lambda t: t.replace('fmiVersion="2.0"', 'fmiVersion="1.0"'), "fmiVersion"),
    "model exchange only": (
        lambda t: t.replace(' canHandleVariableCommunicationStepSize="true"', "").replace(
            "<CoSimulation", "<ModelExchange").replace("</CoSimulation>", "</ModelExchange>"),
        "model-exchange"),
    "no u_4": (lambda t: t.replace('name="u_4"', 'name="valve_4"'), "u_4"),
    "unknown input": (lambda t: t.replace('name="p_A_1"', 'name="pressure"'), "pressure"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_wrong_fmu_is_one_clear_error_before_the_run(fmus, scenario, case):
    edit, expected = BROKEN[case]
    path = edited(fmus, f"{case.replace(' ', '_')}.fmu", edit)
    with pytest.raises(ConfigError, match=expected):
        FmuController(path, 1e-3)


@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(max_size=2000))
def test_random_bytes_are_not_an_fmu(tmp_path, data):
    p = tmp_path / "junk.fmu"
    p.write_bytes(data)
    with pytest.raises(ConfigError) as exc:
        FmuController(p, 1e-3)
    assert "\n" not in str(exc.value) and str(p) in str(exc.value)


def test_a_zip_without_model_description(tmp_path):
    p = tmp_path / "empty.fmu"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("readme.txt", "no model here")
    with pytest.raises(ConfigError, match="not a valid FMU"):
        FmuController(p, 1e-3)


def test_a_mapping_file_renames_variables_and_sets_parameters(fmus, scenario, tmp_path):
    path = edited(fmus, "renamed.fmu", lambda t: t.replace('name="u_1"', 'name="valve[1]"')
                  .replace('name="x_2"', 'name="pos2"'))  # fmt: skip
    with pytest.raises(ConfigError):
        FmuController(path, 1e-3)
    mapping = tmp_path / "map.toml"
    mapping.write_text('[inputs]\nx_2 = "pos2"\n[outputs]\nu_1 = "valve[1]"\n'
                       "[parameters]\nkp = 60.0\n")  # fmt: skip
    sc = dataclasses.replace(scenario, controller="pid", duration_s=0.5)
    a = run_closed_loop(sc, make_controller(sc, f"fmu:{path},{mapping}"), show_progress=False)
    b = run_closed_loop(sc, make_controller(sc, f"fmu:{fmus['pid']}"), show_progress=False)
    np.testing.assert_array_equal(a.rows.u, b.rows.u)
    for text, expected in (('[input]\nx_1 = "a"\n', "unknown table"),
                           ('[inputs]\nx_9 = "a"\n', "inputs.x_9"),
                           ('[parameters]\nnope = 1.0\n', "nope")):  # fmt: skip
        mapping.write_text(text)
        with pytest.raises(ConfigError, match=expected.replace("[", r"\[")):
            FmuController(fmus["pid"], 1e-3, mapping)


def test_a_failing_step_stops_the_run_with_its_log_and_report(fmus, tmp_path, capsys):
    mapping = tmp_path / "fail.toml"
    mapping.write_text("[parameters]\nfail_after_s = 0.25\n")
    scen = tmp_path / "s.toml"
    scen.write_text('duration_s = 0.5\ncontroller = "pid"\n')
    out = tmp_path / "out"
    code = main(["run", str(scen), "--controller", f"fmu:{fmus['pid']},{mapping}", "--out",
                 str(out), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "step at t = 0.250000 s failed" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["log"]["cycles"] == 251  # cycles 0..250: the failing one is logged too
    # Against the same run that does not fail: every row agrees up to the
    # failing cycle, whose row holds its own state and reading and the
    # commands of the cycle before (its step sent none). It was np.empty's
    # garbage: with a cold numba cache a NaN preload broke the report.
    later = tmp_path / "later.toml"
    later.write_text("[parameters]\nfail_after_s = 10.0\n")
    assert main(["run", str(scen), "--controller", f"fmu:{fmus['pid']},{later}", "--out",
                 str(tmp_path / "whole"), "--no-progress"]) == 0  # fmt: skip
    failed, whole = read_run(out / "run.mcap"), read_run(tmp_path / "whole" / "run.mcap")
    k = 250
    same = [
        ("/platform/state", "q"), ("/cylinder/2", "p_A_measured"),
        ("/cylinder/3", "position_measured"), ("/controller/sliding_surface", "health"),
    ]  # fmt: skip
    for topic, name in same:
        np.testing.assert_array_equal(failed.field(topic, name), whole.field(topic, name)[: k + 1])
    for i in range(1, 5):
        command = failed.field(f"/cylinder/{i}", "command")
        np.testing.assert_array_equal(command[:k], whole.field(f"/cylinder/{i}", "command")[:k])
        assert command[k] == command[k - 1]
    assert np.isfinite(failed.field("/allocation/forces", "lambda").astype(float)).all()
    with pytest.raises(ControllerStepError):
        sc = dataclasses.replace(load_scenario(scen)[0])
        run_closed_loop(sc, make_controller(sc, f"fmu:{fmus['pid']},{mapping}"),
                        show_progress=False)  # fmt: skip


def test_cli_run_and_hil_with_an_fmu_controller(fmus, tmp_path, capsys):
    scen = tmp_path / "s.toml"
    scen.write_text("duration_s = 0.3\n")
    for cmd in ("run", "hil"):
        out = tmp_path / cmd
        args = [cmd, str(scen), "--controller", f"fmu:{fmus['pd']}", "--out", str(out),
                "--no-progress"]  # fmt: skip
        assert main(args) == 0, capsys.readouterr().err
        m = json.loads((out / "metrics.json").read_text())
        assert m["controller"] == "fmu:PdController.fmu"
        assert m["psi"]["rms_error_deg"] < 0.05
    assert main(["run", "--controller", "fmu:/nonexistent.fmu"]) == 2
    assert "not found" in capsys.readouterr().err
